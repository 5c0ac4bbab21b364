"""The compiled planning of Factored Batch RL: value iteration's sweeps and the greedy actions.

What :meth:`FactoredBatchRL._plan <factored_reco.baselines.factored_batch_rl.FactoredBatchRL>`
runs where numba is loaded (:mod:`factored_reco.recovery._jit`), on the
action matrices stacked in one CSR (action ``a``'s rows at ``a * n``). Every
number is computed as :func:`factored_reco.solvers._stacked_iteration` and
:func:`factored_reco.solvers._stacked_greedy` compute it: a row's product
summed entry by entry in the CSR's order from 0 (scipy's ``csr_matvec``),
times ``gamma``, plus the reward, the largest over the actions, the largest
change of a sweep against ``tol * (1 - gamma) / gamma``, and the same
comparisons with ``tie_tol`` for the actions (lowest index first). So the
values, sweeps and actions are the numpy ones bit for bit; only the time
differs. Imported only on that path.
"""

from __future__ import annotations

import numpy as np

from factored_reco.recovery._jit import njit


@njit
def _row(indptr, indices, data, r, V):
    acc = 0.0
    for k in range(indptr[r], indptr[r + 1]):
        acc += data[k] * V[indices[k]]
    return acc


@njit
def sweeps(indptr, indices, data, R, gamma, tol, max_iter, V0):
    """``_stacked_iteration`` for one value vector; returns ``(V, sweeps, residual, converged)``."""
    A, n = R.shape
    bound = gamma / (1.0 - gamma) if gamma > 0 else 0.0
    V = V0.copy()
    new = np.empty(n)
    residual = np.inf
    it = 0
    for it in range(1, max_iter + 1):
        for s in range(n):
            m = 0.0
            for a in range(A):
                q = _row(indptr, indices, data, a * n + s, V) * gamma
                q = q + R[a, s]
                if a == 0 or q > m:
                    m = q
            new[s] = m
        residual = 0.0
        for s in range(n):
            d = abs(new[s] - V[s])
            if d > residual:
                residual = d
        V, new = new, V
        if residual * bound <= tol:
            return V, it, residual, True
    return V, it, residual, False


@njit
def greedy(indptr, indices, data, R, gamma, V, tie_tol):
    """``_stacked_greedy``: the greedy actions (lowest index among ties) and their backed-up values."""
    A, n = R.shape
    actions = np.zeros(n, dtype=np.int64)
    best = np.empty(n)
    for s in range(n):
        b = -np.inf
        rank = A
        act = 0
        for a in range(A):
            q = _row(indptr, indices, data, a * n + s, V) * gamma
            q = q + R[a, s]
            better = q > b + tie_tol
            if not better and q >= b - tie_tol and a < rank:
                better = True
            if better:
                b = q
                rank = a
                act = a
        actions[s] = act
        best[s] = b
    return actions, best


def warm() -> None:
    """Compile (or load) both for the stacked matrices' types (int32 indices, float64 values)."""
    indptr = np.array([0, 1, 1, 2, 2], dtype=np.int32)
    indices = np.array([1, 1], dtype=np.int32)
    data = np.array([1.0, 0.5])
    R = np.array([[-1.0, 0.0], [-2.0, 1.0]])
    V, _, _, _ = sweeps(indptr, indices, data, R, 0.9, 1e-9, 100, np.zeros(2))
    greedy(indptr, indices, data, R, 0.9, V, 1e-9)


__all__ = ["sweeps", "greedy", "warm"]
