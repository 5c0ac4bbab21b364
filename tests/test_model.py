"""Model files: the bundled models, round trips, resolution of abstractions."""

from __future__ import annotations

import pytest
import tomllib

from factored_reco import FactoredModel, ModelFileError, bundled_models, load_model
from factored_reco.exceptions import AbstractionError


@pytest.mark.parametrize("name", bundled_models())
def test_bundled_models_round_trip_through_toml(name, tmp_path):
    m = load_model(name)
    again = FactoredModel.from_dict(tomllib.loads(m.to_toml()))
    assert again.content_hash == m.content_hash
    assert again.variable_names == m.variable_names and again.abstractions == m.abstractions
    path = m.save(tmp_path / f"{name}.toml")
    assert load_model(path).content_hash == m.content_hash


def test_load_by_name_and_by_path(taxi_model):
    from factored_reco.model import MODEL_DIRS

    path = next(d / "taxi.toml" for d in MODEL_DIRS if (d / "taxi.toml").exists())
    assert load_model(str(path)).content_hash == taxi_model.content_hash
    assert load_model(taxi_model) is taxi_model


def test_taxi_model_describes_gymnasium_taxi(taxi_model):
    assert taxi_model.variable_names == ("y", "x", "passenger", "destination")
    assert taxi_model.actions == ("south", "north", "east", "west", "pickup", "dropoff")
    assert taxi_model.n_states == 500 and taxi_model.env == "Taxi-v4"
    assert taxi_model.abstractions == {
        "y": ("y",),
        "xy": ("y", "x"),
        "xyp": ("y", "x", "passenger"),
    }
    assert taxi_model.grid == ("y", "x")


def test_abstraction_resolution(taxi_model):
    assert taxi_model.abstraction(["passenger", "y"]) == ("y", "passenger")
    assert taxi_model.abstraction("destination") == ("destination",)
    assert taxi_model.abstract_size("xyp") == 125
    assert taxi_model.abstraction_name(("y", "x")) == "xy"
    assert taxi_model.abstraction_name(("y", "destination")) == "y+destination"
    with pytest.raises(
        AbstractionError, match=r"unknown variable 'z' \(variables: y, x, passenger, destination\)"
    ):
        taxi_model.abstraction(["y", "z"])
    with pytest.raises(AbstractionError, match="names a variable twice"):
        taxi_model.abstraction(["y", "y"])
    with pytest.raises(AbstractionError, match="at least one variable"):
        taxi_model.abstraction([])


def test_continuous_variables():
    m = FactoredModel.from_dict(
        {
            "variables": {"px": {"low": 0.0, "high": 10.0, "weight": 2.0}, "mode": {"size": 2}},
            "actions": {"names": ["a", "b"]},
            "dbn": {"default": {"px": ["px"], "mode": ["mode"]}},
        }
    )
    assert not m.is_discrete and m.weights.tolist() == [2.0, 1.0]
    assert m.lows.tolist() == [0.0, 0.0] and m.highs.tolist() == [10.0, 1.0]
    with pytest.raises(ModelFileError, match="needs a tabular model"):
        _ = m.n_states


def test_error_names_file_key_and_allowed_values(tmp_path):
    text = tmp_path / "m.toml"
    text.write_text(
        '[variables]\ny = { size = 5 }\nx = { size = 5 }\n[actions]\nnames = ["a"]\n'
        '[dbn.default]\ny = ["y"]\nx = ["z"]\n'
    )
    with pytest.raises(
        ModelFileError,
        match=r"m.toml: \[dbn.default\] x: parent 'z' is not a variable \(variables: y, x\)",
    ):
        load_model(text)


@pytest.mark.parametrize("name", ["action", "episode", "next_y"])
def test_names_of_data_set_columns_are_reserved(name):
    """Regression: a variable named like a CSV column made to_csv write a file from_csv refused."""
    variables = {"y": {"size": 2}, name: {"size": 2}}
    with pytest.raises(ModelFileError, match=rf"'{name}' is reserved for a data set column"):
        FactoredModel.from_dict(
            {
                "variables": variables,
                "actions": {"names": ["a"]},
                "dbn": {"default": {v: [v] for v in variables}},
            }
        )
