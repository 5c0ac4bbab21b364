"""The solvers of recovery MDPs: ``V = 1`` on goal pairs, ``V = gamma max_a P_a V`` elsewhere.

:meth:`RecoveryMDP.solve <factored_reco.recovery.mdp.RecoveryMDP.solve>` and the
incremental update (:mod:`factored_reco.recovery.update`) call these; they
take the abstract matrices and the goal matrix ``G[s_bar, context]`` and
never build a ground matrix.

- deterministic abstract data: one bit-parallel reverse BFS
  (:mod:`factored_reco._bfs`) gives the distances and the policy
  (:func:`_deterministic_recovery`; the values are ``gamma ** d``);
- stochastic abstract data: exact reachability by the same BFS, then
  value iteration on the rows that can reach ``S_D`` (asynchronous
  Gauss-Seidel sweeps over row blocks, self-loops eliminated, certified by
  full sweeps) and the greedy policy of :mod:`factored_reco.solvers`
  (:func:`_stochastic_recovery`).

Outputs are compact where that is exact: policies int8 (int32 with 127+
actions), distances int16 when the BFS depth fits (else int32; saved
solutions keep the dtype), values float64 (float32 would round ``gamma ** d``
by up to 6e-8, above the 1e-9 the solvers promise).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from factored_reco._bfs import (
    _codes_to_values,
    _csr_slots,
    _reverse_bfs,
    _successor_slots,
    _unpack_planes,
)
from factored_reco.recovery import _jit
from factored_reco.solvers import _as_csr_list, _greedy, support_graph

try:  # scipy's in-place kernel Y += A @ X for CSR A and C-ordered X
    from scipy.sparse._sparsetools import csr_matvecs as _CSR_MATVECS
except ImportError:  # a scipy without it: scipy's product instead
    _CSR_MATVECS = None


#: Problems with fewer (abstract state, context) pairs take the numpy path even where the
#: compiled kernels are available: they solve in milliseconds either way, and a process that
#: only solves small problems never imports numba.
JIT_MIN_PAIRS = 100_000

#: The solver engines: "auto" (compiled where available and the problem is large enough),
#: "numpy" (the reference) and "compiled" (numba; an error where it is missing).
ENGINES = ("auto", "numpy", "compiled")


def _compiled(engine: str, pairs: int) -> bool:
    """Whether to run the compiled kernel for a problem of ``pairs`` pairs."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {engine!r}")
    if engine == "compiled":
        if not _jit.available():
            raise ImportError("the compiled solver needs numba: pip install 'factored_reco[jit]'")
        return True
    return engine == "auto" and pairs >= JIT_MIN_PAIRS and _jit.enabled()


def _distance_dtype(levels: int):
    """int16 when ``levels`` BFS levels fit, else int32."""
    return np.int16 if levels < np.iinfo(np.int16).max - 1 else np.int32


#: The dense search (:func:`_dense_deterministic_recovery`) serves deterministic problems with
#: ``n_abstract ** 2 * n_context * n_actions`` at most this (its worst case, one level per
#: abstract state, costs that many element operations; a few milliseconds).
DENSE_MAX_WORK = 2**22


def _deterministic_successors(transitions: Sequence, n: int) -> np.ndarray:
    """``succ[a, s]``: the one successor of ``(s, a)``; ``n`` when unseen or a self-loop."""
    succ = np.full((len(transitions), n), n, dtype=np.int32)
    for a, P in enumerate(transitions):
        if not sp.isspmatrix_csr(P):
            P = sp.csr_matrix(P)
        rows = np.flatnonzero(np.diff(P.indptr))
        succ[a, rows] = P.indices[P.indptr[rows]]
    succ[succ == np.arange(n, dtype=np.int32)] = n  # a self-loop never brings S_D closer
    return succ


def _deterministic_recovery(
    transitions: Sequence,
    goal: np.ndarray,
    priority: np.ndarray,
    policy_dtype,
    engine: str = "auto",
    succ: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact distances ``d`` and policy of a deterministic recovery MDP (values are ``gamma ** d``).

    One bit-parallel reverse BFS gives ``d`` and, for every pair, the most
    preferred action (``priority[s]`` order) whose successor is one step
    closer. Returns ``(distance, policy)`` over ``goal``'s shape;
    :func:`values_from_distances` turns ``d`` into the values. ``engine``
    (one of :data:`ENGINES`): the compiled search of
    :mod:`factored_reco.recovery._bfs_kernel` or the numpy one, bit for bit the same;
    ``"auto"`` takes :func:`_dense_deterministic_recovery` on small problems.
    ``succ``: the successor table of ``transitions``
    (:func:`_deterministic_successors`), when the caller has it.
    """
    n, m = goal.shape
    if succ is None:
        succ = _deterministic_successors(transitions, n)
    if engine == "auto" and n * n * m * len(succ) <= DENSE_MAX_WORK:
        if _jit.loaded():  # the same search, compiled, where numba is loaded anyway
            bfs = _jit.kernel("recovery._bfs_kernel")
            distance, levels, policy = bfs.small_recovery(succ, goal, priority, policy_dtype)
            return distance.astype(_distance_dtype(levels)), policy
        return _dense_deterministic_recovery(succ, goal, priority, policy_dtype)
    if _compiled(engine, n * m):
        bfs = _jit.kernel("recovery._bfs_kernel")
        with _jit.compiling():
            succ_ptr, succ_j, slot_act = bfs.deterministic_slots(succ, priority.astype(np.int64))
        distance, policy, levels = bfs.reverse_bfs(
            succ_ptr, succ_j, slot_act, goal, _distance_dtype(n), policy_dtype
        )
        return distance.astype(_distance_dtype(levels), copy=False), policy
    ordered = np.take_along_axis(succ.T, priority.astype(np.int64), axis=1).T  # priority order
    slots, deg, pos = _successor_slots(np.ascontiguousarray(ordered), n)
    reach = _reverse_bfs(slots, deg, goal, record=True)
    distance = reach.distances(_distance_dtype(reach.levels))
    rows = np.arange(n) if reach.rows is None else reach.rows
    qq = reach.origin.shape[0]
    if qq == 0:
        return distance, np.full((n, m), -1, dtype=policy_dtype)
    # the recorded slot of a pair -> its action (+1, so that 0 means no action)
    rank = pos[reach.origin, rows[None, :]]  # (qq, rows): rank in priority order
    action = np.take_along_axis(priority[rows].T, rank, axis=0)
    code = _unpack_planes(_codes_to_values(reach.code_planes, action.T + 1), reach.n_cols)
    ppart = code.astype(policy_dtype, copy=False) if code.dtype.itemsize > 1 else code.view(np.int8)
    if ppart.dtype != policy_dtype:
        ppart = ppart.astype(policy_dtype)
    ppart -= 1  # 0 (no action: S_D or out of reach) becomes REQUEST = -1
    return distance, reach.scatter(ppart, -1, policy_dtype)


def _dense_deterministic_recovery(
    succ: np.ndarray, goal: np.ndarray, priority: np.ndarray, policy_dtype
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_deterministic_recovery` of a small problem, by level-synchronous BFS on dense arrays.

    ``succ[a, s]`` is the successor of ``(s, a)`` (``n``: none or a
    self-loop). Level ``k + 1`` is every unreached pair with a successor at
    level ``k``: one gather of the ``(n_actions, n, m)`` successor distances
    per level, where the bit-parallel search pays a fixed set-up that
    dominates small problems. The policy of a pair at distance ``d > 0`` is
    the first action in ``priority`` order whose successor is at ``d - 1``.
    The same distances (and dtype), and the same policy, as the searches of
    :func:`_deterministic_recovery`.
    """
    n, m = goal.shape
    dist = np.full((n + 1, m), -1, dtype=np.int32)  # row n: no successor, never reached
    inner = dist[:n]
    inner[goal] = 0
    levels = 0
    if goal.any():
        idx = succ.astype(np.intp)
        while True:
            at = dist[idx] == levels  # (A, n, m): the successor is at the frontier
            new = at.any(axis=0)
            new &= inner < 0
            if not new.any():
                break
            levels += 1
            inner[new] = levels
        target = inner - 1  # a successor one step closer; -1 (no match) on S_D
        closer = dist[idx] == target[None]  # (A, n, m)
        closer &= (inner > 0)[None]
        # in each row's preference order: ordered[r, s] = closer[priority[s, r], s]
        ordered = closer[priority.T.astype(np.intp), np.arange(n)[None, :]]
        first = ordered.argmax(axis=0)  # (n, m): the first preferred rank that is closer
        policy = np.take_along_axis(priority, first, axis=1).astype(policy_dtype)
        policy[~ordered.any(axis=0)] = -1
    else:
        policy = np.full((n, m), -1, dtype=policy_dtype)
    return inner.astype(_distance_dtype(levels)), policy


def _support_reach(transitions: Sequence, goal: np.ndarray, engine: str = "auto") -> np.ndarray:
    """Exact fewest steps to a goal pair over positive-probability moves (int16/int32, -1 unreachable)."""
    n, m = goal.shape
    if _compiled(engine, n * m):
        A = sp.csr_matrix(support_graph(transitions), copy=True)
        A.setdiag(False)
        A.eliminate_zeros()
        distance, _, levels = _jit.kernel("recovery._bfs_kernel").reverse_bfs(
            A.indptr, A.indices, np.zeros(A.nnz, dtype=np.int8), goal, _distance_dtype(n)
        )
        return distance.astype(_distance_dtype(levels), copy=False)
    slots, deg = _csr_slots(support_graph(transitions))
    reach = _reverse_bfs(slots, deg, goal)
    return reach.distances(_distance_dtype(reach.levels))


def _goal_value_iteration(
    mats: list, goal: np.ndarray, gamma: float, tol: float, max_iter: int
) -> tuple[np.ndarray, int, float, bool]:
    """Value iteration ``V = gamma max_a mats[a] @ V`` with the goal pairs held at 1.

    Starts from the goal indicator, below the fixed point, so the values rise
    monotonically. The asynchronous sweeps use the self-loop-eliminated
    operator ``V(s) = gamma max_a sum_{s' != s} P_a(s'|s) V(s') / (1 - gamma
    P_a(s|s))``: it has the same fixed point (and keeps iterates below it), but
    a state that slips back into itself no longer converges geometrically at
    rate ``gamma P_a(s|s)``. Sweeps touch only the rows with a successor whose
    values changed by more than a tiny threshold in the previous sweep; once
    no row is left, full sweeps of the plain operator run until
    ``residual * gamma / (1 - gamma) <= tol`` (the stopping rule of
    :func:`value_iteration`). Actions whose matrix holds only self-loops are
    skipped: from below they never give the maximum.
    Returns ``(V, sweeps, residual, converged)``.
    """
    n, m = goal.shape
    V = goal.astype(np.float64)
    mats = [
        M for M in mats if M.nnz and np.any(M.indices != np.repeat(np.arange(n), np.diff(M.indptr)))
    ]
    if not mats or n == 0 or m == 0:
        return V, 0, 0.0, True
    bound = gamma / (1.0 - gamma)
    quiet = tol / bound * 1e-1  # a change below this does not wake the predecessors up
    loopless = [_eliminate_self_loops(M, gamma) for M in mats]  # gamma folded in
    pattern = loopless[0].astype(bool)
    for M in loopless[1:]:
        pattern = pattern + M.astype(bool)
    pattern = sp.csr_matrix(pattern, dtype=np.int32)  # counts cannot wrap around
    blocks = _row_blocks(loopless, max(16, min(4096, 2**16 // m)))
    starts = np.array([r0 for r0, _, _ in blocks])

    buffers: dict = {}

    def buffer(name, shape):
        buf = buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = buffers[name] = np.empty(shape)
        return buf

    def backup(sub, W, g, rows, out):
        """``out = gamma max_a sub[a] @ W``, the goal pairs ``g`` (of ``rows``) held at 1."""
        tmp = buffer("q", out.shape)
        for i, M in enumerate(sub):
            _csr_product_into(M.indptr, M.indices, M.data, M.shape[1], W, out if i == 0 else tmp)
            if i:
                np.maximum(out, tmp, out=out)
        out *= gamma
        np.copyto(out, 1.0, where=g if rows is None else g[rows])
        return out

    # asynchronous phase. The columns (contexts) are independent problems: one whose
    # values did not move is settled. Work on a compacted copy of the columns still
    # moving (recompacted when a tenth has settled), and on the rows with a moving successor.
    # a column without a goal stays 0: sweep (and certify) the others only
    cols = np.flatnonzero(goal.any(axis=0))
    if len(cols) == 0:
        return V, 0, 0.0, True
    Vc, gc = np.ascontiguousarray(V[:, cols]), np.ascontiguousarray(goal[:, cols])
    held = cols  # the columns certified below
    changed = np.ones(n, dtype=np.int8)
    live_cols = np.ones(len(cols), dtype=bool)
    sweeps, residual = 0, np.inf
    while sweeps < max_iter:
        mask = (pattern @ changed) != 0
        active = np.flatnonzero(mask)
        if len(active) == 0 or not live_cols.any():
            break
        if live_cols.sum() < 0.9 * len(cols):  # recompact the columns
            V[:, cols] = Vc
            cols = cols[live_cols]
            Vc, gc = np.ascontiguousarray(V[:, cols]), goal[:, cols]
            live_cols = np.ones(len(cols), dtype=bool)
        sweeps += 1
        hit = (
            np.logical_or.reduceat(mask, starts) if len(active) < n else np.ones(len(blocks), bool)
        )
        changed[:] = 0
        # in place, block after block in the order of _stochastic_recovery's rows
        # (nearer S_D first), skipping the blocks without an active row
        live_cols = np.zeros(len(cols), dtype=bool)
        todo = [blocks[b] for b in np.flatnonzero(hit)]
        _gauss_seidel_sweep(todo, Vc, gc, quiet, live_cols, changed.view(bool))
    V[:, cols] = Vc
    del Vc
    buffers.clear()
    full = len(held) == m
    W = V if full else np.ascontiguousarray(V[:, held])
    gw = goal if full else np.ascontiguousarray(goal[:, held])
    converged = False
    while sweeps < max_iter:  # certify with full sweeps
        new = backup(mats, W, gw, None, buffer("new", W.shape))
        sweeps += 1
        buffers["new"] = W
        W, old = new, W
        old -= new
        residual = float(np.abs(old).max())
        if residual * bound <= tol:
            converged = True
            break
    if full:
        return W, sweeps, residual, converged
    V[:, held] = W
    return V, sweeps, residual, converged


def _row_blocks(mats: list, size: int) -> list:
    """Consecutive row blocks of CSR matrices: ``(r0, r1, [(indptr, indices, data) per matrix])``."""
    n = mats[0].shape[0]
    out = []
    for r0 in range(0, n, size):
        r1 = min(n, r0 + size)
        parts = []
        for M in mats:
            a, b = M.indptr[r0], M.indptr[r1]
            parts.append((M.indptr[r0 : r1 + 1] - a, M.indices[a:b], M.data[a:b]))
        out.append((r0, r1, parts))
    return out


def _gauss_seidel_sweep(blocks, V, goal, quiet, live_cols, rows_moved) -> None:
    """One in-place sweep ``V[rows] = max_a M_a[rows] @ V`` over row blocks, in order.

    Rows of a block read the values already written by the blocks before it
    (Gauss-Seidel between blocks); the block's own rows are backed up from the
    previous values. Goal pairs stay at 1. Marks in ``live_cols`` / ``rows_moved``
    the columns / rows whose values rose by more than ``quiet``.
    """
    if not blocks:
        return
    n, k = V.shape
    size = max(r1 - r0 for r0, r1, _ in blocks)
    out = np.empty((size, k))
    tmp = np.empty((size, k))
    for r0, r1, parts in blocks:
        h = r1 - r0
        o, t = out[:h], tmp[:h]
        for i, (indptr, indices, data) in enumerate(parts):
            _csr_product_into(indptr, indices, data, n, V, o if i == 0 else t)
            if i:
                np.maximum(o, t, out=o)
        np.copyto(o, 1.0, where=goal[r0:r1])
        old = V[r0:r1]
        np.subtract(o, old, out=t)
        moved = t > quiet
        live_cols |= moved.any(axis=0)
        rows_moved[r0:r1] = moved.any(axis=1)
        old[...] = o


def _eliminate_self_loops(M: sp.csr_matrix, gamma: float) -> sp.csr_matrix:
    """``gamma M`` without its diagonal, row ``s`` divided by ``1 - gamma M[s, s]``.

    ``result @ V`` is the value of taking the action until it leaves
    ``s`` (a geometric series over the self-loop), so ``max_a`` of it has the
    fixed point of ``gamma max_a M_a V``. Rows with ``M[s, s] = 1`` come out empty.
    """
    M = sp.csr_matrix(M, dtype=np.float64, copy=True)
    M.sum_duplicates()
    n = M.shape[0]
    rows = np.repeat(np.arange(n), np.diff(M.indptr))
    on_diag = M.indices == rows
    p_self = np.zeros(n)
    p_self[rows[on_diag]] = M.data[on_diag]
    scale = gamma / (1.0 - gamma * p_self)
    M.data = M.data * scale[rows]
    M.data[on_diag] = 0.0
    M.eliminate_zeros()
    return M


def _csr_product_into(indptr, indices, data, n_cols: int, X: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = A @ X`` for the CSR matrix ``A = (data, indices, indptr)`` of ``n_cols`` columns.

    scipy's kernel ``csr_matvecs`` (``Y += A @ X``) writes into ``out``
    without allocating when ``X`` and ``out`` are C-contiguous float64
    matrices; otherwise (or on a scipy without the kernel) scipy's sparse
    product, which runs the same kernel on a new array.
    """
    h = len(indptr) - 1
    if (
        _CSR_MATVECS is not None
        and X.ndim == 2
        and out.flags.c_contiguous
        and X.flags.c_contiguous
        and out.dtype == X.dtype == np.float64
    ):
        out.fill(0.0)
        try:
            _CSR_MATVECS(
                h, n_cols, X.shape[1], indptr, indices, data, X.reshape(-1), out.reshape(-1)
            )
            return
        except (TypeError, ValueError):  # index or value types the kernel does not take
            pass
    out[...] = sp.csr_matrix((data, indices, indptr), shape=(h, n_cols)) @ X


def _closer_actions(mats, distance, d_rows, rank, dtype, chosen=None):
    """Per ``(row, column)``: the most preferred action with a successor pair one step closer.

    Parameters
    ----------
    mats : list of CSR matrices, each ``(r, n)``
        The rows asked about of each action's transitions (any subset of the MDP's rows).
    distance : int array ``(n, m)``
        Fewest steps to ``S_D`` of every pair (``-1``: unreachable).
    d_rows : int array ``(r, m)``
        The distances of the rows asked about.
    rank : int array ``(r, n_actions)``
        ``rank[i, a]``: action ``a``'s place in row ``i``'s preference (0 first).
    dtype
        Of the actions returned.
    chosen : int array ``(r, m)``, optional
        Actions already chosen (the greedy ones).

    Returns
    -------
    closer : ``(r, m)`` of ``dtype``
        The most preferred action that reaches a successor at distance ``d - 1``
        (exact, over positive probabilities); -1 where ``d <= 0`` or none does.
    chosen_safe : bool ``(r, m)`` or None
        With ``chosen``: whether the chosen action reaches a pair that can reach ``S_D``.
    """
    big = np.iinfo(np.int32).max
    reach = np.where(distance >= 0, distance, big).astype(np.int32)
    shape = d_rows.shape
    closer = np.full(shape, -1, dtype=dtype)
    closer_rank = np.full(shape, len(mats), dtype=dtype)
    better = np.empty(shape, dtype=bool)
    target = d_rows.astype(np.int32)
    target -= 1  # a successor one step closer; never matches where d <= 0
    target[d_rows <= 0] = -2
    chosen_safe = None if chosen is None else np.zeros(shape, dtype=bool)
    nearest = np.empty(shape, dtype=np.int32)
    for a, M in enumerate(mats):
        # the successor pair nearest to S_D under a
        nearest.fill(big)
        counts = np.diff(M.indptr)
        for k in range(int(counts.max(initial=0))):
            rows = np.flatnonzero(counts > k)
            nearest[rows] = np.minimum(nearest[rows], reach[M.indices[M.indptr[rows] + k]])
        r = rank[:, a][:, None]
        np.equal(nearest, target, out=better)
        better &= r < closer_rank
        np.copyto(closer, a, where=better)
        np.copyto(closer_rank, r, where=better)
        if chosen is not None:
            np.equal(chosen, a, out=better)
            better &= nearest < big
            chosen_safe |= better
    return closer, chosen_safe


def _stochastic_recovery(
    transitions: Sequence,
    goal: np.ndarray,
    priority: np.ndarray,
    gamma: float,
    tol: float,
    max_iter: int,
    policy_dtype,
    engine: str = "auto",
):
    """Values, distances and policy of a recovery MDP with stochastic abstract data.

    Exact reverse BFS over positive-probability moves gives the distances and
    so the recoverable set; value iteration runs on the rows holding
    recoverable pairs only (reading the rows that reach ``S_D`` at all), and
    the policy is greedy with ties to ``priority``. Where the values are too
    small to rank the actions (``best <= 10 tol``) or the greedy action cannot
    reach ``S_D``, the most preferred action that reaches a state one step
    closer is taken. Returns ``(values, distance, policy, sweeps, residual)``.

    ``engine`` (one of :data:`ENGINES`) picks the compiled kernel of
    :mod:`factored_reco.recovery._kernel` or this numpy/scipy path; both give
    the same values (within ``tol`` of the fixed point), distances and policy.
    """
    n, m = goal.shape
    mats = _as_csr_list(transitions)
    A = len(mats)
    distance = _support_reach(mats, goal, engine)
    if _compiled(engine, n * m):
        values, policy, sweeps, residual = _jit.kernel("recovery._kernel").stochastic_recovery(
            mats, goal, distance, priority, gamma, tol, max_iter, policy_dtype
        )
        return values, distance, policy, sweeps, residual
    keep = np.flatnonzero((distance >= 0).any(axis=1))  # rows that can reach S_D at all
    upd = np.flatnonzero((distance > 0).any(axis=1))  # rows with recoverable pairs
    values = np.zeros((n, m))
    policy = np.full((n, m), -1, dtype=policy_dtype)
    if len(upd) == 0:
        return goal.astype(np.float64), distance, policy, 0, 0.0
    # iterate on the rows that reach S_D at all (the others stay 0)
    d_k = distance[keep]
    # Gauss-Seidel order: rows nearer S_D (on average over their contexts) first
    reached = d_k >= 0
    mean_d = np.where(reached, d_k, 0).sum(axis=1) / np.maximum(reached.sum(axis=1), 1)
    order = keep[np.argsort(mean_d, kind="stable")]
    del reached, mean_d
    sub_o = [sp.csr_matrix(P[order][:, order]) for P in mats]
    Vo, sweeps, residual, _ = _goal_value_iteration(sub_o, goal[order], gamma, tol, max_iter)
    Vo[distance[order] < 0] = 0.0  # exact: no path to S_D
    values[order] = Vo
    del Vo, sub_o
    V = values[keep]
    sub_k = [sp.csr_matrix(P[keep][:, keep]) for P in mats]
    in_k = np.full(n, -1, dtype=np.int64)
    in_k[keep] = np.arange(len(keep))
    sub = [M[in_k[upd]] for M in sub_k]
    # greedy actions on the recoverable rows, ties to the expert's preference
    rank = np.empty_like(priority[upd])
    np.put_along_axis(rank, priority[upd], np.arange(A)[None, :], axis=1)
    small = np.int16 if A < np.iinfo(np.int16).max else np.int64
    rank = rank.astype(small)
    actions, best = _greedy(sub, V, gamma, None, rank, 1e-12, small)
    d_u = distance[upd]
    closer, chosen_safe = _closer_actions(sub, d_k, d_u, rank, small, chosen=actions)
    recoverable = d_u > 0
    unresolved = recoverable & ((best <= 10.0 * tol) | ~chosen_safe)
    actions = np.where(unresolved, closer, actions)
    policy[upd] = np.where(recoverable, actions, -1)
    return values, distance, policy, sweeps, residual
