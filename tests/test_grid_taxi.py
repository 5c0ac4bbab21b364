"""GridTaxi: gymnasium's Taxi at 5x5, seeded random layouts, the shortest-path expert, model files."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import load_model
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.exceptions import ConfigError
from factored_reco.experts import ShortestPathExpert


@pytest.mark.parametrize("slip", [0.0, 0.2], ids=["dry", "rainy"])
def test_standard_layout_equals_gymnasium_taxi(slip):
    ours = GridTaxi.standard(slip=slip).dynamics()
    ref = taxi_dynamics(is_rainy=slip > 0)  # gymnasium's own P table
    for name in ("probs", "next_states", "rewards", "terminated", "initial"):
        a, b = getattr(ours, name), getattr(ref, name)
        assert a.shape == b.shape and np.array_equal(a, b), name


def test_standard_model_matches_the_bundled_taxi_model():
    ours, bundled = GridTaxi.standard().model(), load_model("taxi")
    assert ours.variable_names == bundled.variable_names
    assert ours.sizes.tolist() == bundled.sizes.tolist()
    assert [v.values for v in ours.variables] == [v.values for v in bundled.variables]
    assert ours.actions == bundled.actions
    for a in ours.actions:
        for v in ours.variable_names:
            assert ours.dbn.parents(v, a) == bundled.dbn.parents(v, a), (a, v)


def test_random_layouts_are_seeded_and_connected():
    a = GridTaxi.random(9, 7, 5, 3, wall_density=0.6, seed=3)
    b = GridTaxi.random(9, 7, 5, 3, wall_density=0.6, seed=3)
    c = GridTaxi.random(9, 7, 5, 3, wall_density=0.6, seed=4)
    assert np.array_equal(a.wall_east, b.wall_east) and a.locations == b.locations
    assert not (
        np.array_equal(a.wall_east, c.wall_east) and np.array_equal(a.wall_south, c.wall_south)
    )
    assert a.wall_east[:, -1].all() and a.wall_south[-1].all()  # the border
    assert a.wall_east[:, :-1].any() and a.wall_south[:-1].any()
    assert (a.location_distances >= 0).all()  # every cell reaches every location
    # moves never cross a wall, and walls block both ways
    y, x = np.divmod(np.arange(a.n_cells), a.width)
    east = a.next_cell[2]
    assert np.array_equal(east != np.arange(a.n_cells), ~a.wall_east.ravel())
    west_of_east = a.next_cell[3][east]
    assert np.array_equal(
        west_of_east[east != np.arange(a.n_cells)], np.flatnonzero(east != np.arange(a.n_cells))
    )


def brute_outcomes(taxi: GridTaxi, s, a):
    """Taxi's rules for one state, written out as in gymnasium's taxi.py."""
    y, x, p, d = (int(v) for v in s)
    P = taxi.n_locations
    loc = taxi.locations

    def move(y, x, m):
        dy, dx = [(1, 0), (-1, 0), (0, 1), (0, -1)][m]
        if m == 0 and (y == taxi.height - 1 or taxi.wall_south[y, x]):
            return y, x
        if m == 1 and (y == 0 or taxi.wall_south[y - 1, x]):
            return y, x
        if m == 2 and (x == taxi.width - 1 or taxi.wall_east[y, x]):
            return y, x
        if m == 3 and (x == 0 or taxi.wall_east[y, x - 1]):
            return y, x
        return y + dy, x + dx

    if a < 4:
        out = {}
        ny, nx = move(y, x, a)
        if taxi.slip == 0:
            return {(ny, nx, p, d): 1.0}, -1.0, False
        blocked = (ny, nx) == (y, x)
        left, right = {0: (2, 3), 1: (3, 2), 2: (1, 0), 3: (0, 1)}[a]
        for (cy, cx), w in (
            ((ny, nx), 1 - taxi.slip),
            ((y, x) if blocked else move(y, x, left), taxi.slip / 2),
            ((y, x) if blocked else move(y, x, right), taxi.slip / 2),
        ):
            out[(cy, cx, p, d)] = out.get((cy, cx, p, d), 0.0) + w
        return out, -1.0, False
    if a == 4:
        if p < P and (y, x) == loc[p]:
            return {(y, x, P, d): 1.0}, -1.0, False
        return {(y, x, p, d): 1.0}, -10.0, False
    if p == P and (y, x) == loc[d]:
        return {(y, x, d, d): 1.0}, 20.0, True
    if p == P and (y, x) in loc:
        return {(y, x, loc.index((y, x)), d): 1.0}, -1.0, False
    return {(y, x, p, d): 1.0}, -10.0, False


@pytest.mark.parametrize("slip", [0.0, 0.3], ids=["dry", "slippery"])
def test_vectorized_outcomes_equal_the_rules_state_by_state(slip):
    taxi = GridTaxi.random(4, 3, 3, 2, wall_density=0.5, slip=slip, seed=1)
    dyn = taxi.dynamics()
    states = taxi.space.all_states()
    for i, s in enumerate(states):
        for a in range(6):
            want, r, t = brute_outcomes(taxi, s, a)
            got = {}
            for k in range(dyn.n_outcomes):
                if dyn.probs[i, a, k] > 0:
                    key = tuple(taxi.space.decode(dyn.next_states[i, a, k]).tolist())
                    got[key] = got.get(key, 0.0) + dyn.probs[i, a, k]
                    assert dyn.rewards[i, a, k] == r and dyn.terminated[i, a, k] == t
            assert got.keys() == want.keys(), (s, a)
            for key in want:
                assert got[key] == pytest.approx(want[key], abs=1e-15)


def test_dbn_declares_every_dependency():
    """Each next-slice variable depends only on its declared parents (checked on the full table)."""
    for slip in (0.0, 0.2):
        taxi = GridTaxi.random(5, 4, 3, 3, wall_density=0.5, slip=slip, seed=2)
        model, dyn = taxi.model(), taxi.dynamics()
        states = taxi.space.all_states()
        nxt = taxi.space.decode(dyn.next_states)  # (S, A, K, 4)
        for a, name in enumerate(model.actions):
            for v, var in enumerate(model.variable_names):
                parents = [model.variable_index(p) for p in model.dbn.parents(var, name)]
                # distribution of v' given the full state must be a function of the parents
                dist = np.zeros((len(states), model.sizes[v]))
                for k in range(dyn.n_outcomes):
                    np.add.at(dist, (np.arange(len(states)), nxt[:, a, k, v]), dyn.probs[:, a, k])
                key = states[:, parents] @ np.cumprod(
                    [1] + [int(model.sizes[p]) for p in parents[:-1]]
                )
                for g in np.unique(key):
                    rows = dist[key == g]
                    assert np.allclose(rows, rows[0]), (name, var)


def test_sizes_without_tables():
    big = GridTaxi.random(100, 100, 39, 25, seed=0)
    assert big.n_states == 10_000_000
    with pytest.raises(ConfigError, match="builds tables up to max_states"):
        big.dynamics()
    rng = np.random.default_rng(0)
    states = big.sample_initial(100_000, rng)
    acts = ShortestPathExpert(big).act_batch(states)
    assert acts.shape == (100_000,) and ((acts >= 0) & (acts < 6)).all()
    s2, r, t = big.step(states, acts)
    assert s2.shape == states.shape and not t.any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_locations": 1}, "n_locations must be in 2"),
        ({"n_locations": 3, "n_destinations": 4}, "n_destinations must be in 1..n_locations"),
        ({"slip": 1.0}, "slip must satisfy 0 <= slip < 1"),
        ({"wall_density": 1.5}, "wall_density must be in"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        GridTaxi.random(4, 4, **kwargs)
