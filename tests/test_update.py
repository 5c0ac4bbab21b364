"""RecoAgent.update and ImitationPolicy.update equal a from-scratch fit on the union of the data.

Random small factored domains (the strategy of tests/test_properties.py):
the agent is fitted on the first episodes, then updated with a few chunks of
"answers": fresh transitions of the true dynamics, copies of data transitions
(only the counts change) and data transitions moved to other contexts of an
abstraction (the abstract data stays, the goal columns change). After every
update the values, distances, recovery policies, imitation counts and every
decision over all ground states equal those of ``fit`` on the union.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from factored_reco import Dataset, ImitationPolicy, RecoAgent, collect, load_model
from factored_reco.exceptions import DatasetError
from tests.test_properties import PROPERTY, abstractions, domains


def _answers(dom, rng, variables) -> Dataset:
    """A chunk of added transitions of three kinds (see the module docstring)."""
    d, k = dom.data, len(dom.sizes)
    S = len(dom.states)
    rows_s, rows_a, rows_s2 = [], [], []
    for _ in range(int(rng.integers(1, 5))):
        kind = rng.integers(3)
        if kind == 0 or len(d) == 0:  # a fresh transition of the true dynamics
            s = int(rng.integers(S))
            a = int(rng.integers(dom.n_actions))
            s2 = int(rng.choice(S, p=dom.P[s, a]))
            st_, st2 = np.array(dom.states[s]), np.array(dom.states[s2])
        else:
            t = int(rng.integers(len(d)))
            st_, a, st2 = d.states[t].copy(), int(d.actions[t]), d.next_states[t].copy()
            if kind == 2:  # the same abstract transition in another context
                keep = [dom.names.index(n) for n in variables]
                for v in range(k):
                    if v not in keep:
                        st_[v] = st2[v] = rng.integers(dom.sizes[v])
        rows_s.append(st_)
        rows_a.append(a)
        rows_s2.append(st2)
    n = len(rows_s)
    return Dataset(
        dom.model,
        np.array(rows_s),
        np.array(rows_a),
        np.array(rows_s2),
        supervised=np.ones(n, dtype=bool),
    )


def _assert_same_agent(updated: RecoAgent, scratch: RecoAgent, states: np.ndarray) -> None:
    assert updated.abstractions_ == scratch.abstractions_
    for a, b in zip(updated.solutions_, scratch.solutions_):
        assert a.method == b.method
        np.testing.assert_array_equal(a.distance, b.distance)
        np.testing.assert_array_equal(a.policy_table, b.policy_table)
        if a.method == "bfs":
            np.testing.assert_array_equal(a.values, b.values)
        else:
            np.testing.assert_allclose(a.values, b.values, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(updated.data_.visited_ids, scratch.data_.visited_ids)
    np.testing.assert_array_equal(updated.data_.action_counts, scratch.data_.action_counts)
    np.testing.assert_array_equal(updated.imitation_.cumulative_, scratch.imitation_.cumulative_)
    acts_u, src_u = updated.decide_batch(states)
    acts_s, src_s = scratch.decide_batch(states)
    np.testing.assert_array_equal(src_u, src_s)  # the same requests
    np.testing.assert_array_equal(acts_u, acts_s)


@PROPERTY
@given(data=st.data())
def test_update_equals_a_fit_on_the_union(data):
    dom = data.draw(domains())
    abstr = abstractions(dom, data.draw)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    n_first = max(1, dom.data.n_episodes // 2)
    current = dom.data.first_episodes(n_first)
    agent = RecoAgent(dom.model, current, abstractions=abstr, greedy=True)
    states = np.array(dom.states)
    for _ in range(int(rng.integers(1, 4))):
        chunk = _answers(dom, rng, abstr[int(rng.integers(len(abstr)))])
        agent.update(chunk)
        current = Dataset.concatenate([current, chunk])
        scratch = RecoAgent(dom.model, current, abstractions=abstr, greedy=True)
        _assert_same_agent(agent, scratch, states)
        kinds = {i["kind"] for i in agent.last_update_["abstractions"].values()}
        assert kinds <= {"unchanged", "columns", "full"}


def test_update_kinds_on_taxi(taxi_model):
    """Each way of refitting occurs: unchanged, columns (contexts only) and full."""
    data = collect(taxi_model, 10, seed=1)
    agent = RecoAgent(taxi_model, data, abstractions=["y", "xy"], greedy=True)
    states = data.space.all_states()
    # a copy of a data transition: the same S_D, one more count
    agent.update(data.select([0]))
    kinds = {n: i["kind"] for n, i in agent.last_update_["abstractions"].items()}
    assert agent.last_update_["new_states"] == 0
    assert set(kinds.values()) <= {"unchanged", "columns"}
    # a data transition moved to a new passenger/destination context: xy's abstract data
    # is the same, only the goal columns of the new context change
    t = 0
    s, a, s2 = data.states[t].copy(), int(data.actions[t]), data.next_states[t].copy()
    unseen = next(
        (p, d)
        for p in range(5)
        for d in range(4)
        if not data.contains([[s[0], s[1], p, d]])[0] and p != d
    )
    s[2:], s2[2:] = unseen, unseen
    moved = Dataset(taxi_model, [s], [a], [s2], supervised=[True])
    agent.update(moved)
    info = agent.last_update_["abstractions"]["xy"]
    assert info["kind"] == "columns" and info["columns"] == 1
    # an answer with a move xy never saw: the MDP is solved again
    move = next(
        (y, x, act)
        for y in range(5)
        for x in range(5)
        for act in range(4)
        if agent.solutions_[0].mdp.transitions[act][y * 5 + x].nnz == 0
    )
    from factored_reco.envs import dynamics_for
    from factored_reco.model.space import FactoredSpace

    space = FactoredSpace(taxi_model.sizes)
    sid = int(space.encode([move[0], move[1], 0, 1]))
    nxt = int(dynamics_for(taxi_model).next_states[sid, move[2], 0])
    answer = Dataset(
        taxi_model, [[move[0], move[1], 0, 1]], [move[2]], space.decode([nxt]), supervised=[True]
    )
    agent.update(answer)
    assert agent.last_update_["abstractions"]["xy"]["kind"] == "full"
    union = Dataset.concatenate([data, data.select([0]), moved, answer])
    _assert_same_agent(agent, RecoAgent(taxi_model, union, ["y", "xy"], greedy=True), states)


def test_update_safe_agent_rechecks(taxi_model):
    data = collect(taxi_model, 5, seed=2)
    more = collect(taxi_model, 5, seed=3)
    agent = RecoAgent(taxi_model, data, abstractions="safe", greedy=True).update(more)
    scratch = RecoAgent(taxi_model, Dataset.concatenate([data, more]), "safe", greedy=True)
    assert {n: c.safe for n, c in agent.checks_.items()} == {
        n: c.safe for n, c in scratch.checks_.items()
    }
    _assert_same_agent(agent, scratch, data.space.all_states())


def test_hazard_grid_safe_update_matches(rng):
    model = load_model("hazard_grid")
    data = collect(model, 3, seed=0, start="uniform")
    more = collect(model, 4, seed=1, start="uniform")
    agent = RecoAgent(model, data, abstractions="safe", greedy=True).update(more)
    scratch = RecoAgent(model, Dataset.concatenate([data, more]), "safe", greedy=True)
    _assert_same_agent(agent, scratch, data.space.all_states())


def test_imitation_update_equals_fit_and_keeps_its_randomness(taxi_model):
    a, b = collect(taxi_model, 4, seed=4), collect(taxi_model, 4, seed=5)
    pi = ImitationPolicy(seed=0).fit(a)
    pi.rng_.random(7)
    state = pi.rng_.bit_generator.state
    pi.update(b)
    assert pi.rng_.bit_generator.state == state
    ref = ImitationPolicy(seed=0).fit(Dataset.concatenate([a, b]))
    np.testing.assert_array_equal(pi.data_.visited_ids, ref.data_.visited_ids)
    np.testing.assert_array_equal(pi.cumulative_, ref.cumulative_)
    np.testing.assert_array_equal(pi.greedy_actions_, ref.greedy_actions_)


def test_update_refuses_another_models_data(taxi_model):
    agent = RecoAgent(taxi_model, collect(taxi_model, 2, seed=0), ["xy"])
    other = collect("hazard_grid", 1, seed=0)
    with pytest.raises(DatasetError, match="belong to model 'hazard_grid'"):
        agent.update(other)
    with pytest.raises(DatasetError, match="must be a Dataset"):
        agent.update([[0, 0, 0, 1]])


def test_empty_update_changes_nothing(taxi_model):
    data = collect(taxi_model, 3, seed=0)
    agent = RecoAgent(taxi_model, data, ["y", "xy"], greedy=True)
    agent.update(data.select(np.zeros(len(data), dtype=bool)))
    assert agent.data_ is data
    assert {i["kind"] for i in agent.last_update_["abstractions"].values()} == {"unchanged"}
