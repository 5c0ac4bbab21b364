"""Valid inputs too big to serve fail before they allocate (``CapacityError``), and
large but feasible ones stay linear."""

from __future__ import annotations

import warnings

import pytest

from factored_reco import Dataset, FactoredModel, RecoveryMDP, load_model
from factored_reco.exceptions import (
    CapacityError,
    ModelFileError,
)


def test_capacity_huge_state_space_fails_before_allocating(taxi_data, tmp_path):
    """5*10^14 states crashed RecoveryMDP.build asking for 455 TiB. Now a
    CapacityError says how big it is and what would fit, before any allocation."""
    model = FactoredModel.from_dict(
        {
            "variables": {
                "a": {"size": 1000},
                "b": {"size": 500},
                "c": {"size": 1_000_000},
                "d": {"size": 1000},
            },
            "actions": {"names": ["l", "r"]},
            "dbn": {"default": {"a": ["a"], "b": ["b"], "c": ["c"], "d": ["d"]}},
            "abstractions": {"ab": ["a", "b"]},
        },
        source="huge.toml",
    )
    data = Dataset(model, [[0, 0, 0, 0]], [0], [[1, 0, 0, 0]])
    with pytest.raises(CapacityError, match=r"huge\.toml: the recovery MDP of 'ab' holds a value"):
        RecoveryMDP.build(model, data, "ab")
    with pytest.raises(CapacityError, match=r"500000000000000 states, about 13\.\d+ PiB.*room for"):
        RecoveryMDP.build(model, data, "ab")


def test_capacity_check_is_linear_in_actions():
    """20,000 actions made ``check`` take 137 s (a quadratic action lookup and one
    sparse matrix per action per candidate); it now takes seconds. Not a timed test: a hang
    guard only."""
    names = [f"a{i}" for i in range(20_000)]
    model = FactoredModel.from_dict(
        {
            "variables": {"x": {"size": 5}, "y": {"size": 3}},
            "actions": {"names": names},
            "dbn": {"default": {"x": ["x"], "y": ["y"]}},
            "abstractions": {"xx": ["x"]},
        }
    )
    data = Dataset(model, [[0, 0], [1, 0]], [1, 7], [[1, 0], [2, 0]])
    from factored_reco import check_consistency

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = check_consistency(model, data)
    assert report.to_dict()["abstractions"]["xx"]["relevant_actions"] == ["a1", "a7"]


def test_capacity_deep_nesting_is_a_clean_error(tmp_path):
    """deeply nested TOML raised RecursionError from tomllib."""
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(
        ModelFileError, match=r"deep\.toml: not valid for a model file: nested too deep"
    ):
        load_model(path)


def test_capacity_a_grid_taxi_layout_too_big_fails_before_allocating(monkeypatch):
    """``grid-taxi --width 10000 --height 10000`` allocated until MemoryError (28 GB); the
    layout's memory is estimated first (300 bytes a cell, measured)."""
    from factored_reco.envs import grid_taxi

    monkeypatch.setattr(grid_taxi, "available_memory", lambda: 2**30)
    with pytest.raises(
        CapacityError, match=r"a 10000 x 10000 grid-taxi layout needs about 27\.9 GiB"
    ):
        grid_taxi.GridTaxi.random(10_000, 10_000)
    assert grid_taxi.GridTaxi.random(5, 4).n_states > 0


def test_capacity_a_collection_that_outgrows_memory_stops_with_one_error(monkeypatch):
    """A tabular collect of 10^7 trajectories passed the one-step-each estimate and then ran
    the machine out of memory; each step's transitions are counted before they are stored."""
    from factored_reco import collect
    from factored_reco.data import _arguments

    monkeypatch.setattr(_arguments, "available_memory", lambda: 1000 * 160 * 3)
    with pytest.raises(CapacityError, match=r"rollout: \d+ transitions after 4 steps would need"):
        collect("taxi", 1000, seed=0)
    with pytest.raises(CapacityError, match=r"1000000 trajectories need at least 153 MiB"):
        collect("taxi", 10**6, seed=0)
