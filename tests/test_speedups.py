"""Speed-ups that must not change results (issue 13): same draws, same tables, same values."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.stats import random_table

from factored_reco._consistency_stats import _strata_tables, _table_sampler
from factored_reco.solvers import (
    _stochastic_recovery,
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
        got = _table_sampler(row, col)(30, b_rng)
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
