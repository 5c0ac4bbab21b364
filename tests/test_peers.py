"""The d3rlpy peer agents (extra ``peers``): the policy protocol, seeds, the tabular experiment.

Training runs a few gradient steps only; the real comparison (docs/peers.md)
is a slow test and a documented command.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, Policy, collect, load_model
from factored_reco.base import probabilities_of_actions
from factored_reco.baselines import peers
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.experiments.tabular import TabularConfig, run

needs_d3rlpy = pytest.mark.skipif(not peers.available(), reason="needs the extra 'peers' (d3rlpy)")


def test_one_hot_blocks():
    model = load_model("taxi")
    x = peers.one_hot(model, [[0, 4, 4, 3], [1, 0, 2, 0]])
    assert x.shape == (2, 19) and x.dtype == np.float32
    np.testing.assert_array_equal(x.sum(axis=1), [4, 4])
    assert x[0, 0] == x[0, 5 + 4] == x[0, 10 + 4] == x[0, 15 + 3] == 1


def test_episodes_of_cuts_at_ends_ids_and_gaps():
    model = load_model("hazard_grid")
    s = [[1, 0, 0], [1, 1, 0], [3, 3, 1], [3, 4, 1], [4, 4, 1]]
    s2 = [[1, 1, 0], [1, 2, 0], [3, 4, 1], [4, 4, 1], [4, 5, 1]]
    data = Dataset(
        model,
        s,
        [2, 2, 2, 0, 2],
        s2,
        terminated=[False, False, False, False, True],
        episode=[0, 0, 0, 0, 0],
    )
    runs = peers.episodes_of(data)
    # a gap between rows 1 and 2 (s' != next s): two runs, the first ends in a timeout
    assert [(r.tolist(), t) for r, t in runs] == [([0, 1], False), ([2, 3, 4], True)]


def test_without_the_extra_a_clear_message(monkeypatch):
    monkeypatch.setattr(peers, "available", lambda: False)
    with pytest.raises(
        ConfigError, match=r"agent 'd3rlpy_cql' need the optional extra 'peers': pip install"
    ):
        TabularConfig(model="hazard_grid", agents=("d3rlpy_cql",)).validate()
    with pytest.raises(ConfigError, match="--no-deps d3rlpy==2.8.1"):
        peers.D3rlpyPolicy("taxi", "bc").fit(collect("taxi", 1, seed=0))
    # the default agents never include them
    assert not any(
        a.startswith("d3rlpy") for a in TabularConfig(model="hazard_grid").validate().agents
    )


@needs_d3rlpy
@pytest.mark.parametrize("algo", ["bc", "cql", "bcq"])
def test_peer_fits_and_acts_through_the_policy_protocol(algo):
    data = collect("hazard_grid", 3, seed=0)
    state = np.random.get_state()[1][:5].copy()  # noqa: NPY002
    pi = peers.D3rlpyPolicy("hazard_grid", algo, n_steps=30, seed=3).fit(data)
    after = np.random.get_state()[1][:5]  # noqa: NPY002
    np.testing.assert_array_equal(after, state)  # the global generator is restored
    assert isinstance(pi, Policy)
    states = data.space.all_states()
    acts = pi.act_batch(states)
    assert acts.shape == (len(states),) and acts.dtype == np.int64
    assert ((acts >= 0) & (acts < 4)).all()  # never REQUEST
    assert pi.act(states[5]) == acts[5]
    np.testing.assert_array_equal(pi.act_ids(np.arange(len(states))), acts)
    # the protocol's distribution: all on the greedy action, nothing on REQUEST
    probs = pi.action_probabilities(states)
    np.testing.assert_array_equal(probs, probabilities_of_actions(acts, data.model.n_actions))
    # a fixed seed gives the same policy
    again = peers.D3rlpyPolicy("hazard_grid", algo, n_steps=30, seed=3).fit(data)
    np.testing.assert_array_equal(again.act_batch(states), acts)
    assert pi.fit_seconds_ > 0


@needs_d3rlpy
def test_reward_learners_need_rewards():
    data = collect("hazard_grid", 1, seed=0)
    bare = Dataset(data.model, data.states, data.actions, data.next_states)
    with pytest.raises(DatasetError, match="d3rlpy_cql learns from rewards"):
        peers.D3rlpyPolicy("hazard_grid", "cql", n_steps=5).fit(bare)
    peers.D3rlpyPolicy("hazard_grid", "bc", n_steps=5).fit(bare)  # BC needs none


@needs_d3rlpy
def test_peers_in_the_tabular_experiment():
    cfg = TabularConfig(
        model="hazard_grid",
        trajectories=(3,),
        trials=2,
        episodes=5,
        agents=("imitation", "d3rlpy_bc", "d3rlpy_bcq"),
        peer_steps=20,
    )
    rows = run(cfg, progress=False)
    assert [r["agent"] for r in rows] == ["imitation", "d3rlpy_bc", "d3rlpy_bcq"] * 2
    for r in rows:
        if r["agent"].startswith("d3rlpy"):
            assert r["frac_episodes_with_request"] == 0.0 and r["requests_per_episode"] == 0.0
    assert run(cfg, progress=False) == rows  # same seed, same results


@needs_d3rlpy
@pytest.mark.slow
def test_bc_learns_taxi_with_enough_data():
    """With 150 trajectories and the documented steps, DiscreteBC solves most taxi episodes."""
    cfg = TabularConfig(
        model="taxi", trajectories=(150,), trials=1, episodes=50, agents=("d3rlpy_bc",)
    )
    rows = run(cfg, progress=False)
    assert rows[0]["mean_reward"] > 0
