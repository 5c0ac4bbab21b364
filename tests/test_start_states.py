"""Where episodes start (reset / uniform) and where they stop (the environment's TimeLimit, --max-steps)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import factored_reco.envs  # noqa: F401  (registers factored_reco/HazardGrid-v0)
from factored_reco import OptimalExpert, collect, load_model
from factored_reco.cli import main
from factored_reco.data.collection import CollectWarning
from factored_reco.envs import dynamics_for
from factored_reco.envs.tabular import TabularDynamics
from factored_reco.experiments import tabular as TB
from factored_reco.model.space import FactoredSpace
from tests.domains import CLIFF, LAKE

ENVS = {
    "frozen-lake": ("FrozenLake-v1", {"is_slippery": False}),
    "frozen-lake-slippery": ("FrozenLake-v1", {}),
    "frozen-lake-8x8": ("FrozenLake8x8-v1", {}),
    "cliff": ("CliffWalking-v1", {}),
    "taxi": ("Taxi-v4", {}),
    "rainy-taxi": ("Taxi-v4", {"is_rainy": True}),
    "hazard-grid": ("factored_reco/HazardGrid-v0", {}),
}


def reference_start_states(P: dict, initial) -> set[int]:
    """Brute force over gymnasium's P dict: the states an episode that began with reset can be in.

    Breadth-first from the reset support over transitions of positive
    probability that do not end the episode; then drop states whose every
    action ends the episode and stays put.
    """
    seen = {int(s) for s in np.flatnonzero(np.asarray(initial) > 0)}
    frontier = list(seen)
    while frontier:
        nxt = []
        for s in frontier:
            for outcomes in P[s].values():
                for p, s2, _, done in outcomes:
                    if p > 0 and not done and int(s2) not in seen:
                        seen.add(int(s2))
                        nxt.append(int(s2))
        frontier = nxt
    absorbing = {
        s
        for s in P
        if all(p == 0 or (done and s2 == s) for outs in P[s].values() for p, s2, _, done in outs)
    }
    return seen - absorbing


@pytest.mark.parametrize("name", list(ENVS), ids=list(ENVS))
def test_uniform_starts_are_exactly_the_live_states(name):
    env_id, kwargs = ENVS[name]
    u = gym.make(env_id, **kwargs).unwrapped
    dyn = TabularDynamics.from_gymnasium(gym.make(env_id, **kwargs))
    expected = reference_start_states(u.P, u.initial_state_distrib)
    assert set(np.flatnonzero(dyn.start_states()).tolist()) == expected
    starts = dyn.sample_starts(5000, np.random.default_rng(0), "uniform")
    assert set(starts.tolist()) == expected  # every live state drawn, nothing else
    # never a terminal state: none that only an episode end leads into
    reset = set(np.flatnonzero(u.initial_state_distrib).tolist())
    into = {True: set(), False: set()}
    for s in expected:
        for outs in u.P[s].values():
            for p, s2, _, done in outs:
                if p > 0:
                    into[bool(done)].add(int(s2))
    only_by_an_end = into[True] - into[False] - reset
    assert only_by_an_end and not only_by_an_end & set(starts.tolist())


def test_known_terminal_states_are_excluded():
    lake = TabularDynamics.from_gymnasium(gym.make("FrozenLake-v1"))
    assert np.flatnonzero(~lake.start_states()).tolist() == [5, 7, 11, 12, 15]  # holes and goal
    cliff = TabularDynamics.from_gymnasium(gym.make("CliffWalking-v1"))
    assert np.flatnonzero(~cliff.start_states()).tolist() == list(range(37, 48))  # cliff, goal
    taxi = TabularDynamics.from_gymnasium(gym.make("Taxi-v4"))
    _, _, passenger, destination = FactoredSpace([5, 5, 5, 4]).decode(np.arange(500)).T
    np.testing.assert_array_equal(taxi.start_states(), passenger != destination)


@pytest.mark.parametrize("model", ["taxi", "hazard_grid"])
def test_collect_and_experiment_start_uniformly_in_live_states_only(model):
    m = load_model(model)
    dyn = dynamics_for(m)
    live = dyn.start_states()
    data = collect(m, 300, seed=1, start="uniform", dynamics=dyn)
    first = np.r_[True, data.episode[1:] != data.episode[:-1]]
    ids = data.space.encode(data.states[first])
    assert live[ids].all()
    assert len(np.unique(ids)) > 0.4 * live.sum()
    cfg = TB.TabularConfig(model=model, trajectories=(2,), trials=1, episodes=500, start="uniform")
    _, starts, _ = TB.cell_inputs(cfg, 2, 0)
    assert live[starts].all()


# ------------------------------------------------------------------ episode limits


@pytest.fixture(scope="module")
def short_taxi_id():
    """Taxi-v4's own class registered with a 12-step TimeLimit (an id nobody wrote a model for)."""
    env_id = "factored_reco_tests/ShortTaxi-v0"
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=gym.spec("Taxi-v4").entry_point, max_episode_steps=12)
    return env_id


def test_collect_honours_the_registered_time_limit_like_gymnasium(short_taxi_id):
    model = load_model("taxi").to_dict()
    model["model"]["env"] = short_taxi_id
    from factored_reco import FactoredModel

    short = FactoredModel.from_dict(model)
    dyn = dynamics_for(short)
    assert dyn.max_episode_steps == 12
    data = collect(short, 40, seed=0)
    expert = OptimalExpert(dyn)
    env = gym.make(short_taxi_id)  # gymnasium's own TimeLimit wrapper
    ids, nxt = data.space.encode(data.states), data.space.encode(data.next_states)
    cut = 0
    for e in np.unique(data.episode):
        rows = np.flatnonzero(data.episode == e)
        env.reset(seed=0)
        env.unwrapped.s = int(ids[rows[0]])
        s, steps = int(ids[rows[0]]), []
        while True:
            s2, r, term, trunc, _ = env.step(int(expert.actions_[s]))
            steps.append((s, s2, r, term))
            s = s2
            if term or trunc:
                break
        assert [
            (int(ids[i]), int(nxt[i]), float(data.rewards[i]), bool(data.terminated[i]))
            for i in rows
        ] == steps
        cut += trunc and not term
    assert len(data) <= 12 * 40 and 0 < cut < 40  # some deliveries fit in 12 steps, some do not


def test_collect_cli_max_steps_overrides_the_limit(tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert (
        main(["collect", "taxi", "--trajectories", "20", "--max-steps", "3", "-o", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    from factored_reco import Dataset

    data = Dataset.load(out, "taxi")
    lengths = np.bincount(data.episode)
    assert lengths.max() == 3 and not data.terminated.any()  # no taxi delivery takes 3 steps
    assert "20 cut at 3 steps; wrote" in printed
    assert main(["collect", "taxi", "--trajectories", "20", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    data = Dataset.load(out, "taxi")
    assert data.terminated.sum() == 20 and "0 cut at 200 steps (the environment's limit)" in printed
    with pytest.raises(SystemExit) as exc:
        main(["collect", "taxi", "--trajectories", "2", "--max-steps", "0", "-o", str(out)])
    assert (
        exc.value.code == 2
        and "expected an integer in 1..10000000; got 0" in capsys.readouterr().err
    )


def test_experiment_caps_episodes_at_the_environments_limit(short_taxi_id, tmp_path):
    model = load_model("taxi").to_dict()
    model["model"]["env"] = short_taxi_id
    path = tmp_path / "short.toml"
    from factored_reco import FactoredModel

    FactoredModel.from_dict(model).save(path)
    cfg = TB.TabularConfig(
        model=str(path), trajectories=(5,), trials=1, episodes=20, agents=("expert", "reco_dynamic")
    )
    rows = TB.run(cfg, progress=False)
    assert {r["max_steps"] for r in rows} == {12} and max(r["mean_steps"] for r in rows) <= 12


# ------------------------------------------------------------------ one path only


def test_collect_warns_when_every_trajectory_is_identical(tmp_path, capsys):
    lake = tmp_path / "lake.toml"
    lake.write_text(LAKE)
    cliff = tmp_path / "cliff.toml"
    cliff.write_text(CLIFF)
    for model in (lake, cliff):
        assert (
            main(["collect", str(model), "--trajectories", "5", "-o", str(tmp_path / "d.npz")]) == 0
        )
        err = capsys.readouterr().err
        assert err.startswith("factored-reco collect: warning: all 5 trajectories are identical")
        assert "--start uniform" in err and err.count("\n") == 1
        args = ["collect", str(model), "--trajectories", "5", "--start", "uniform"]
        assert main([*args, "-o", str(tmp_path / "d.npz")]) == 0
        assert "warning" not in capsys.readouterr().err
    # a stochastic environment from the same single reset state: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", CollectWarning)
        slippery = load_model(lake).to_dict()
        slippery["model"]["env_kwargs"] = {"is_slippery": True}
        from factored_reco import FactoredModel

        collect(FactoredModel.from_dict(slippery), 5, seed=0)
        collect("taxi", 5, seed=0)
        collect(lake, 1, seed=0)  # one trajectory is not "all identical"


def test_a_model_file_cannot_make_gymnasium_import_a_module(tmp_path):
    from factored_reco import FactoredModel, ModelFileError

    model = load_model("taxi").to_dict()
    model["model"]["env"] = "os:Taxi-v4"
    with pytest.raises(
        ModelFileError, match=r"\[model\] env 'os:Taxi-v4' names the Python module 'os'"
    ):
        dynamics_for(FactoredModel.from_dict(model))
