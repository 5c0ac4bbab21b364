"""Sparse value iteration, policy evaluation, reverse BFS and greedy actions against dense references."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
import scipy.sparse as sp

from factored_reco.solvers import (
    discounted_reach_values,
    evaluate_policy,
    greedy_actions,
    shortest_path_lengths,
    support_graph,
    value_iteration,
)


def random_mdp(rng, n=30, A=3, density=0.15):
    mats = []
    for _ in range(A):
        M = (rng.random((n, n)) < density) * rng.random((n, n))
        rows = M.sum(axis=1, keepdims=True)
        # some rows empty (lead to the sink), the others stochastic
        M = np.where(rows > 0, M / np.where(rows > 0, rows, 1), 0)
        M[rng.random(n) < 0.1] = 0
        mats.append(M)
    return mats


@pytest.mark.parametrize("seed", range(8))
def test_value_iteration_equals_dense(seed):
    rng = np.random.default_rng(seed)
    dense = random_mdp(rng)
    R = rng.normal(size=(3, 30))
    res = value_iteration([sp.csr_matrix(M) for M in dense], R, 0.9, tol=1e-12)
    V = np.zeros(30)
    for _ in range(5000):
        V = np.max(R + 0.9 * np.stack([M @ V for M in dense]), axis=0)
    assert res.converged
    np.testing.assert_allclose(res.values, V, atol=1e-10)
    assert res.residual * 0.9 / 0.1 <= 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_evaluate_policy_equals_the_dense_linear_solve(seed):
    rng = np.random.default_rng(seed)
    dense = random_mdp(rng)
    R = rng.normal(size=(3, 30))
    policy = rng.integers(3, size=30)
    P_pi = np.stack([dense[a][s] for s, a in enumerate(policy)])
    ref = np.linalg.solve(np.eye(30) - 0.9 * P_pi, R[policy, np.arange(30)])
    V = evaluate_policy([sp.csr_matrix(M) for M in dense], R, 0.9, policy)
    np.testing.assert_allclose(V, ref, atol=1e-12, rtol=0)


def test_evaluating_the_greedy_policy_gives_the_optimal_values(rng):
    """Policy evaluation of the greedy policy of converged value iteration is its fixed point."""
    mats = [sp.csr_matrix(M) for M in random_mdp(rng)]
    R = rng.normal(size=(3, 30))
    res = value_iteration(mats, R, 0.9, tol=1e-12)
    policy, best = greedy_actions(mats, res.values, 0.9, R)
    np.testing.assert_allclose(evaluate_policy(mats, R, 0.9, policy), res.values, atol=1e-9)
    np.testing.assert_allclose(best, res.values, atol=1e-9)


def test_value_iteration_batched_columns_equal_separate_solves(rng):
    dense = random_mdp(rng)
    mats = [sp.csr_matrix(M) for M in dense]
    fixed = rng.random((30, 4)) < 0.2
    batched = value_iteration(mats, gamma=0.8, fixed=fixed, tol=1e-12).values
    for c in range(4):
        single = value_iteration(mats, gamma=0.8, fixed=fixed[:, c], tol=1e-12).values
        np.testing.assert_allclose(batched[:, c], single, atol=1e-12)


def test_value_iteration_reports_non_convergence(rng):
    mats = [sp.csr_matrix(M) for M in random_mdp(rng)]
    res = value_iteration(mats, np.ones((3, 30)), 0.99, max_iter=3)
    assert not res.converged and res.iterations == 3


def bfs_reference(A, goal):
    n = A.shape[0]
    dist = np.full(n, -1)
    dist[goal] = 0
    q = deque(np.flatnonzero(goal).tolist())
    pred = [[] for _ in range(n)]
    for i, j in zip(*A.nonzero()):
        pred[j].append(i)
    while q:
        j = q.popleft()
        for i in pred[j]:
            if dist[i] < 0:
                dist[i] = dist[j] + 1
                q.append(i)
    return dist


@pytest.mark.parametrize("seed", range(8))
def test_shortest_paths_equal_bfs(seed):
    rng = np.random.default_rng(seed)
    mats = [sp.csr_matrix(M) for M in random_mdp(rng, n=40, density=0.05)]
    goal = rng.random((40, 3)) < 0.1
    d = shortest_path_lengths(mats, goal)
    A = support_graph(mats).toarray()
    for c in range(3):
        np.testing.assert_array_equal(d[:, c], bfs_reference(A, goal[:, c]))
    np.testing.assert_array_equal(shortest_path_lengths(mats, goal[:, 0]), d[:, 0])
    assert d.dtype == np.int32


def test_max_depth_cuts_the_search():
    P = [sp.csr_matrix(([1.0] * 4, ([0, 1, 2, 3], [1, 2, 3, 4])), shape=(5, 5))]
    goal = np.array([0, 0, 0, 0, 1], dtype=bool)
    np.testing.assert_array_equal(shortest_path_lengths(P, goal), [4, 3, 2, 1, 0])
    np.testing.assert_array_equal(shortest_path_lengths(P, goal, max_depth=2), [-1, -1, 2, 1, 0])


def test_discounted_reach_values():
    np.testing.assert_allclose(
        discounted_reach_values([[0, 1], [-1, 3]], 0.5), [[1, 0.5], [0, 0.125]]
    )


def test_greedy_actions_break_ties_by_priority():
    # both actions reach the goal (state 1) from state 0
    P = [sp.csr_matrix(([1.0], ([0], [1])), shape=(2, 2))] * 2
    V = np.array([0.0, 1.0])
    a, best = greedy_actions(P, V, 0.9)
    assert a[0] == 0 and best[0] == pytest.approx(0.9)
    a, _ = greedy_actions(P, V, 0.9, priority=np.array([[1, 0], [1, 0]]))
    assert a[0] == 1


def test_shape_errors():
    with pytest.raises(
        ValueError, match=r"transitions\[1\] has shape \(2, 2\); every matrix must be \(3, 3\)"
    ):
        value_iteration([sp.eye(3), sp.eye(2)], gamma=0.5)
    with pytest.raises(ValueError, match=r"gamma must be a number in \[0, 1\); got float 1\.5"):
        value_iteration([sp.eye(3)], gamma=1.5)
