"""Mixed-radix indexing against gymnasium's own Taxi encode/decode."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

from factored_reco.model.space import AbstractionIndex, FactoredSpace, column_ids, radix_multipliers


def test_round_trip_every_taxi_state_and_gymnasium_encoding(taxi_model):
    env = gym.make("Taxi-v4").unwrapped
    space = FactoredSpace(taxi_model.sizes)
    ids = np.arange(space.n)
    states = space.decode(ids)
    np.testing.assert_array_equal(space.encode(states), ids)
    expected = np.array([env.decode(int(i)) for i in ids])
    np.testing.assert_array_equal(states, expected)
    np.testing.assert_array_equal(space.encode(expected), [env.encode(*s) for s in expected])


@pytest.mark.parametrize("sizes", [[2], [3, 1, 4], [2, 3, 4, 5], [7, 2]])
def test_all_states_in_itertools_order(sizes):
    space = FactoredSpace(sizes)
    np.testing.assert_array_equal(space.all_states(), list(itertools.product(*map(range, sizes))))


@pytest.mark.parametrize("keep", [[0], [1, 3], [0, 1, 2], [2], [0, 1, 2, 3]])
def test_abstraction_split_and_recombine(keep):
    space = FactoredSpace([3, 2, 4, 2])
    ab = AbstractionIndex(space, keep)
    states = space.all_states()
    a, c = ab.split(states)
    np.testing.assert_array_equal(a, FactoredSpace(space.sizes[keep]).encode(states[:, keep]))
    np.testing.assert_array_equal(ab.ground_ids(a, c), space.encode(states))
    a2, c2 = ab.split_ids(space.encode(states))
    np.testing.assert_array_equal(a2, a)
    np.testing.assert_array_equal(c2, c)
    G = ab.ground_id_matrix()
    assert G.shape == (ab.n_abstract, ab.n_context)
    np.testing.assert_array_equal(np.sort(G.ravel()), np.arange(space.n))
    assert ab.n_abstract * ab.n_context == space.n


def test_multipliers_and_bad_sizes():
    np.testing.assert_array_equal(radix_multipliers([4]), [1])
    with pytest.raises(ValueError, match="integers >= 1"):
        FactoredSpace([3, 0])
    with pytest.raises(ValueError, match="keep must name variables 0..1"):
        AbstractionIndex(FactoredSpace([2, 2]), [2])


@pytest.mark.parametrize("dtype", [np.int64, np.int8])
def test_column_ids_are_the_mixed_radix_ids_of_the_columns_in_the_order_given(dtype):
    rng = np.random.default_rng(0)
    sizes = np.array([5, 7, 3, 11, 2])
    states = (rng.random((200, 5)) * sizes).astype(dtype)
    for cols in ([3, 0], [4, 1, 2], [0, 1, 2, 3, 4], [2]):
        ref = states[:, cols].astype(np.int64) @ radix_multipliers(sizes[cols])
        np.testing.assert_array_equal(column_ids(states, cols, sizes), ref)
    np.testing.assert_array_equal(
        column_ids(states, [0, 1, 2, 3, 4], sizes), FactoredSpace(sizes).encode(states)
    )
    assert column_ids(states, [], sizes).tolist() == [0] * 200
