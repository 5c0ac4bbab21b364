"""Minari export/import: round trips in a temporary datasets folder, read back with Minari's own API."""

from __future__ import annotations

import os
import sys
import warnings

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, collect
from factored_reco.data.minari_io import from_minari, minari_spaces, to_minari
from factored_reco.exceptions import ConfigError, DatasetError, PersistenceError

minari = pytest.importorskip("minari")


def assert_same_transitions(a: Dataset, b: Dataset) -> None:
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.next_states, b.next_states)
    for key in ("rewards", "terminated"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None), key
        if x is not None:
            np.testing.assert_array_equal(x, y)


def test_round_trip_of_expert_data(tmp_path, taxi_model):
    data = collect(taxi_model, 12, seed=3)
    before = os.environ.get("MINARI_DATASETS_PATH")
    path = to_minari(data, "taxi/expert-v0", root=tmp_path)
    assert path == (tmp_path / "taxi" / "expert-v0").resolve()
    assert (path / "data" / "metadata.json").is_file()
    assert os.environ.get("MINARI_DATASETS_PATH") == before  # restored
    back = from_minari("taxi/expert-v0", taxi_model, root=tmp_path)
    assert_same_transitions(data, back)
    np.testing.assert_array_equal(back.episode, data.episode)  # collect numbers episodes 0..n-1
    # the dataset's folder works as well as its id
    assert_same_transitions(data, from_minari(path, taxi_model))
    assert_same_transitions(data, from_minari(path / "data", taxi_model))


def test_minari_reads_the_export_with_its_own_api(tmp_path, taxi_model, monkeypatch):
    data = collect(taxi_model, 5, seed=1, max_steps=8)  # some episodes truncated at 8 steps
    to_minari(data, "expert-v1", root=tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = minari.load_dataset("expert-v1")
    assert (ds.observation_space, ds.action_space) == minari_spaces(taxi_model)
    assert ds.total_episodes == 5 and ds.total_steps == len(data)
    for e, ep in zip(data.episode_ids(), ds.iterate_episodes()):
        rows = data.episode == e
        np.testing.assert_array_equal(ep.observations[:-1], data.states[rows])
        np.testing.assert_array_equal(ep.observations[-1], data.next_states[rows][-1])
        np.testing.assert_array_equal(ep.terminations, data.terminated[rows])
        assert ep.truncations[-1] == (not data.terminated[rows][-1])
        assert not ep.truncations[:-1].any()
    assert "expert-v1" in minari.list_local_datasets()


def test_round_trip_without_rewards_and_with_unchained_transitions(tmp_path, taxi_model):
    """Random transitions in one episode do not chain: each becomes its own Minari episode."""
    rng = np.random.default_rng(0)
    s = np.stack([rng.integers(0, n, size=20) for n in taxi_model.sizes], axis=1)
    s2 = np.stack([rng.integers(0, n, size=20) for n in taxi_model.sizes], axis=1)
    data = Dataset(taxi_model, s, rng.integers(0, 6, size=20), s2)
    to_minari(data, "random-v0", root=tmp_path)
    back = from_minari("random-v0", taxi_model, root=tmp_path)
    assert_same_transitions(data, back)
    assert back.rewards is None and back.terminated is None
    breaks = np.any(data.next_states[:-1] != data.states[1:], axis=1)
    assert breaks.sum() >= 15
    assert back.n_episodes == 1 + breaks.sum()
    np.testing.assert_array_equal(back.episode, np.concatenate([[0], np.cumsum(breaks)]))


def test_round_trip_of_a_continuous_model(tmp_path):
    model = FactoredModel.from_dict(
        {
            "variables": {
                "px": {"low": 0.0, "high": 10.0},
                "py": {"low": -1.0, "high": 1.0},
                "g": {"size": 3},
            },
            "actions": {"names": ["left", "right"]},
            "dbn": {"default": {"px": ["px"], "py": ["py"], "g": ["g"]}},
        }
    )
    rng = np.random.default_rng(2)
    T = 9
    states = np.column_stack(
        [rng.uniform(0, 10, T + 1), rng.uniform(-1, 1, T + 1), rng.integers(0, 3, T + 1)]
    )
    data = Dataset(
        model,
        states[:-1],
        rng.integers(0, 2, T),
        states[1:],
        rewards=rng.normal(size=T),
        terminated=[False] * (T - 1) + [True],
    )
    obs_space, _ = minari_spaces(model)
    assert obs_space.dtype == np.float64 and list(obs_space.high) == [10.0, 1.0, 2.0]
    to_minari(data, "nav/points-v0", root=tmp_path)
    back = from_minari("nav/points-v0", model, root=tmp_path)
    assert_same_transitions(data, back)
    assert back.n_episodes == 1


def test_reads_a_minari_dataset_of_state_ids(tmp_path, taxi_model, monkeypatch):
    """A dataset written by Minari alone, with gymnasium's Discrete taxi states, is decoded."""
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    from factored_reco.envs.taxi import taxi_dynamics

    dyn = taxi_dynamics()
    ids = [328]
    acts = [1, 1, 3, 3]
    for a in acts:
        ids.append(int(dyn.next_states[ids[-1], a, 0]))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    buffer = EpisodeBuffer(
        observations=np.array(ids),
        actions=np.array(acts),
        rewards=np.full(4, -1.0),
        terminations=np.zeros(4, dtype=bool),
        truncations=np.array([False, False, False, True]),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "foreign-v0",
            [buffer],
            observation_space=gym.spaces.Discrete(500),
            action_space=gym.spaces.Discrete(6),
        )
    back = from_minari("foreign-v0", taxi_model)
    space = back.space
    np.testing.assert_array_equal(back.state_ids, ids[:-1])
    np.testing.assert_array_equal(back.next_state_ids, ids[1:])
    np.testing.assert_array_equal(space.encode(back.states[0]), 328)


def test_refusals(tmp_path, taxi_model, rainy_model):
    data = collect(taxi_model, 2, seed=0)
    to_minari(data, "taxi/once-v0", root=tmp_path)
    with pytest.raises(
        ConfigError, match="a Minari dataset 'taxi/once-v0' already exists; choose another id"
    ):
        to_minari(data, "taxi/once-v0", root=tmp_path)
    with pytest.raises(
        ConfigError,
        match=r"Minari dataset id 'bad id!' is malformed; use \(namespace/\)name\(-vN\)",
    ):
        to_minari(data, "bad id!", root=tmp_path)
    with pytest.raises(
        DatasetError,
        match=r"nope-v0: no local Minari dataset of that id or path \(local datasets: taxi/once-v0\); nothing is downloaded",
    ):
        from_minari("nope-v0", taxi_model, root=tmp_path)
    with pytest.raises(PersistenceError, match="exported for model 'taxi' .* not for 'taxi_rainy'"):
        from_minari("taxi/once-v0", rainy_model, root=tmp_path)
    (tmp_path / "junk").mkdir()
    with pytest.raises(DatasetError, match="junk: not a readable Minari dataset"):
        from_minari(tmp_path / "junk", taxi_model)


def test_missing_minari_names_the_pip_command(monkeypatch, taxi_model, tmp_path):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari -> ImportError
    with pytest.raises(
        ConfigError, match=r"needs the minari package .*pip install 'minari\[hdf5\]>=0.5'"
    ):
        to_minari(collect(taxi_model, 1, seed=0), "x-v0", root=tmp_path)
    with pytest.raises(ConfigError, match="pip install"):
        from_minari("x-v0", taxi_model, root=tmp_path)
