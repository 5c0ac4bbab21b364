"""The Nearest Neighbor baseline: hand-built cases and a brute-force reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from factored_reco import REQUEST, Dataset, FactoredModel, load_model
from factored_reco.baselines.nearest_neighbor import NearestNeighborPolicy
from factored_reco.exceptions import AbstractionError, DatasetError, NotFittedError


def small_model():
    """Three variables of unequal sizes, three actions; not taxi."""
    return FactoredModel.from_dict(
        {
            "model": {"name": "small"},
            "variables": {"a": {"size": 4}, "b": {"size": 3}, "c": {"values": ["p", "q"]}},
            "actions": {"names": ["left", "right", "stay"]},
            "dbn": {"default": {"a": ["a"], "b": ["b"], "c": ["c"]}},
            "abstractions": {"ab": ["a", "b"], "bc": ["b", "c"]},
        }
    )


def brute_force_probabilities(model, keep, states, actions):
    """P(a | s) by loops: imitation on S_D, else uniform over nearest projections, counts within."""
    states = [tuple(map(int, s)) for s in states]
    in_d = {}
    for s, a in zip(states, actions):
        in_d.setdefault(s, np.zeros(model.n_actions))[a] += 1
    pooled = {}
    for s, a in zip(states, actions):
        pooled.setdefault(tuple(s[i] for i in keep), np.zeros(model.n_actions))[a] += 1
    out = []
    for s in itertools.product(*[range(n) for n in model.sizes]):
        if s in in_d:
            out.append(in_d[s] / in_d[s].sum())
            continue
        proj = [s[i] for i in keep]
        dists = {p: sum(abs(x - y) for x, y in zip(proj, p)) for p in pooled}
        best = min(dists.values())
        near = [p for p, d in dists.items() if d == best]
        out.append(sum(pooled[p] / pooled[p].sum() for p in near) / len(near))
    return np.array(out)


@pytest.mark.parametrize("abstraction", ["ab", "bc", ["a"]], ids=["ab", "bc", "a"])
def test_probabilities_equal_brute_force_on_a_small_model(abstraction, rng):
    model = small_model()
    keep = [model.variable_index(v) for v in model.abstraction(abstraction)]
    for _ in range(5):
        T = int(rng.integers(1, 12))
        states = np.stack([rng.integers(0, n, size=T) for n in model.sizes], axis=1)
        actions = rng.integers(0, 3, size=T)
        data = Dataset(model, states, actions, states)
        nn = NearestNeighborPolicy(model, abstraction).fit(data)
        all_states = np.array(list(itertools.product(*[range(n) for n in model.sizes])))
        probs = nn.action_probabilities(all_states)
        np.testing.assert_array_equal(probs[:, REQUEST], 0.0)  # it never asks
        np.testing.assert_allclose(
            probs[:, :REQUEST],
            brute_force_probabilities(model, keep, states, actions),
            atol=1e-12,
        )


def test_taxi_probabilities_equal_brute_force(taxi_model, taxi_data):
    nn = NearestNeighborPolicy(taxi_model, "xy").fit(taxi_data)
    ref = brute_force_probabilities(taxi_model, [0, 1], taxi_data.states, taxi_data.actions)
    np.testing.assert_allclose(
        nn.action_probabilities(ids=np.arange(500))[:, :REQUEST], ref, atol=1e-12
    )


def test_hand_built_ties_and_pooling(taxi_model):
    # two data states at (y, x) = (0, 0) (different passengers, pooled) and one at (2, 2)
    data = Dataset(
        taxi_model,
        states=[[0, 0, 0, 1], [0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 0, 1]],
        actions=[0, 2, 2, 3],
        next_states=[[1, 0, 0, 1], [0, 1, 1, 1], [0, 1, 1, 1], [2, 1, 0, 1]],
    )
    nn = NearestNeighborPolicy(taxi_model, ("y", "x"), seed=0).fit(data)
    p = nn.action_probabilities([[0, 1, 3, 2], [1, 1, 3, 2], [4, 4, 3, 2], [0, 0, 1, 1]])
    np.testing.assert_array_equal(p[:, REQUEST], 0.0)
    p = p[:, :REQUEST]  # the actions' columns
    # (0, 1): nearest is (0, 0), pooled counts south 1, east 2
    np.testing.assert_allclose(p[0], [1 / 3, 0, 2 / 3, 0, 0, 0])
    # (1, 1): (0, 0) and (2, 2) both at distance 2: uniform over the two, counts within each
    np.testing.assert_allclose(p[1], [1 / 6, 0, 1 / 3, 1 / 2, 0, 0])
    # (4, 4): nearest (2, 2)
    np.testing.assert_allclose(p[2], [0, 0, 0, 1, 0, 0])
    # in S_D: the imitation policy of that ground state only (east twice)
    np.testing.assert_allclose(p[3], [0, 0, 1, 0, 0, 0])
    assert nn.nearest_distance_[1 * 5 + 1] == 2


def test_sampling_follows_the_probabilities_and_the_seed(taxi_model):
    data = Dataset(
        taxi_model,
        states=[[0, 0, 0, 1], [2, 2, 0, 1]],
        actions=[0, 3],
        next_states=[[1, 0, 0, 1], [2, 1, 0, 1]],
    )
    state = np.array([[1, 1, 3, 2]] * 20_000)
    a = NearestNeighborPolicy(taxi_model, seed=4).fit(data).act_batch(state)
    assert set(np.unique(a).tolist()) == {0, 3}
    assert abs(np.mean(a == 0) - 0.5) < 0.02
    b = NearestNeighborPolicy(taxi_model, seed=4).fit(data).act_batch(state)
    np.testing.assert_array_equal(a, b)
    ids = (
        NearestNeighborPolicy(taxi_model, seed=4)
        .fit(data)
        .act_ids(np.full(20_000, 1 * 100 + 1 * 20 + 3 * 4 + 2))
    )
    np.testing.assert_array_equal(a, ids)


def test_never_requests_and_acts_like_imitation_on_the_data(taxi_model, taxi_data):
    from factored_reco.agents.imitation import ImitationPolicy

    nn = NearestNeighborPolicy(taxi_model, "xy", seed=1).fit(taxi_data)
    all_ids = np.arange(500)
    assert (nn.act_ids(all_ids) >= 0).all()
    sd = taxi_data.visited_ids
    imit = ImitationPolicy(greedy=True).fit(taxi_data)
    # the expert is deterministic, so imitation on S_D is deterministic too
    np.testing.assert_array_equal(nn.act_ids(sd), imit.act_ids(sd))


def test_errors(taxi_model):
    empty = Dataset(
        taxi_model, np.zeros((0, 4), dtype=int), np.zeros(0, dtype=int), np.zeros((0, 4), dtype=int)
    )
    with pytest.raises(DatasetError, match="at least one transition"):
        NearestNeighborPolicy(taxi_model).fit(empty)
    with pytest.raises(NotFittedError, match="call fit"):
        NearestNeighborPolicy(taxi_model).act([0, 0, 0, 0])
    with pytest.raises(AbstractionError, match="unknown abstraction 'z'"):
        NearestNeighborPolicy(taxi_model, "z")
    with pytest.raises(AbstractionError, match="unknown variable 'w'"):
        NearestNeighborPolicy(load_model("taxi"), ["y", "w"])
