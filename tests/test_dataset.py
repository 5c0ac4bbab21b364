"""Data sets: validation, S_D and counts, abstraction, .npz/.csv round trips."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, DatasetError


def test_npz_and_csv_round_trip(taxi_data, tmp_path):
    for name in ("d.npz", "d.csv"):
        taxi_data.save(tmp_path / name)
        back = Dataset.load(tmp_path / name, taxi_data.model)
        for key in ("states", "actions", "next_states", "rewards", "terminated", "episode"):
            np.testing.assert_array_equal(getattr(back, key), getattr(taxi_data, key))


def test_visited_states_and_counts(taxi_model):
    s = [[0, 0, 0, 1], [0, 0, 0, 1], [1, 2, 3, 0]]
    data = Dataset(taxi_model, s, [2, 0, 5], [[0, 1, 0, 1], [1, 0, 0, 1], [1, 2, 3, 0]])
    assert data.n_visited == 2
    np.testing.assert_array_equal(data.action_counts, [[1, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1]])
    assert data.contains([[0, 1, 0, 1]]).tolist() == [False]  # reached only as s'
    ab = data.abstract("xy")
    np.testing.assert_array_equal(ab.states, [0, 0, 7])
    np.testing.assert_array_equal(ab.next_states, [1, 5, 7])
    np.testing.assert_array_equal(ab.action_counts()[0], [1, 0, 1, 0, 0, 0])


def test_episodes(taxi_data):
    assert taxi_data.n_episodes == 50
    first = taxi_data.first_episodes(10)
    assert first.n_episodes == 10 and len(first) < len(taxi_data)
    both = Dataset.concatenate([first, first])
    assert both.n_episodes == 20 and len(both) == 2 * len(first)


def test_episodes_from_terminated_flags(taxi_model):
    d = Dataset(
        taxi_model,
        [[0, 0, 0, 1]] * 3,
        [0, 0, 0],
        [[1, 0, 0, 1]] * 3,
        terminated=[True, False, True],
    )
    assert d.episode.tolist() == [0, 1, 1]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"states": [[0, 0, 0]]}, r"states must have shape \(T, 4\)"),
        ({"actions": [6]}, r"actions\[0\] = 6 is not an action index \(0..5"),
        (
            {"next_states": [[0, 5, 0, 0]]},
            r"next_states\[0, 1\] \(x\) = 5 is outside the domain 0..4",
        ),
        ({"states": [[0.0, 0, 0, 0]]}, "give value indices as integers"),
        ({"rewards": [np.nan]}, r"rewards\[0\] is nan"),
        ({"actions": [0, 1]}, r"actions must have shape \(1,\)"),
    ],
    ids=["shape", "action", "domain", "float", "nan", "length"],
)
def test_validation_messages(taxi_model, kwargs, message):
    base = {"states": [[0, 0, 0, 0]], "actions": [0], "next_states": [[1, 0, 0, 0]]}
    base.update(kwargs)
    with pytest.raises(DatasetError, match=message):
        Dataset(taxi_model, **base)


def test_data_set_is_read_only(taxi_data):
    with pytest.raises(ValueError):
        taxi_data.states[0, 0] = 1


def test_supervised_flags_round_trip_and_join(tmp_path, taxi_model):
    """The optional supervised column: .npz and .csv, select, concatenate (absent = none)."""
    labelled = Dataset(
        taxi_model,
        states=[[0, 0, 1, 2], [1, 0, 1, 2]],
        actions=[0, 0],
        next_states=[[1, 0, 1, 2], [2, 0, 1, 2]],
        supervised=[False, True],
    )
    for name in ("a.npz", "a.csv"):
        back = Dataset.load(labelled.save(tmp_path / name), taxi_model)
        np.testing.assert_array_equal(back.supervised, [False, True])
    assert "supervised" in labelled.to_csv().splitlines()[0].split(",")
    assert labelled.select([1]).supervised.tolist() == [True]
    plain = Dataset(taxi_model, states=[[3, 3, 0, 1]], actions=[1], next_states=[[2, 3, 0, 1]])
    assert plain.supervised is None and plain.n_supervised == 0
    assert "supervised" not in plain.to_csv()
    joined = Dataset.concatenate([plain, labelled])
    assert joined.supervised.tolist() == [False, False, True] and joined.n_supervised == 1
    assert Dataset.concatenate([plain, plain]).supervised is None
    with pytest.raises(DatasetError, match=r"supervised\[0\] = 2 is not a boolean"):
        Dataset(taxi_model, [[0, 0, 0, 0]], [0], [[1, 0, 0, 0]], supervised=[2])
