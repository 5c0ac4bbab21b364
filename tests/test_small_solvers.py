"""The solvers' shortcuts for small problems give what the general paths give, bit for bit.

A recovery MDP of a few hundred pairs (every cell of the taxi experiment
solves three) is dominated by the fixed cost of the general searches, and a
policy evaluation of a small MDP by scipy's per-call overhead; the solvers
take shortcuts there. Each is checked against the general path (kept here
as the reference), the compiled kernel where numba is installed, and brute
force.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from factored_reco import Dataset, RecoveryMDP, load_model
from factored_reco.data.collection import collect
from factored_reco.recovery import _jit
from factored_reco.recovery.solve import (
    DENSE_MAX_WORK,
    _dense_deterministic_recovery,
    _deterministic_recovery,
    _deterministic_successors,
)
from factored_reco.solvers import _policy_matrix, evaluate_policy, shortest_path_lengths
from tests.reference import bfs_distances, dense_recovery_mdp
from tests.test_kernel import random_deterministic


@pytest.mark.parametrize("seed", range(25))
def test_dense_bfs_equals_the_bit_parallel_bfs(seed):
    """Distances (and their dtype) and the recorded policy, on random problems with self-loops and unseen rows."""
    rng = np.random.default_rng(seed)
    n, m, A = int(rng.integers(1, 60)), int(rng.integers(1, 90)), int(rng.integers(1, 7))
    mats, goal, priority = random_deterministic(rng, n, m, A)
    dn, pn = _deterministic_recovery(mats, goal, priority, np.int8, engine="numpy")
    succ = _deterministic_successors(mats, n)
    dd, pd = _dense_deterministic_recovery(succ, goal, priority, np.int8)
    assert dd.dtype == dn.dtype and pd.dtype == pn.dtype
    np.testing.assert_array_equal(dd, dn)
    np.testing.assert_array_equal(pd, pn)
    np.testing.assert_array_equal(dd, shortest_path_lengths(mats, goal))
    if _jit.available():
        dc, pc = _deterministic_recovery(mats, goal, priority, np.int8, engine="compiled")
        np.testing.assert_array_equal(dd, dc)
        np.testing.assert_array_equal(pd, pc)


@pytest.mark.parametrize("seed", range(25))
def test_compiled_small_search_equals_the_dense_bfs(seed):
    """Where numba is loaded, small problems run compiled: the same distances, dtype and policy."""
    pytest.importorskip("numba")
    bfs = _jit.kernel("recovery._bfs_kernel")
    rng = np.random.default_rng(seed)
    n, m, A = int(rng.integers(1, 60)), int(rng.integers(1, 90)), int(rng.integers(1, 7))
    mats, goal, priority = random_deterministic(rng, n, m, A)
    if seed % 5 == 0:
        goal[:] = False  # nothing reachable
    succ = _deterministic_successors(mats, n)
    for dtype in (np.int8, np.int32):
        dd, pd = _dense_deterministic_recovery(succ, goal, priority, dtype)
        dc, pc = _deterministic_recovery(None, goal, priority, dtype, succ=succ)  # numba loaded
        assert dc.dtype == dd.dtype and pc.dtype == pd.dtype
        np.testing.assert_array_equal(dc, dd)
        np.testing.assert_array_equal(pc, pd)
        assert bfs.small_recovery(succ, goal, priority, dtype)[1] == max(int(dd.max()), 0)


def test_dense_bfs_follows_the_experts_preference_among_closer_actions():
    """Actions 0 and 1 both lead one step closer: each row's priority decides."""
    P = sp.csr_matrix(([1.0, 1.0], ([0, 1], [1, 1])), shape=(2, 2))
    goal = np.array([[False], [True]])
    for first in (0, 1):
        priority = np.tile([first, 1 - first], (2, 1))
        succ = _deterministic_successors([P, P.copy()], 2)
        d, pol = _dense_deterministic_recovery(succ, goal, priority, np.int32)
        assert d.ravel().tolist() == [1, 0] and pol.ravel().tolist() == [first, -1]
        assert pol.dtype == np.int32 and d.dtype == np.int16


def test_dense_bfs_without_goals_reaches_nothing():
    succ = np.array([[1, 2, 3]], dtype=np.int32)
    d, pol = _dense_deterministic_recovery(
        succ, np.zeros((3, 2), bool), np.zeros((3, 1), int), np.int8
    )
    assert (d == -1).all() and (pol == -1).all()


def test_taxi_recovery_mdps_take_the_dense_path_and_match_brute_force():
    """Every ground state of taxi's three abstractions: distances by a plain BFS on the
    state-by-state ground MDP, the policy moving one step closer, as the general solver does."""
    model = load_model("taxi")
    data = collect(model, 8, seed=3)
    for name in model.abstractions:
        mdp = RecoveryMDP.build(model, data, name)
        succ = mdp._successors()
        assert mdp.n_abstract**2 * mdp.n_context * len(succ) <= DENSE_MAX_WORK
        sol = mdp.solve(0.95)
        general = _deterministic_recovery(
            mdp.transitions, mdp.goal, mdp.action_priority(), np.int8, engine="numpy"
        )
        np.testing.assert_array_equal(sol.distance, general[0])
        np.testing.assert_array_equal(sol.policy_table, general[1])
        P, _, goal = dense_recovery_mdp(
            model.sizes,
            model.n_actions,
            mdp.index.keep,
            data.states,
            data.actions,
            data.next_states,
        )
        np.testing.assert_array_equal(sol.by_ground_id("distance"), bfs_distances(P, goal))


def test_successors_of_a_built_mdp_equal_those_of_its_matrices():
    """The successor table read from the data's moves is the one read from the CSR matrices
    (a saved and loaded MDP has only the matrices)."""
    model = load_model("hazard_grid")
    data = collect(model, 6, seed=1)
    for name in model.abstractions:
        mdp = RecoveryMDP.build(model, data, name)
        np.testing.assert_array_equal(
            mdp._successors(), _deterministic_successors(mdp.transitions, mdp.n_abstract)
        )
    # one move down from (row 0, col 3): cell (0, 3) -> (1, 3); a self-loop is no successor
    one = Dataset(
        model, states=[[0, 3, 0], [0, 3, 0]], actions=[0, 1], next_states=[[1, 3, 0], [0, 3, 0]]
    )
    succ = RecoveryMDP.build(model, one, "cell")._successors()
    assert succ[0, 3] == 10 and succ[1, 3] == 35
    assert (np.delete(succ[0], 3) == 35).all() and (succ[2:] == 35).all()


def _masked_sum(P, policy):
    """``sum_a diag(policy == a) @ P[a]``, added up action by action (how P_pi was always built)."""
    n = len(policy)
    P_pi = sp.csr_matrix((n, n))
    for a, M in enumerate(P):
        mask = policy == a
        if mask.any():
            P_pi = P_pi + sp.diags(mask.astype(np.float64)) @ M
    return P_pi


def _random_rows(rng, n, kind):
    if kind == 0:  # at most one entry per row (deterministic data)
        rows = np.flatnonzero(rng.random(n) < 0.7)
        return sp.csr_matrix(
            (rng.random(len(rows)), (rows, rng.integers(0, n, len(rows)))), shape=(n, n)
        )
    M = sp.random(n, n, density=rng.random(), random_state=int(rng.integers(1e9)), format="csr")
    if kind == 1 or M.nnz < 2:
        return M
    # unsorted rows, an explicit zero and a duplicate column
    idx, dat = M.indices.copy(), M.data.copy()
    for i in range(n):
        lo, hi = M.indptr[i], M.indptr[i + 1]
        perm = rng.permutation(hi - lo)
        idx[lo:hi], dat[lo:hi] = idx[lo:hi][perm], dat[lo:hi][perm]
    dat[rng.integers(0, M.nnz)] = 0.0
    if M.indptr[1] >= 2:
        idx[1] = idx[0]
    return sp.csr_matrix((dat, idx, M.indptr.copy()), shape=(n, n))


@pytest.mark.parametrize("seed", range(8))
def test_policy_matrix_is_the_masked_sum_entry_for_entry(seed):
    """The rows of P_pi hold the masked sum's entries in its order (the order ``P_pi @ v``
    adds them up in, so the policy evaluation is the same to the last bit)."""
    rng = np.random.default_rng(seed)
    for _ in range(60):
        n, A = int(rng.integers(1, 14)), int(rng.integers(1, 5))
        P = [_random_rows(rng, n, int(rng.integers(0, 3))) for _ in range(A)]
        policy = rng.integers(0, A, size=n)
        want, got = _masked_sum(P, policy), _policy_matrix(P, policy, n)
        np.testing.assert_array_equal(got.indptr, want.indptr)
        np.testing.assert_array_equal(got.indices, want.indices)
        np.testing.assert_array_equal(got.data, want.data)


def test_policy_evaluation_solves_the_bellman_equation_of_the_policy():
    rng = np.random.default_rng(4)
    n, A = 30, 3
    P = [_random_rows(rng, n, 1) for _ in range(A)]
    P = [sp.csr_matrix(sp.diags(1.0 / np.maximum(M.sum(axis=1).A.ravel(), 1.0)) @ M) for M in P]
    R = rng.random((A, n))
    policy = rng.integers(0, A, size=n)
    v = evaluate_policy(P, R, 0.9, policy)
    dense = np.stack([M.toarray() for M in P])[policy, np.arange(n)]
    np.testing.assert_allclose(v, np.linalg.solve(np.eye(n) - 0.9 * dense, R[policy, np.arange(n)]))
