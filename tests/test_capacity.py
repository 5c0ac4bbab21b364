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
