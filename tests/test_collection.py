"""The one collect loop (factored_reco.data.collection) and its collectors: tabular, grid taxi, navigation."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, NavigationExpert, OptimalExpert, collect
from factored_reco.data.collection import collect_grid_taxi, collect_navigation
from factored_reco.envs import dynamics_for
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.navigation import NavigationParams
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.model.space import FactoredSpace

PARAMS = NavigationParams()


@pytest.mark.parametrize("start", ["reset", "uniform"])
def test_collect_follows_the_expert_and_the_true_dynamics(start):
    dyn = taxi_dynamics()
    expert = OptimalExpert(dyn)
    data = collect("taxi", 60, seed=3, start=start)
    space = FactoredSpace([5, 5, 5, 4])
    s, s2 = space.encode(data.states), space.encode(data.next_states)
    assert data.n_episodes == 60
    np.testing.assert_array_equal(data.actions, expert.actions_[s])
    np.testing.assert_array_equal(s2, dyn.next_states[s, data.actions, 0])
    np.testing.assert_array_equal(data.rewards, dyn.rewards[s, data.actions, 0])
    # every episode runs to its end, and each one's first state is a start state
    ends = np.flatnonzero(np.r_[data.episode[1:] != data.episode[:-1], True])
    assert data.terminated[ends].all() and data.terminated.sum() == 60
    firsts = s[np.r_[0, ends[:-1] + 1]]
    if start == "reset":
        assert (dyn.initial[firsts] > 0).all()
    else:
        assert (dyn.initial[firsts] == 0).any()  # e.g. passenger already in the taxi


def test_collect_is_reproducible():
    a, b = collect("taxi", 20, seed=5), collect("taxi", 20, seed=5)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.states[:10], collect("taxi", 20, seed=6).states[:10])


def test_dynamics_for_reads_the_models_environment():
    rainy = dynamics_for("taxi_rainy")
    assert not rainy.deterministic
    np.testing.assert_array_equal(rainy.probs, taxi_dynamics(True).probs)


def test_slippery_rollouts_follow_the_tables():
    taxi = GridTaxi.random(6, 5, 4, 2, slip=0.2, seed=0)
    dyn = taxi.dynamics()
    data = collect_grid_taxi(taxi, 30, seed=2)
    s, a, s2 = (taxi.space.encode(data.states), data.actions, taxi.space.encode(data.next_states))
    possible = (dyn.next_states[s, a] == s2[:, None]) & (dyn.probs[s, a] > 0)
    assert possible.any(axis=1).all()
    assert (data.states[:, :2] != data.next_states[:, :2]).any()
    moves = a < 4
    # some moves slipped: the cell reached is not where the expert headed
    intended = dyn.next_states[s[moves], a[moves], 0]
    assert (intended != s2[moves]).any()


def test_demonstrations_fit_the_model_file():
    data = collect_navigation(NavigationExpert(), 30, seed=5)
    assert isinstance(data, Dataset) and data.n_episodes == 30
    assert data.model.name == "navigation"
    assert data.terminated.sum() == 30 and np.all(data.rewards[data.terminated] == 100.0)
    half = PARAMS.layout.width / 2
    _, first = np.unique(data.episode, return_index=True)
    starts = data.states[first]
    assert np.all(
        (starts[:, 0] < half) == (starts[:, 4] < half)
    )  # every demonstration starts on its goal's half
    again = collect_navigation(NavigationExpert(), 30, seed=5)
    np.testing.assert_array_equal(data.states, again.states)


def test_collect_replays_gymnasium_env_step_episode_by_episode():
    """The batched loop equals stepping gymnasium's own Taxi-v4, one episode at a time."""
    import gymnasium as gym

    data = collect("taxi", 25, seed=2, start="uniform", max_steps=12)
    expert = OptimalExpert(taxi_dynamics())
    space = FactoredSpace(data.model.sizes)
    env = gym.make("Taxi-v4").unwrapped
    env.reset(seed=0)
    for e in range(25):
        rows = np.flatnonzero(data.episode == e)
        s = int(space.encode(data.states[rows[:1]])[0])
        env.s = s
        ref = []
        for _ in range(12):
            a = int(expert.actions_[s])
            s2, r, term, _, _ = env.step(a)
            ref.append((s, a, s2, r, term))
            s = s2
            if term:
                break
        ours = zip(
            space.encode(data.states[rows]).tolist(),
            data.actions[rows].tolist(),
            space.encode(data.next_states[rows]).tolist(),
            data.rewards[rows].tolist(),
            data.terminated[rows].tolist(),
        )
        assert list(ours) == ref, e


def test_epsilon_steps_are_marked_and_the_others_follow_the_expert():
    data = collect("taxi", 40, seed=1, epsilon=0.25)
    expert = OptimalExpert(taxi_dynamics())
    s = FactoredSpace(data.model.sizes).encode(data.states)
    follow = ~data.explored
    np.testing.assert_array_equal(data.actions[follow], expert.actions_[s[follow]])
    # a drawn action is uniform: all six appear among the explored steps
    assert set(np.unique(data.actions[data.explored]).tolist()) == set(range(6))
    assert abs(data.explored.mean() - 0.25) < 0.05


def test_a_policy_that_requests_is_refused_with_one_line():
    from factored_reco import REQUEST, ConfigError

    class Asks:
        def act_ids(self, ids):
            return np.full(len(ids), REQUEST)

        def act_batch(self, states):
            return np.full(len(states), REQUEST)

    with pytest.raises(
        ConfigError, match=r"rollout: the policy returned action -1; expected 0\.\.5"
    ):
        collect("taxi", 3, seed=0, expert=Asks())
    with pytest.raises(ConfigError, match="collect_grid_taxi: the policy returned action -1"):
        collect_grid_taxi(GridTaxi.standard(), 3, seed=0, expert=Asks())
    with pytest.raises(ConfigError, match="rollout_navigation: the policy returned action -1"):
        from factored_reco.data.collection import rollout_navigation

        rollout_navigation(PARAMS, Asks(), np.array([[5.0, 5.0, 0.0, 0.0, 15.0, 48.0]]))


def test_no_trajectories_is_an_empty_data_set():
    """``collect(model, 0)`` (a ValueError in identical_trajectories before the one loop)."""
    for data in (collect("taxi", 0, seed=0), collect_grid_taxi(GridTaxi.standard(), 0, seed=0)):
        assert len(data) == 0 and data.n_episodes == 0
        assert data.states.shape == (0, 4)


def test_rollout_navigation_replays_the_gymnasium_env_episode_by_episode():
    """Transitions, timeout rewards, outcomes, returns and lengths equal NavigationEnv.step's."""
    from factored_reco.data.collection import rollout_navigation
    from factored_reco.envs.navigation import NavigationEnv, sample_starts

    params = NavigationParams(max_steps=12)
    expert = NavigationExpert(params)
    starts = sample_starts(params, 30, seed=4, start="anywhere")
    batch = rollout_navigation(params, expert, starts)
    env = NavigationEnv(params)
    outcomes = set()
    for e, s0 in enumerate(starts):
        obs, _ = env.reset(seed=0, options={"state": s0})
        rows = np.flatnonzero(batch.episode == e)
        total = 0.0
        for i in rows:
            np.testing.assert_array_equal(batch.states[i], obs)
            a = expert.act(obs)
            assert batch.actions[i] == a
            obs, r, term, trunc, info = env.step(a)
            np.testing.assert_array_equal(batch.next_states[i], obs)
            assert batch.rewards[i] == r and batch.terminated[i] == term
            total += r
        assert term or trunc, e  # the episode ended where the batch's did
        assert batch.outcomes[e] == info["outcome"] and batch.lengths[e] == len(rows)
        assert batch.returns[e] == total
        outcomes.add(info["outcome"])
    assert len(outcomes) >= 2  # some reach the goal within 12 steps, some time out


#: The last commit before the one collect loop replaced four near-copies of it.
BEFORE_ONE_LOOP = "8fbda9453eb9fd5ab7e740916010af044a5e1c8e"


def test_every_collector_gives_the_data_sets_of_the_four_loops_it_replaced():
    """Byte for byte, at fixed seeds: taxi, rainy taxi, hazard grid, FrozenLake, grid taxi, navigation,
    continuous taxi, and the files of `collect` and `grid-taxi` (scripts/compare_collect.py runs the
    old tree and this one side by side)."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("needs the git history")
    known = subprocess.run(
        ["git", "cat-file", "-e", f"{BEFORE_ONE_LOOP}^{{commit}}"], cwd=root, capture_output=True
    )
    if known.returncode:
        pytest.skip(f"commit {BEFORE_ONE_LOOP} not in this clone")
    res = subprocess.run(
        [sys.executable, str(root / "scripts" / "compare_collect.py"), BEFORE_ONE_LOOP],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "DIFFERENT" not in res.stdout and " 0 differ" in res.stdout
    assert res.stdout.count("same") >= 20


@pytest.mark.parametrize("model_name", ["taxi", "hazard_grid", "lake"])
def test_cached_deterministic_episodes_are_the_stepped_ones(monkeypatch, tmp_path, model_name):
    """Each start's episode rolled out once per process: the same data set, array for array."""
    from factored_reco.data import _stepping, collection
    from factored_reco.experts import OptimalExpert as Optimal
    from factored_reco.model.factored_model import load_model
    from tests.domains import LAKE

    if model_name == "lake":
        (tmp_path / "lake.toml").write_text(LAKE)
        model_name = str(tmp_path / "lake.toml")
    model = load_model(model_name)
    dyn = dynamics_for(model)
    expert = Optimal(dyn).bind(model)
    cases = [
        (n, seed, start, cap)
        for n, seed, start, cap in [
            (1, 0, "reset", None),
            (40, 1, "uniform", None),
            (120, 2, "reset", 4),
            (40, 1, "uniform", None),
        ]
    ]

    def collected(n, seed, start, cap):
        return collect(
            model, n, seed, expert=expert, dynamics=dyn, start=start, max_steps=cap, warn=False
        )

    cached = [collected(*c) for c in cases]
    assert _stepping._CACHES[dyn]  # the episodes were kept
    _stepping._CACHES.pop(dyn)
    monkeypatch.setattr(_stepping.TrajectoryCache, "MAX_ROWS", 10)  # full: stepped, not kept
    full = collected(*cases[1])
    assert not next(iter(_stepping._CACHES[dyn].values())).rows
    monkeypatch.setattr(collection, "table_actions", lambda dyn, expert: None)
    stepped = [collected(*c) for c in cases]
    for a, b in zip(cached + [full], stepped + [stepped[1]]):
        for f in ("states", "actions", "next_states", "rewards", "terminated", "episode", "failed"):
            x, y = getattr(a, f), getattr(b, f)
            assert (x is None) == (y is None), f
            if x is not None:
                assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f
