"""Model files: the bundled models, round trips, resolution of abstractions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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
    from factored_reco.model.factored_model import MODEL_DIRS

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


OK_ENDS = Path(__file__).resolve().parent / "data" / "models" / "ok_ends.toml"


def test_per_action_end_parents_parse_and_round_trip(tmp_path):
    """[dbn] reward/terminal/failure and [dbn.ends.ACTION] survive to_dict, to_toml and save."""
    m = load_model(OK_ENDS)
    dbn = m.dbn
    # variables named like the end nodes stay variables: [dbn.action.*] holds variables only
    assert m.variable_names == ("terminal", "failure")
    assert dbn.parents("failure", "jump") == ("terminal", "failure")
    assert dbn.terminal_parents("left") == () and dbn.terminal_parents("right") == ("terminal",)
    assert dbn.terminal_parents("jump") == ("terminal", "failure")
    assert dbn.failure_parents("left") == dbn.failure_parents("right") == ()
    assert dbn.failure_parents("jump") == ("failure",)
    assert dbn.reward_parents("left") == ("terminal",)
    assert dbn.reward_parents("jump") == ("terminal", "failure")
    d = m.to_dict()["dbn"]
    assert d["terminal"] == [] and d["failure"] == [] and d["reward"] == ["terminal"]
    assert d["ends"] == {
        "right": {"terminal": ["terminal"]},
        "jump": {
            "reward": ["terminal", "failure"],
            "terminal": ["terminal", "failure"],
            "failure": ["failure"],
        },
    }
    again = FactoredModel.from_dict(tomllib.loads(m.to_toml()))
    assert again.content_hash == m.content_hash and again.dbn.to_dict() == dbn.to_dict()
    saved = load_model(m.save(tmp_path / "ends.toml"))
    assert saved.content_hash == m.content_hash
    for a in m.actions:
        for node in ("reward", "terminal", "failure"):
            assert saved.dbn.end_parents(node, a) == dbn.end_parents(node, a), (a, node)
    # undeclared stays undeclared: the round trip does not invent [dbn] keys
    tiny = FactoredModel.from_dict(
        {
            "variables": {"a": {"size": 2}},
            "actions": {"names": ["go"]},
            "dbn": {"default": {"a": ["a"]}},
        }
    )
    assert set(tiny.to_dict()["dbn"]) == {"default"}
    assert "failure" not in tiny.to_toml() and "[dbn.ends" not in tiny.to_toml()


def _end_is_a_function_of(states, flags, columns) -> bool:
    """Whether the flag of every (state, action) is determined by the given state columns."""
    keys = np.unique(np.column_stack([states[:, columns], flags]), axis=0)
    return len(np.unique(keys[:, :-1], axis=0)) == len(keys)


@pytest.mark.parametrize("name", ["taxi", "taxi_rainy"])
def test_taxi_episode_end_matches_gymnasium_P(name):
    """Only a dropoff ends an episode (gymnasium's own P table), it needs all four variables
    to decide, and it always pays the goal's reward: no end is a failure."""
    import gymnasium as gym

    from factored_reco.model.space import FactoredSpace

    m = load_model(name)
    env = gym.make(m.env, **m.env_kwargs)
    P = env.unwrapped.P
    states = FactoredSpace(m.sizes).all_states()
    for a, action in enumerate(m.actions):
        rows, flags, rewards = [], [], []
        for s in range(m.n_states):
            for prob, _, r, term in P[s][a]:
                if prob > 0:
                    rows.append(s)
                    flags.append(term)
                    rewards.append(r)
        flags = np.array(flags, dtype=np.int64)
        parents = [m.variable_index(v) for v in m.dbn.terminal_parents(action)]
        assert _end_is_a_function_of(states[rows], flags, parents), action
        if flags.any():
            # none of the declared parents can be dropped
            for drop in parents:
                fewer = [c for c in parents if c != drop]
                assert not _end_is_a_function_of(states[rows], flags, fewer), (action, drop)
            assert set(np.array(rewards)[flags == 1]) == {20}
        else:
            assert m.dbn.terminal_parents(action) == ()
        assert m.dbn.failure_parents(action) == ()
    assert [a for a in m.actions if m.dbn.terminal_parents(a)] == ["dropoff"]
    env.close()
