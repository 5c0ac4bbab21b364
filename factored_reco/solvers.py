"""The sparse-MDP toolkit: value iteration, policy evaluation, greedy actions, shortest paths.

Every function here works on any MDP given as one scipy.sparse matrix per
action (``transitions[a][i, j] = P(j | i, a)``; an empty row means the action
leads to an absorbing zero-value sink). Values may be a vector ``(n,)`` or a
matrix ``(n, m)``: a matrix solves ``m`` MDPs that share the transitions and
differ in their rewards or fixed (goal) states, which is how the recovery MDPs
of all contexts are solved at once.

The exact shortest paths run on the bit-parallel reverse BFS engine of
:mod:`factored_reco._bfs`; the solvers specific to recovery MDPs (what
:meth:`RecoveryMDP.solve <factored_reco.recovery.mdp.RecoveryMDP.solve>` calls)
are in :mod:`factored_reco.recovery.solve`.

Examples
--------
A chain ``0 -> 1 -> 2`` where state 2 is a goal worth 1:

>>> import numpy as np, scipy.sparse as sp
>>> P = [sp.csr_matrix(([1.0, 1.0], ([0, 1], [1, 2])), shape=(3, 3))]
>>> goal = np.array([False, False, True])
>>> res = value_iteration(P, gamma=0.5, fixed=goal)
>>> res.values, res.converged
(array([0.25, 0.5 , 1.  ]), True)
>>> shortest_path_lengths(P, goal)
array([2, 1, 0], dtype=int32)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from factored_reco._bfs import _csr_slots, _frontier_bfs, _reverse_bfs
from factored_reco._validation import (
    MAX_ITER,
    PLANNING_DISCOUNT,
    _is_number,
    check_positive_float,
    check_positive_int,
)
from factored_reco.exceptions import ParameterError

__all__ = [
    "ValueIterationResult",
    "value_iteration",
    "evaluate_policy",
    "greedy_actions",
    "shortest_path_lengths",
    "discounted_reach_values",
    "values_from_distances",
    "support_graph",
]


@dataclass(frozen=True)
class ValueIterationResult:
    """Outcome of :func:`value_iteration`.

    Attributes
    ----------
    values : ndarray
        Converged values, shape ``(n,)`` or ``(n, m)``.
    iterations : int
        Number of sweeps done.
    residual : float
        Sup-norm change of the last sweep; the values are within
        ``residual * gamma / (1 - gamma)`` of the fixed point.
    converged : bool
        Whether that bound fell below ``tol`` before ``max_iter``.
    """

    values: np.ndarray
    iterations: int
    residual: float
    converged: bool


#: value_iteration stacks the action matrices when values x actions hold at most this many entries.
_STACKED_VI_ENTRIES = 1 << 22


try:  # scipy's own kernels of CSR @ vector and CSR @ matrix, called without its per-call checks
    from scipy.sparse._sparsetools import csr_matvec as _CSR_MATVEC
    from scipy.sparse._sparsetools import csr_matvecs as _CSR_MATVECS
except ImportError:  # a scipy without them: its product
    _CSR_MATVEC = _CSR_MATVECS = None


def _product(P, X: np.ndarray) -> np.ndarray:
    """``P @ X`` for a float64 CSR matrix and a float64 vector or C-ordered matrix.

    The kernel scipy's product runs (``csr_matvec``, ``csr_matvecs``) on a
    zeroed result, so the same sums in the same order, bit for bit, without
    the checks scipy repeats on every call (which dominate small problems);
    scipy's product for anything else.
    """
    if (
        _CSR_MATVEC is not None
        and X.dtype == np.float64
        and X.ndim in (1, 2)
        and X.flags.c_contiguous
        and P.format == "csr"
        and P.dtype == np.float64
    ):
        M, N = P.shape
        if X.shape[0] == N:
            try:
                if X.ndim == 1:
                    out = np.zeros(M)
                    _CSR_MATVEC(M, N, P.indptr, P.indices, P.data, X, out)
                else:
                    out = np.zeros((M, X.shape[1]))
                    _CSR_MATVECS(
                        M, N, X.shape[1], P.indptr, P.indices, P.data, X.ravel(), out.ravel()
                    )
                return out
            except (TypeError, ValueError):  # index or value types the kernel does not take
                pass
    return P @ X


def _as_csr_list(transitions) -> list[sp.csr_matrix]:
    mats = [P if sp.isspmatrix_csr(P) else sp.csr_matrix(P) for P in transitions]
    if not mats:
        raise ParameterError("transitions must hold one matrix per action; got none")
    n = mats[0].shape[0]
    for a, P in enumerate(mats):
        if P.shape != (n, n):
            raise ParameterError(
                f"transitions[{a}] has shape {P.shape}; every matrix must be ({n}, {n})"
            )
    return mats


def _check_finite_values(name: str, values) -> None:
    """A finite number, or an array of finite numbers."""
    if _is_number(values):
        ok = bool(np.isfinite(values))
    else:
        try:
            arr = np.asarray(values)
        except (TypeError, ValueError):
            arr = None
        ok = arr is not None and arr.dtype.kind in "iuf" and arr.size > 0
        ok = ok and bool(np.all(np.isfinite(arr)))
    if not ok:
        raise ParameterError(f"{name} must be a finite number or an array of them; got {values!r}")


def value_iteration(
    transitions: Sequence,
    rewards=None,
    gamma: float = 0.95,
    *,
    fixed=None,
    fixed_values=1.0,
    v0=None,
    tol: float = 1e-9,
    max_iter: int = 100_000,
) -> ValueIterationResult:
    """Synchronous value iteration ``V = max_a R_a + gamma P_a V`` on sparse matrices.

    Parameters
    ----------
    transitions : sequence of sparse matrices, each (n, n)
        One row-(sub)stochastic matrix per action.
    rewards : array_like, optional
        Expected immediate reward, broadcastable to ``(n_actions, n)`` or
        ``(n_actions, n, m)``; default 0.
    gamma : float
        Discount, ``0 <= gamma < 1``.
    fixed : bool array of the values' shape, optional
        States whose value is held at ``fixed_values`` (goals, terminal states).
        Its shape ``(n,)`` or ``(n, m)`` decides the shape of the values.
    fixed_values : float or array
        Values of the fixed states.
    v0 : array, optional
        Starting values (default: 0, with the fixed states set).
    tol : float
        Stop when the bound on the distance to the fixed point,
        ``residual * gamma / (1 - gamma)``, is below ``tol``.
    max_iter : int
        Cap on the number of sweeps.

    Returns
    -------
    ValueIterationResult
    """
    mats = _as_csr_list(transitions)
    gamma = PLANNING_DISCOUNT.check("gamma", gamma)
    tol = check_positive_float("tol", tol)
    max_iter = check_positive_int("max_iter", max_iter, maximum=MAX_ITER)
    _check_finite_values("fixed_values", fixed_values)
    n = mats[0].shape[0]
    if fixed is not None:
        fixed = np.asarray(fixed, dtype=bool)
        shape = fixed.shape
    elif v0 is not None:
        shape = np.shape(v0)
    elif rewards is not None and np.ndim(rewards) == 3:
        shape = np.shape(rewards)[1:]
    else:
        shape = (n,)
    if shape[0] != n:
        raise ParameterError(f"values must have {n} rows (one per state); got shape {shape}")
    V = np.zeros(shape) if v0 is None else np.array(v0, dtype=np.float64)
    if fixed is not None:
        fv = np.broadcast_to(np.asarray(fixed_values, dtype=np.float64), shape)
        V[fixed] = fv[fixed]
    R = None if rewards is None else np.asarray(rewards, dtype=np.float64)
    if R is not None and R.ndim == 2 and len(shape) == 2:
        R = R[:, :, None]
    stackable = R is None or (R.ndim >= 2 and R.shape[0] in (1, len(mats)))
    if stackable and V.size * len(mats) <= _STACKED_VI_ENTRIES:
        # small problems: one product with the stacked matrices per sweep (the same
        # row sums, so the same values bit for bit, without a sparse call per action)
        stacked = sp.vstack(mats, format="csr") if len(mats) > 1 else mats[0]
        fv_ = fv if fixed is not None else None
        return _stacked_iteration(stacked, len(mats), V, R, gamma, tol, max_iter, fixed, fv_)
    bound = gamma / (1.0 - gamma) if gamma > 0 else 0.0
    new = np.empty_like(V)
    q = np.empty_like(V)
    residual = np.inf
    it = 0
    for it in range(1, max_iter + 1):
        for a, P in enumerate(mats):  # one sparse product per action
            q[...] = _product(P, V)
            q *= gamma
            if R is not None:
                q += R[a] if R.shape[0] > 1 else R[0]
            if a == 0:
                new[...] = q
            else:
                np.maximum(new, q, out=new)
        if fixed is not None:
            new[fixed] = fv[fixed]
        residual = float(np.max(np.abs(new - V))) if V.size else 0.0
        V, new = new, V
        if residual * bound <= tol:
            return ValueIterationResult(V, it, residual, True)
    return ValueIterationResult(V, it, residual, False)


def _stacked_iteration(
    stacked, n_actions: int, V, R, gamma: float, tol: float, max_iter: int, fixed=None, fv=None
) -> ValueIterationResult:
    """The sweeps of :func:`value_iteration` on the action matrices stacked in one CSR.

    ``stacked`` holds action ``a``'s rows at ``a * n : (a + 1) * n``; ``V`` (the
    start, overwritten) is ``(n,)`` or ``(n, m)``, ``R`` None or broadcastable
    to ``(n_actions,) + V.shape``. Arguments are not checked (callers have).
    """
    qshape = (n_actions,) + V.shape
    bound = gamma / (1.0 - gamma) if gamma > 0 else 0.0
    new = np.empty_like(V)
    diff = np.empty_like(V)
    residual = np.inf
    it = 0
    product = _product_into(stacked, V)
    for it in range(1, max_iter + 1):
        Q = product(V).reshape(qshape)
        Q *= gamma
        if R is not None:
            Q += R
        np.max(Q, axis=0, out=new)
        if fixed is not None:
            new[fixed] = fv[fixed]
        np.subtract(new, V, out=diff)
        np.abs(diff, out=diff)
        residual = float(diff.max()) if V.size else 0.0
        V, new = new, V
        if residual * bound <= tol:
            return ValueIterationResult(V, it, residual, True)
    return ValueIterationResult(V, it, residual, False)


def _product_into(P, like: np.ndarray):
    """``X -> P @ X`` for arrays shaped and typed as ``like``: :func:`_product`, into one reused buffer.

    The kernel runs on the buffer zeroed first, so each product is
    :func:`_product`'s bit for bit; the result is overwritten by the next call.
    """
    M, N = P.shape
    if not (
        _CSR_MATVEC is not None
        and like.dtype == np.float64
        and like.ndim == 1
        and like.shape[0] == N
        and P.format == "csr"
        and P.dtype == np.float64
    ):
        return lambda X: _product(P, X)
    out = np.zeros(M)
    indptr, indices, data = P.indptr, P.indices, P.data

    def product(X):
        if not X.flags.c_contiguous:
            return _product(P, X)
        out.fill(0.0)
        _CSR_MATVEC(M, N, indptr, indices, data, X, out)
        return out

    try:  # index or value types the kernel does not take: scipy's product
        product(np.zeros(N))
    except (TypeError, ValueError):
        return lambda X: _product(P, X)
    return product


def support_graph(transitions: Sequence) -> sp.csr_matrix:
    """Boolean adjacency ``A[i, j]``: some action moves ``i`` to ``j`` with positive probability."""
    mats = _as_csr_list(transitions)
    A = mats[0].astype(bool)
    for P in mats[1:]:
        A = A + P.astype(bool)
    A.eliminate_zeros()
    return sp.csr_matrix(A)


def shortest_path_lengths(
    transitions: Sequence, goal, *, max_depth: int | None = None
) -> np.ndarray:
    """Fewest steps from every state to a goal, by multi-source reverse BFS.

    Exact (no floating point): the step count over transitions of positive
    probability, ``0`` on goals and ``-1`` where no goal can be reached. With a
    goal matrix ``(n, m)`` each column is searched separately over the same
    graph, in one vectorized pass. Transitions *out of* goal states are ignored
    (goals are absorbing for this question).

    Parameters
    ----------
    transitions : sequence of sparse matrices, or one sparse adjacency matrix
    goal : bool array, shape (n,) or (n, m)
    max_depth : int, optional
        Stop after this many levels (states further away get -1).

    Returns
    -------
    ndarray of int32, the shape of ``goal``
    """
    A = transitions if sp.issparse(transitions) else support_graph(transitions)
    goal = np.asarray(goal, dtype=bool)
    squeeze = goal.ndim == 1
    G = goal[:, None] if squeeze else goal
    n, m = G.shape
    if A.shape != (n, n):
        raise ParameterError(f"goal has {n} rows but the transitions have shape {A.shape}")
    slots, deg = _csr_slots(sp.csr_matrix(A))
    if slots.size <= 4 * max(int(deg.sum()), n):
        out = _reverse_bfs(slots, deg, G, max_depth=max_depth).distances(np.int32)
    else:  # a few rows with very many successors: search pair by pair
        out = _frontier_bfs(A, G, max_depth)
    return out[:, 0] if squeeze else out


def discounted_reach_values(distances, gamma: float) -> np.ndarray:
    """``gamma ** d`` where ``d >= 0``, else 0: the values of a deterministic recovery MDP.

    Integer distances go through :func:`values_from_distances` (one table
    look-up); other numbers are raised to the power one by one.

    Examples
    --------
    >>> discounted_reach_values(np.array([0, 2, -1]), 0.5)
    array([1.  , 0.25, 0.  ])
    """
    d = np.asarray(distances)
    if d.dtype.kind in "iu":
        if d.size and int(d.min()) < -1:
            d = np.maximum(d, -1)  # every unreachable state is worth 0
        return values_from_distances(d, gamma)
    out = np.zeros(d.shape)
    ok = d >= 0
    out[ok] = np.power(gamma, d[ok].astype(np.float64))
    return out


def values_from_distances(distance: np.ndarray, gamma: float) -> np.ndarray:
    """``gamma ** d`` where ``d >= 0``, 0 where ``d = -1``, by one table look-up.

    The table holds ``numpy.power(gamma, k)`` for every ``k`` up to the
    largest distance, so the values are those of the power taken state by
    state, without a temporary of the distances' size.

    Examples
    --------
    >>> values_from_distances(np.array([[0, 2], [-1, 1]], dtype=np.int16), 0.5)
    array([[1.  , 0.25],
           [0.  , 0.5 ]])
    """
    d = np.asarray(distance)
    top = int(d.max()) if d.size else 0
    lut = np.zeros(max(top, 0) + 2)
    lut[:-1] = np.power(gamma, np.arange(max(top, 0) + 1, dtype=np.float64))
    if d.size and int(d.min()) < -1:
        raise ParameterError("distances must be >= -1")
    return np.take(lut, d)  # -1 picks the trailing 0


def greedy_actions(
    transitions: Sequence,
    values,
    gamma: float,
    rewards=None,
    *,
    priority=None,
    tie_tol: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy actions of a value function, with a per-state preference among ties.

    Parameters
    ----------
    transitions : sequence of sparse (n, n) matrices
    values : array, shape (n,) or (n, m)
    gamma : float
    rewards : array_like, optional
        As in :func:`value_iteration`.
    priority : int array (n, n_actions), optional
        ``priority[i]`` lists the actions of state ``i`` from most to least
        preferred; among actions whose backed-up values are within ``tie_tol``
        of the best, the most preferred wins. Default: lowest index first.
    tie_tol : float
        Values closer than this count as tied.

    Returns
    -------
    actions : int array, the shape of ``values``
    best : float array, the backed-up value of the chosen action
    """
    mats = _as_csr_list(transitions)
    V = np.asarray(values, dtype=np.float64)
    n_actions = len(mats)
    n = V.shape[0]
    if priority is None:
        rank = np.broadcast_to(np.arange(n_actions), (n, n_actions))
    else:
        priority = np.asarray(priority)
        rank = np.empty_like(priority)
        np.put_along_axis(rank, priority, np.arange(n_actions)[None, :], axis=1)
    R = None if rewards is None else np.asarray(rewards, dtype=np.float64)
    if R is not None and R.ndim == 2 and V.ndim == 2:
        R = R[:, :, None]
    return _greedy(mats, V, gamma, R, rank, tie_tol)


def _greedy(mats, V, gamma, R, rank, tie_tol, dtype=np.int64) -> tuple[np.ndarray, np.ndarray]:
    """:func:`greedy_actions` for the rows of ``mats``: each ``(r, n)``, ``V`` of ``n`` rows.

    ``rank[i, a]`` is action ``a``'s place in row ``i``'s preference (0
    first); ``R`` is None or shaped for ``R[a]`` to broadcast against
    ``mats[a] @ V``. Actions (and the ranks compared) are held in ``dtype``;
    the comparisons run in place, with no temporary per action beyond the
    product itself. Returns ``(actions, best)``.
    """
    shape = (mats[0].shape[0],) + V.shape[1:]
    return _greedy_of(
        (_product(P, V) for P in mats), len(mats), shape, gamma, R, rank, tie_tol, dtype
    )


def _greedy_of(products, n_actions, shape, gamma, R, rank, tie_tol, dtype=np.int64):
    """:func:`_greedy` given the products ``P_a @ V`` one action after the other (each overwritten)."""
    extra = (slice(None),) + (None,) * (len(shape) - 1)
    best = np.full(shape, -np.inf)
    best_rank = np.full(shape, n_actions, dtype=dtype)
    actions = np.zeros(shape, dtype=dtype)
    better = np.empty(shape, dtype=bool)
    tie = np.empty(shape, dtype=bool)
    lim = np.empty(shape)
    for a, q in enumerate(products):
        q *= gamma
        if R is not None:
            q += R[a] if R.shape[0] > 1 else R[0]
        r = rank[:, a][extra]
        # better = (q > best + tie_tol) | ((q >= best - tie_tol) & (r < best_rank)), in place
        np.add(best, tie_tol, out=lim)
        np.greater(q, lim, out=better)
        np.subtract(best, tie_tol, out=lim)
        np.greater_equal(q, lim, out=tie)
        tie &= r < best_rank
        better |= tie
        np.copyto(best, q, where=better)
        np.copyto(best_rank, r, where=better)
        np.copyto(actions, a, where=better)
    return actions, best


def _stacked_greedy(stacked, n_actions: int, V, gamma: float, R, tie_tol: float):
    """:func:`greedy_actions` (lowest action first among ties) on the action matrices stacked in one CSR.

    One product for every action (the same row sums as one per action, so the
    same actions and values bit for bit). Arguments are not checked.
    """
    Q = _product(stacked, V).reshape((n_actions,) + V.shape)
    rank = np.broadcast_to(np.arange(n_actions), (V.shape[0], n_actions))
    return _greedy_of(iter(Q), n_actions, V.shape, gamma, R, rank, tie_tol)


def _policy_matrix(P: list, policy: np.ndarray, n: int) -> sp.csr_matrix:
    """``P_pi``: row ``s`` of ``P[policy[s]]``, every row's entries in the order of the masked sum.

    The matrix ``sum_a diag(policy == a) @ P[a]`` (added up action by action
    from an empty matrix) without its sparse products: scipy's product lists
    a row's columns in the reverse order of their first appearance, and each
    sum sorts every row (when both terms are canonical) or reverses it; the
    order decides how ``P_pi @ v`` adds a row up, so it is kept as those
    operations leave it. Duplicates are summed in order and zeros dropped,
    as they do.
    """
    rows_all, cols_all, vals_all, key_all = [], [], [], []
    steps = []  # per action used: (first entry, end) of its rows' entries
    total = 0
    for a, M in enumerate(P):
        rows = np.flatnonzero(policy == a)
        if len(rows) == 0:
            continue
        start, stop = M.indptr[rows].astype(np.int64), M.indptr[rows + 1].astype(np.int64)
        cnt = stop - start
        m = int(cnt.sum())
        take = np.repeat(start - (np.cumsum(cnt) - cnt), cnt) + np.arange(m, dtype=np.int64)
        r = np.repeat(rows, cnt)
        c = M.indices[take].astype(np.int64)
        v = M.data[take].astype(np.float64)
        # duplicates of a row's column: summed in stored order at the first one's place
        code = r * n + c
        first = np.unique(code, return_index=True)[1] if m else np.zeros(0, dtype=np.int64)
        if len(first) < m:
            uniq, inv = np.unique(code, return_inverse=True)
            sums = np.zeros(len(uniq))
            np.add.at(sums, inv, v)
            order = np.sort(first)
            r, c, v = r[order], c[order], sums[inv[order]]
        else:
            v = v + 0.0  # the product's 0 + x (a -0.0 becomes 0.0, then dropped)
        keep = v != 0
        r, c, v = r[keep], c[keep], v[keep]
        per_row = np.bincount(r, minlength=n)
        pos = np.arange(len(r)) - (np.cumsum(per_row) - per_row)[r]  # place within its row
        rows_all.append(r)
        cols_all.append(c)
        vals_all.append(v)
        key_all.append(-pos)  # the product lists a row in the reverse order of appearance
        steps.append((total, total + len(r)))
        total += len(r)
    if total == 0:
        return sp.csr_matrix((n, n))
    r, c, v = np.concatenate(rows_all), np.concatenate(cols_all), np.concatenate(vals_all)
    key = np.concatenate(key_all)

    def canonical(lo: int, hi: int) -> bool:
        """Strictly increasing columns within every row of the entries ``lo:hi`` in key order."""
        o = np.lexsort((key[lo:hi], r[lo:hi]))
        rr, cc = r[lo:hi][o], c[lo:hi][o]
        same = rr[1:] == rr[:-1]
        return not bool(np.any(same & (cc[1:] <= cc[:-1])))

    canonical_sum = True  # the empty matrix the sum starts from
    for lo, hi in steps:
        if canonical_sum and canonical(lo, hi):
            key[:hi] = c[:hi]  # both canonical: merged, every row sorted
        else:
            key[:hi] = -key[:hi]  # otherwise every row comes out reversed
        canonical_sum = canonical(0, hi)
    o = np.lexsort((key, r))
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
    return sp.csr_matrix((v[o], c[o], indptr), shape=(n, n))


def evaluate_policy(transitions: Sequence, rewards, gamma: float, policy) -> np.ndarray:
    """Values of a deterministic policy: ``V`` solving ``V = R_pi + gamma P_pi V`` exactly.

    A sparse LU factorization of ``I - gamma P_pi`` (scipy's ``splu``), with
    one step of iterative refinement.

    Parameters
    ----------
    transitions : sequence of sparse (n, n) matrices
    rewards : array_like, shape (n_actions, n)
        Expected immediate reward of each action in each state.
    gamma : float
        Discount, ``0 <= gamma < 1``.
    policy : int array, shape (n,)
        The action taken in each state.

    Returns
    -------
    ndarray of float64, shape (n,)

    Examples
    --------
    A chain ``0 -> 1 -> 2`` where state 2 loops: each step pays 1.

    >>> import scipy.sparse as sp
    >>> P = [sp.csr_matrix(([1.0, 1.0, 1.0], ([0, 1, 2], [1, 2, 2])), shape=(3, 3))]
    >>> evaluate_policy(P, np.ones((1, 3)), 0.5, np.zeros(3, dtype=int))
    array([2., 2., 2.])
    """
    from scipy.sparse.linalg import splu

    P = _as_csr_list(transitions)
    gamma = PLANNING_DISCOUNT.check("gamma", gamma)
    policy = np.asarray(policy)
    n = len(policy)
    R = np.asarray(rewards, dtype=np.float64)
    P_pi = _policy_matrix(P, policy, n)
    r = R[policy, np.arange(n)]
    lu = splu(sp.csc_matrix(sp.identity(n) - gamma * P_pi))
    v = lu.solve(r)
    v += lu.solve(r + gamma * (P_pi @ v) - v)
    return v
