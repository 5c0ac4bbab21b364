"""Imitation, RECO and Dynamic RECO decisions (Definition 3, Algorithm 1), and the supervisor."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import (
    REQUEST,
    Dataset,
    DynamicReco,
    FactoredModel,
    ImitationPolicy,
    RecoAgent,
    RecoveryMDP,
    SupervisedPolicy,
    Supervisor,
)
from factored_reco.exceptions import ConfigError, NotFittedError


@pytest.fixture(scope="module")
def line_model():
    """Position p on a line of 4 cells, a flag f and a mode m; move left/right, or toggle f."""
    return FactoredModel.from_dict(
        {
            "variables": {"p": {"size": 4}, "f": {"size": 2}, "m": {"size": 3}},
            "actions": {"names": ["left", "right", "toggle"]},
            "dbn": {
                "default": {"p": ["p"], "f": ["f"], "m": ["m"]},
                "action": {"toggle": {"f": ["p", "f"]}},
            },
            "abstractions": {"p": ["p"], "pf": ["p", "f"]},
        }
    )


def test_dynamic_reco_follows_algorithm_1(line_model):
    # context (f=0, m=0): the expert goes right from p=0 and p=1; context (f=1, m=2): from p=2
    s = [[0, 0, 0], [1, 0, 0], [2, 1, 2]]
    a = [1, 1, 1]
    s2 = [[1, 0, 0], [2, 0, 0], [3, 1, 2]]
    agent = DynamicReco(line_model, Dataset(line_model, s, a, s2), greedy=True)
    assert agent.source_names == ["imitation", "pf", "p"]  # coarsest first: |S_bar| 8, then 4
    # states of the data: the imitation policy
    actions, sources = agent.decide_batch(s)
    np.testing.assert_array_equal(actions, a)
    np.testing.assert_array_equal(sources, [0, 0, 0])
    # (1, 1, 2): pf never saw (p=1, f=1); p saw 1 -right-> 2, and (2, 1, 2) is data: p recovers
    # (0, 0, 1): both lead only through (1, 0, 1), (2, 0, 1), (3, 0, 1), none in the data: request
    actions, sources = agent.decide_batch([[1, 1, 2], [0, 0, 1]])
    np.testing.assert_array_equal(sources, [2, -1])
    np.testing.assert_array_equal(actions, [1, REQUEST])
    assert agent.explain([0, 0, 1]).startswith("request")
    # with (1, 1, 0) -right-> (2, 1, 0) added, pf recovers (1, 1, 2) too, and wins as the coarser
    agent = DynamicReco(
        line_model, Dataset(line_model, s + [[1, 1, 0]], a + [1], s2 + [[2, 1, 0]]), greedy=True
    )
    state = np.array([[1, 1, 2]])
    assert all(sol.recoverable(state)[0] for sol in agent.solutions_)
    assert agent.decide_batch(state)[1][0] == 1
    assert agent.explain(state[0]) == "recovery with pf (1 step to the data)"


def test_dynamic_reco_never_requests_where_some_abstraction_recovers(taxi_model, taxi_data):
    agent = RecoAgent(taxi_model, taxi_data, gamma=0.95)
    states = taxi_data.space.all_states()
    actions, sources = agent.decide_batch(states)
    recoverable_somewhere = np.zeros(len(states), dtype=bool)
    for sol in agent.solutions_:
        recoverable_somewhere |= sol.recoverable(states)
    in_data = taxi_data.contains(states)
    assert np.all((sources == -1) == (~in_data & ~recoverable_somewhere))
    assert np.all((actions == REQUEST) == (sources == -1))
    # where a source i > 0 acted, the coarser abstractions could not recover
    for i, sol in enumerate(agent.solutions_):
        picked = sources == i + 1
        np.testing.assert_array_equal(actions[picked], sol.policy(states[picked]))
        for coarser in agent.solutions_[:i]:
            assert not coarser.recoverable(states[picked]).any()


def test_single_abstraction_reco_is_definition_3(taxi_model, taxi_data):
    agent = RecoAgent(taxi_model, taxi_data, abstractions="xy", greedy=True)
    sol = RecoveryMDP.build(taxi_model, taxi_data, "xy").solve(0.95)
    states = taxi_data.space.all_states()
    expected = np.where(
        taxi_data.contains(states),
        ImitationPolicy(greedy=True).fit(taxi_data).act_batch(states),
        sol.policy(states),
    )
    np.testing.assert_array_equal(agent.act_batch(states), expected)


def test_imitation_samples_in_proportion_to_counts(taxi_model):
    data = Dataset(
        taxi_model, [[0, 0, 0, 1]] * 4, [2, 2, 2, 0], [[0, 1, 0, 1]] * 3 + [[1, 0, 0, 1]]
    )
    acts = ImitationPolicy(seed=1).fit(data).act_batch(np.repeat([[0, 0, 0, 1]], 20000, axis=0))
    assert np.mean(acts == 2) == pytest.approx(0.75, abs=0.02)
    assert set(np.unique(acts)) == {0, 2}
    # greedy: most frequent action; ties to the lowest index
    tied = Dataset(taxi_model, [[0, 0, 0, 1]] * 2, [3, 1], [[0, 0, 0, 1], [0, 0, 0, 1]])
    assert ImitationPolicy(greedy=True).fit(tied).act([0, 0, 0, 1]) == 1
    assert ImitationPolicy(greedy=True).fit(tied).act([4, 4, 0, 1]) == REQUEST


def test_same_seed_same_actions(taxi_model, taxi_data):
    states = taxi_data.space.all_states()
    a1 = RecoAgent(taxi_model, taxi_data, seed=7).act_batch(states)
    a2 = RecoAgent(taxi_model, taxi_data, seed=7).act_batch(states)
    np.testing.assert_array_equal(a1, a2)


def test_supervisor_counts_calls(taxi_model, taxi_data):
    from factored_reco import OptimalExpert
    from factored_reco.envs.taxi import taxi_dynamics

    expert = OptimalExpert(taxi_dynamics()).bind(taxi_model)
    sup = Supervisor(expert)
    agent = SupervisedPolicy(ImitationPolicy(greedy=True).fit(taxi_data), sup)
    states = taxi_data.space.all_states()
    acts = agent.act_batch(states, episodes=np.arange(len(states)) % 3, steps=0)
    assert (acts != REQUEST).all()
    outside = ~taxi_data.contains(states)
    assert sup.calls == outside.sum()
    np.testing.assert_array_equal(acts[outside], expert.act_batch(states[outside]))
    assert sum(sup.calls_per_episode.values()) == sup.calls
    assert sup.answer(states[0], episode=9, step=4) == expert.act(states[0])
    assert sup.call_log[-1] == (9, 4)


def test_errors(taxi_model, taxi_data):
    with pytest.raises(NotFittedError, match="not fitted yet; call fit"):
        ImitationPolicy().act([0, 0, 0, 0])
    with pytest.raises(NotFittedError, match="RecoAgent is not fitted yet"):
        RecoAgent(taxi_model).act([0, 0, 0, 0])
    with pytest.raises(ConfigError, match="at least one abstraction"):
        RecoAgent(taxi_model, abstractions=[])
    bare = FactoredModel.from_dict(
        {
            "variables": {"a": {"size": 2}},
            "actions": {"names": ["x"]},
            "dbn": {"default": {"a": ["a"]}},
        }
    )
    with pytest.raises(ConfigError, match="declares no abstractions; pass abstractions"):
        RecoAgent(bare)
