"""Speed-ups that must not change results: same draws, same tables, same values."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.stats import random_table

from factored_reco.consistency._statistics import _strata_tables, _table_sampler
from factored_reco.recovery.solve import _stochastic_recovery
from factored_reco.solvers import (
    discounted_reach_values,
    shortest_path_lengths,
    value_iteration,
    values_from_distances,
)

GAMMA = 0.95


def strata_tables_reference(strata, rows, cols):
    """One table per stratum where both the row and the column value vary, by brute force."""
    out, ids = [], []
    for s in np.unique(strata):
        sel = strata == s
        ru, ri = np.unique(rows[sel], return_inverse=True)
        cu, ci = np.unique(cols[sel], return_inverse=True)
        if len(ru) < 2 or len(cu) < 2:
            continue
        t = np.zeros((len(ru), len(cu)), dtype=np.int64)
        np.add.at(t, (ri, ci), 1)
        out.append(t)
        ids.append(int(s))
    return out, np.array(ids, dtype=np.int64)


@pytest.mark.parametrize("seed", range(6))
def test_strata_tables_equal_the_brute_force_tables(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 500))
    strata = rng.integers(0, rng.integers(1, 40), n) * 3
    rows = rng.integers(0, rng.integers(1, 6), n) * 7 - 5
    cols = rng.integers(0, rng.integers(1, 5), n) + 2
    got, got_ids = _strata_tables(strata, rows, cols, return_ids=True)
    want, want_ids = strata_tables_reference(strata, rows, cols)
    np.testing.assert_array_equal(got_ids, want_ids)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype
        np.testing.assert_array_equal(g, w)


def test_strata_tables_of_no_rows():
    empty = np.zeros(0, dtype=np.int64)
    tables, ids = _strata_tables(empty, empty, empty, return_ids=True)
    assert tables == [] and len(ids) == 0


@pytest.mark.parametrize("seed", range(4))
def test_table_sampler_draws_what_scipy_random_table_draws(seed):
    """The direct sampler consumes the generator exactly as random_table(...).rvs does."""
    rng = np.random.default_rng(seed)
    for _ in range(40):
        k, m = rng.integers(2, 5, size=2)
        row = rng.integers(0, 25, size=k)
        row[0] += 1
        col = np.bincount(rng.integers(0, m, size=row.sum()), minlength=m)
        a_rng, b_rng = np.random.default_rng(seed + 100), np.random.default_rng(seed + 100)
        want = random_table(row, col).rvs(size=30, random_state=a_rng)
        got = _table_sampler(row, col)(30, b_rng).reshape(want.shape)  # (size, cells)
        np.testing.assert_array_equal(got, want)
        assert a_rng.random() == b_rng.random()  # the same state afterwards


def test_values_from_distances_equal_the_power_table():
    d = np.array([[0, 3, -1], [7, -1, 1]], dtype=np.int16)
    np.testing.assert_array_equal(values_from_distances(d, 0.9), discounted_reach_values(d, 0.9))
    assert values_from_distances(np.full((2, 2), -1, dtype=np.int16), 0.9).sum() == 0


@pytest.mark.parametrize("p_stay", [0.0, 0.6])
def test_stochastic_solver_on_long_chains_equals_plain_value_iteration(p_stay):
    """Chains of 300 states (each column's goal at a different place), slips back and stays.

    Long chains are the worst case for sweeps in a row order shared by every
    column: the solver must still reach plain value iteration's fixed point
    (to 1e-9) and its exact recoverable set.
    """
    n, m = 300, 70
    rng = np.random.default_rng(int(p_stay * 10))
    fwd, back = np.arange(n) + 1, np.arange(n) - 1
    fwd[-1], back[0] = n - 1, 0
    rows = np.repeat(np.arange(n), 3)
    # "forward": one step on with 0.8 (less the stay), back with 0.2, stay otherwise
    p = np.column_stack([np.full(n, 0.8 - p_stay * 0.8), np.full(n, 0.2), np.full(n, p_stay * 0.8)])
    cols = np.column_stack([fwd, back, np.arange(n)])
    M_f = sp.csr_matrix((p.ravel(), (rows, cols.ravel())), shape=(n, n))
    M_b = sp.csr_matrix(
        (p.ravel(), (rows, np.column_stack([back, fwd, np.arange(n)]).ravel())), (n, n)
    )
    M_f.sum_duplicates()
    M_b.sum_duplicates()
    goal = np.zeros((n, m), dtype=bool)
    goal[rng.integers(0, n, size=m), np.arange(m)] = True
    goal[:, -1] = False  # a context without any goal: all zero
    priority = np.tile(np.arange(2), (n, 1))
    V, d, pol, sweeps, residual = _stochastic_recovery(
        [M_f, M_b], goal, priority, GAMMA, 1e-12, 100_000, np.int8
    )
    ref = value_iteration([M_f, M_b], gamma=GAMMA, fixed=goal, tol=1e-13)
    assert ref.converged and residual * GAMMA / (1 - GAMMA) <= 1e-12
    np.testing.assert_allclose(V, ref.values, atol=1e-9, rtol=0)
    d_ref = shortest_path_lengths([M_f, M_b], goal)
    np.testing.assert_array_equal(d, d_ref)
    # the recoverable set is exact: the pairs where plain value iteration is positive
    # (values far below tol, down to 1e-61 here, may stay 0 in the fast solver)
    np.testing.assert_array_equal(d >= 0, ref.values > 0)
    assert (V[:, -1] == 0).all() and (pol[:, -1] == -1).all()
    assert (pol[d_ref > 0] >= 0).all() and (pol[d_ref <= 0] == -1).all()


# --- the consistency check's speed-ups (linear in the data) ----------------------


@pytest.mark.parametrize("seed", range(4))
def test_pair_codes_order_and_multi_outcome_groups_equal_unique_axis0(seed):
    """1-D pair codes sort like the stacked pairs; groups with two outcomes by brute force."""
    from factored_reco.consistency._statistics import _multi_outcome_groups, _pair_codes

    rng = np.random.default_rng(seed)
    hi = [5, 2**40][seed % 2]  # large minors take the ranks path (codes would overflow)
    major = rng.integers(0, 2**31 if seed % 2 else 50, size=3000)
    minor = rng.integers(0, hi, size=3000)
    codes, radix = _pair_codes(major, minor)
    np.testing.assert_array_equal(codes // radix, major)
    pairs = np.stack([major, minor], axis=1)
    ref_u, ref_inv = np.unique(pairs, axis=0, return_inverse=True)
    u, inv = np.unique(codes, return_inverse=True)
    assert len(u) == len(ref_u)
    np.testing.assert_array_equal(inv.ravel(), ref_inv.ravel())  # the same lexicographic order
    keys = rng.integers(0, 300, size=3000)
    out = rng.integers(0, 2, size=3000) * (keys % 3 == 0)  # every third key may vary
    want = [k for k in np.unique(keys) if len(np.unique(out[keys == k])) > 1]
    assert _multi_outcome_groups(keys, out).tolist() == want


def test_g_by_the_tlogt_table_equals_the_g_statistic():
    from factored_reco.consistency._statistics import _g_null, _g_statistic

    rng = np.random.default_rng(0)
    for _ in range(30):
        row = rng.integers(1, 30, size=rng.integers(2, 5))
        col = np.bincount(rng.integers(0, 3, size=row.sum()), minlength=3)
        col = col[col > 0]
        if len(col) < 2:
            continue
        draws = _table_sampler(row, col)(50, rng).reshape(50, len(row), len(col))
        np.testing.assert_allclose(
            _g_null(draws, row, col), _g_statistic(draws, row, col), rtol=1e-10, atol=1e-9
        )


def _mixed_tables(rng, shift: float):
    """Stratified 2 x 3 tables: two dense strata (hundreds of rows) and five sparse ones."""
    tables = []
    for n in (400, 300, 6, 5, 8, 7, 6):
        p = np.array([[0.5, 0.3, 0.2], [0.5 - shift, 0.3, 0.2 + shift]])
        t = np.stack([rng.multinomial(n // 2, p[0]), rng.multinomial(n - n // 2, p[1])])
        tables.append(t)
    return tables


@pytest.mark.parametrize("shift", [0.0, 0.08, 0.2])
def test_dense_tables_by_chi_square_agree_with_monte_carlo_over_every_table(shift):
    """Cochran's rule per table: the hybrid p-value is the all-Monte-Carlo one up to MC error."""
    from factored_reco.consistency._statistics import _Test

    rng = np.random.default_rng(int(shift * 100))
    tables = _mixed_tables(rng, shift)
    n = 20_000
    split = _Test([t.copy() for t in tables]).run(np.random.default_rng(1), n, split=True)
    full = _Test([t.copy() for t in tables]).run(np.random.default_rng(2), n, split=False)
    assert split.method == full.method == "monte-carlo"
    assert len(split.dense) == 2 and not full.dense
    assert split.statistic == full.statistic
    p = full.p_value
    se = np.sqrt(max(p * (1 - p), 1 / n) / n)
    # the chi-square law of the dense strata is itself an approximation: a little slack
    assert abs(split.p_value - p) <= 5 * se + 0.1 * p, (split.p_value, p)


def test_a_test_without_dense_tables_draws_what_it_drew_before():
    """Only sparse tables: the same draws, p-value and generator state with and without split."""
    from factored_reco.consistency._statistics import _Test

    rng = np.random.default_rng(5)
    tables = [
        np.stack([rng.multinomial(4, [0.5, 0.5]), rng.multinomial(3, [0.5, 0.5])]) for _ in range(6)
    ]
    a_rng, b_rng = np.random.default_rng(9), np.random.default_rng(9)
    a = _Test([t.copy() for t in tables]).run(a_rng, 1999, split=True)
    b = _Test([t.copy() for t in tables]).run(b_rng, 1999, split=False)
    assert a.method == "monte-carlo" and a.p_value == b.p_value
    assert a_rng.random() == b_rng.random()


@pytest.fixture(scope="module")
def rainy_data():
    from factored_reco.data.collection import collect

    return collect("taxi_rainy", 400, seed=1, epsilon=0.2)


def test_check_verdicts_unchanged_by_the_dense_split(rainy_data, monkeypatch):
    """The per-table rule changes no verdict and no violation of the rainy taxi check."""
    import factored_reco.consistency._report as consistency
    from factored_reco import check_consistency

    def summary(report):
        return {
            name: (
                c.verdict,
                sorted((v.abstract_state, v.action) for v in c.empirical_violations),
                c.recoverable_states,
            )
            for name, c in report.checks.items()
        }

    from factored_reco.consistency._statistics import _Test

    mixed = []
    run = _Test.run

    def spy(self, *args, **kwargs):
        out = run(self, *args, **kwargs)
        mixed.append(bool(out.dense))
        return out

    monkeypatch.setattr(_Test, "run", spy)
    new = check_consistency("taxi_rainy", rainy_data, warn=False)
    assert any(mixed)  # some test mixed dense and sparse tables
    monkeypatch.setattr(consistency, "_SPLIT_DENSE", False)
    old = check_consistency("taxi_rainy", rainy_data, warn=False)
    assert summary(new) == summary(old)
    assert any(c.empirical_violations for c in new.checks.values())  # the tests did decide


def test_recoverable_counts_from_reachability_equal_the_solved_ones(rainy_data):
    """The check counts recoverable states without value iteration; the solution agrees."""
    from factored_reco import check_consistency
    from factored_reco.recovery.mdp import RecoveryMDP

    report = check_consistency("taxi_rainy", rainy_data, warn=False)
    for name, c in report.checks.items():
        sol = RecoveryMDP.build(report.model, rainy_data, name).solve(0.95)
        assert (c.recoverable_states, c.unrecoverable_states) == (
            sol.n_recoverable,
            sol.n_unrecoverable,
        )
        assert c.solution.n_recoverable == sol.n_recoverable  # solved on first access
        np.testing.assert_allclose(c.solution.values, sol.values, atol=1e-12)


def test_reco_agent_fit_with_the_checks_solutions_acts_as_a_fresh_fit(rainy_data):
    from factored_reco import RecoAgent, check_consistency

    report = check_consistency("taxi_rainy", rainy_data, warn=False)
    reused = RecoAgent("taxi_rainy", abstractions=["xy", "xyp"], seed=0).fit(
        rainy_data, solutions=report
    )
    fresh = RecoAgent("taxi_rainy", abstractions=["xy", "xyp"], seed=0).fit(rainy_data)
    assert all(s is report[s.mdp.name].solution for s in reused.solutions_)
    states = rainy_data.space.decode(np.arange(rainy_data.space.n))
    np.testing.assert_array_equal(reused.act_batch(states), fresh.act_batch(states))


@pytest.mark.parametrize("n_planes", [1, 5, 8, 9, 16])
def test_bit_plane_decoding_equals_unpackbits(n_planes):
    """_unpack_planes (table look-ups in row chunks) equals decoding every bit with np.unpackbits."""
    from factored_reco._bfs import _unpack_planes

    rng = np.random.default_rng(n_planes)
    for n, W, m in [(1, 1, 1), (5, 1, 64), (7, 2, 100), (3, 3, 192), (40_000, 1, 37)]:
        planes = [rng.integers(0, 2**64, size=(n, W), dtype=np.uint64) for _ in range(n_planes)]
        want = np.zeros((n, m), dtype=np.uint32)
        for j, p in enumerate(planes):
            bits = np.unpackbits(p.view(np.uint8).reshape(n, -1), axis=1, bitorder="little")
            want |= bits[:, :m].astype(np.uint32) << j
        got = _unpack_planes(planes, m)
        assert got.dtype == (np.uint8 if n_planes <= 8 else np.uint16)
        np.testing.assert_array_equal(got, want)


def test_reach_scatter_equals_fancy_indexing():
    """_Reach.scatter (columns placed in row chunks) equals out[np.ix_(rows, cols)] = part."""
    from factored_reco._bfs import _Reach

    rng = np.random.default_rng(0)
    for n, m in [(3, 2), (50, 7), (400, 1000)]:
        rows = np.sort(rng.choice(n, max(1, n - 2), replace=False))
        cols = np.sort(rng.choice(m, max(1, m // 2), replace=False))
        part = rng.integers(0, 100, size=(len(rows), len(cols))).astype(np.int16)
        for r in (rows, None):
            reach = _Reach(n, m, r, [], None, 0, cols=cols)
            want = np.full((n, m), -1, dtype=np.int16)
            want[np.ix_(np.arange(n) if r is None else r, cols)] = (
                part if r is not None else rng.integers(0, 100, size=(n, len(cols)))
            )
            src = want[np.ix_(np.arange(n) if r is None else r, cols)]
            np.testing.assert_array_equal(reach.scatter(src, -1, np.int16), want)
