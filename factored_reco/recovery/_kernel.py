"""The compiled stochastic recovery solver: block Gauss-Seidel over lanes of contexts, then certification.

What :func:`factored_reco.recovery.solve._stochastic_recovery` runs when
numba is there (:mod:`factored_reco.recovery._jit`); same fixed point, stopping rule
and greedy policy as its numpy path. Imported only on that path (it imports
numba).

Layout. The contexts (columns of ``V[s_bar, context]``) are independent
problems over one abstract transition structure; they are solved in blocks
of 8 or 16 contexts (16 where there are at least 16), the values of a
block kept side by side per abstract state (``vb[s * lanes + lane]``), so
that one pass over a row's transitions backs up every lane at once (SIMD).
Blocks run in parallel (numba ``prange``), each on its own thread.

Per block:

1. settling: asynchronous Gauss-Seidel sweeps of the self-loop-free operator
   ``V(s) = max(V(s), max_a gamma sum_{s' != s} P_a(s'|s) V(s') / (1 - gamma
   P_a(s|s)))`` from the goal indicator (a lower bound, so values only rise;
   the ``max`` with the old value holds the goal pairs at 1 without a mask).
   The first sweep visits every row in the order of the smallest BFS
   distance of its lanes (rows nearer ``S_D`` first); later sweeps only the
   rows one of whose successors rose by more than ``quiet`` (a row's
   predecessors are woken when it moves), in index order (measured at 10^7:
   10-30% more backups than in the distance order, 30-50% less time, the
   values read in memory order). Large abstract spaces are relabelled first
   (reverse Cuthill-McKee), so that index order is also near-neighbour order;
2. certification: full synchronous sweeps ``W = T V`` of the plain operator
   ``T V = gamma max_a P_a V`` (goal pairs 1) until ``residual * gamma / (1 -
   gamma) <= tol``, ``residual = max |W - V|``; if a block is not certified
   it settles again from ``W``. The result is ``W``, the same rule and the
   same guarantee as the numpy path (values within ``tol`` of the fixed
   point);
3. the greedy policy on ``W``: per pair, the action with the largest ``gamma
   P_a W`` (ties within 1e-12 to the expert's preference), replaced by the
   most preferred action that reaches a pair one BFS step closer where the
   values are too small to rank the actions or the greedy one cannot reach
   ``S_D``; exactly the rule of the numpy path.

Rows may be substochastic (missing mass goes to a value-0 sink).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import prange

from factored_reco.recovery._jit import LOCK, compiling, njit, threads
from factored_reco.recovery._lanes import CHUNK, WIDTHS, settle8, settle16

#: ties in the greedy policy, as in :func:`factored_reco.solvers._greedy`
TIE_TOL = 1e-12
_BIG = np.int64(1) << 40


def layout(mats: list, gamma: float, perm=None) -> tuple:
    """The arrays the kernel reads, from the abstract matrices (one CSR ``(n, n)`` per action).

    Returns ``(seg_ptr, seg_chunk, cj, cw, pred_ptr, pred_j, pa_ptr, pa_j, pa_p)``:

    - the self-loop-free backup, ``gamma`` folded in: row ``s``'s segments
      (one per action with a successor other than ``s``) are
      ``seg_ptr[s]:seg_ptr[s+1]``; segment ``k``'s chunks of :data:`CHUNK`
      entries ``seg_chunk[k]:seg_chunk[k+1]``, chunk ``c``'s entries
      ``cj[c*CHUNK:]`` / ``cw[c*CHUNK:]`` (padded with weight 0 on row 0);
    - the rows' predecessors over those entries (distinct, no self-loops):
      ``pred_j[pred_ptr[s]:pred_ptr[s+1]]``;
    - the plain matrices, for certification and the policy: the entries of
      ``(s, a)`` are ``pa_ptr[s*A+a]:pa_ptr[s*A+a+1]`` in CSR order.

    With ``perm`` (new row -> original row), every row and column is
    relabelled: row ``s`` of the result is row ``perm[s]`` of ``mats``.

    Examples
    --------
    >>> P = [sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))]
    >>> seg_ptr, seg_chunk, cj, cw, *_ = layout(P, 0.9)
    >>> seg_ptr.tolist(), cj.tolist()[:1], round(float(cw[0]), 6)   # 0.9 * 0.5 / (1 - 0.45)
    ([0, 1, 1], [1], 0.818182)
    """
    n = mats[0].shape[0]
    A = len(mats)
    new = np.arange(n, dtype=np.int64)
    if perm is not None:
        new[perm] = np.arange(n, dtype=np.int64)  # original row -> new row
    rows_l, cols_l, w_l, act_l = [], [], [], []
    rows_p, cols_p, p_l, act_p = [], [], [], []
    for a, M in enumerate(mats):
        M = sp.csr_matrix(M, dtype=np.float64, copy=True)
        M.sum_duplicates()
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(M.indptr))
        rows_p.append(new[rows])
        cols_p.append(new[M.indices].astype(np.int32))
        p_l.append(M.data)
        act_p.append(np.full(len(rows), a, dtype=np.int64))
        diag = M.indices == rows
        p_self = np.zeros(n)
        p_self[rows[diag]] = M.data[diag]
        off = ~diag & (M.data > 0)
        scale = gamma / (1.0 - gamma * p_self)
        rows_l.append(new[rows[off]])
        cols_l.append(new[M.indices[off]].astype(np.int32))
        w_l.append(M.data[off] * scale[rows[off]])
        act_l.append(np.full(int(off.sum()), a, dtype=np.int64))
    # the self-loop-free segments, ordered by (row, action), columns in CSR order
    rows, cols, w, act = (np.concatenate(x) for x in (rows_l, cols_l, w_l, act_l))
    order = np.argsort(rows * A + act, kind="stable")
    rows, cols, w, key = rows[order], cols[order], w[order], (rows * A + act)[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if len(key) else np.zeros(0, int)
    counts = np.diff(np.r_[starts, len(key)])
    seg_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[starts], minlength=n), out=seg_ptr[1:])
    chunks = -(-counts // CHUNK)
    seg_chunk = np.zeros(len(starts) + 1, dtype=np.int64)
    np.cumsum(chunks, out=seg_chunk[1:])
    cj = np.zeros(int(seg_chunk[-1]) * CHUNK, dtype=np.int32)
    cw = np.zeros(len(cj))
    slot = np.repeat(seg_chunk[:-1] * CHUNK - starts, counts) + np.arange(len(key))
    cj[slot], cw[slot] = cols, w
    pred = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (cols, rows)), shape=(n, n))
    pred.sum_duplicates()
    # the plain entries, ordered by (row, action), CSR order kept within each
    rows, cols, p, act = (np.concatenate(x) for x in (rows_p, cols_p, p_l, act_p))
    order = np.argsort(rows * A + act, kind="stable")
    pa_ptr = np.zeros(n * A + 1, dtype=np.int64)
    np.cumsum(np.bincount((rows * A + act)[order], minlength=n * A), out=pa_ptr[1:])
    return (
        seg_ptr,
        seg_chunk,
        cj,
        cw,
        pred.indptr.astype(np.int64),
        pred.indices.astype(np.int32),
        pa_ptr,
        cols[order],
        p[order],
    )


@njit
def _settle_lanes(lanes, vb, order, later, live, dirty, lay, quiet, full, budget, count):
    """The settling sweeps of the block's width (:func:`~factored_reco.recovery._lanes.settle16`
    or ``settle8``), chosen once per call; returns the sweeps done."""
    if lanes == 16:
        return settle16(vb, order, later, live, dirty, lay, quiet, full, budget, count)
    return settle8(vb, order, later, live, dirty, lay, quiet, full, budget, count)


@njit
def _plain_backup(lanes, vb, out, order, goal, dist, c0, nl, pa_ptr, pa_j, pa_p, A, gamma):
    """``out = T vb`` on the rows of ``order`` (goal pairs 1, unreachable 0); returns ``max |out - vb|``."""
    residual = 0.0
    acc = np.empty(lanes)
    best = np.empty(lanes)
    for t in range(len(order)):
        s = order[t]
        o = s * lanes
        for lane in range(lanes):
            best[lane] = 0.0
        for a in range(A):
            for lane in range(lanes):
                acc[lane] = 0.0
            for e in range(pa_ptr[s * A + a], pa_ptr[s * A + a + 1]):
                p = pa_p[e]
                jo = pa_j[e] * lanes
                for lane in range(lanes):
                    acc[lane] += p * vb[jo + lane]
            for lane in range(lanes):
                best[lane] = max(best[lane], acc[lane] * gamma)
        for lane in range(nl):
            v = best[lane]
            if goal[s, c0 + lane]:
                v = 1.0
            elif dist[s, c0 + lane] < 0:
                v = 0.0
            out[o + lane] = v
            residual = max(residual, abs(v - vb[o + lane]))
    return residual


@njit
def _greedy_lanes(
    lanes, res, order, dist, ext, c0, nl, pa_ptr, pa_j, pa_p, rank, A, gamma, tol, policy
):
    """The greedy policy on ``res`` for the recoverable pairs of the rows of ``order`` (see the module)."""
    for t in range(len(order)):
        s = order[t]
        for lane in range(nl):
            d = dist[s, c0 + lane]
            if d <= 0:
                continue
            best = -np.inf
            best_rank = A
            chosen = 0
            chosen_near = _BIG
            closer = -1
            closer_rank = A
            for a in range(A):
                acc = 0.0
                near = _BIG
                for e in range(pa_ptr[s * A + a], pa_ptr[s * A + a + 1]):
                    j = pa_j[e]
                    acc += pa_p[e] * res[j * lanes + lane]
                    dj = dist[j, c0 + lane]
                    if 0 <= dj < near:
                        near = dj
                q = acc * gamma
                r = rank[s, a]
                if q > best + TIE_TOL or (q >= best - TIE_TOL and r < best_rank):
                    best, best_rank, chosen, chosen_near = q, r, a, near
                if near == d - 1 and r < closer_rank:
                    closer, closer_rank = a, r
            if best <= 10.0 * tol or chosen_near == _BIG:
                chosen = closer
            policy[ext[s], c0 + lane] = chosen


@njit(parallel=True)
def _solve_blocks(
    lanes,
    goal,
    dist,
    ext,
    lay,
    rank,
    gamma,
    tol,
    quiet,
    max_iter,
    values,
    policy,
    stats,
):
    """Every block of ``lanes`` contexts: settle, certify, greedy policy (see the module)."""
    seg_ptr, seg_chunk, cj, cw, pred_ptr, pred_j, pa_ptr, pa_j, pa_p = lay
    n, m = goal.shape
    A = rank.shape[1]
    bound = gamma / (1.0 - gamma)
    n_blocks = (m + lanes - 1) // lanes
    for b in prange(n_blocks):
        c0 = b * lanes
        nl = min(lanes, m - c0)
        vb = np.zeros(n * lanes)
        live = np.zeros(n, dtype=np.uint8)
        key = np.full(n, _BIG)
        for s in range(n):
            for lane in range(nl):
                if goal[s, c0 + lane]:
                    vb[s * lanes + lane] = 1.0
                d = dist[s, c0 + lane]
                if d > 0:
                    live[s] = 1
                    key[s] = min(key[s], d)
        rows = np.flatnonzero(live)
        order = rows[np.argsort(key[rows], kind="mergesort")]
        later = rows  # later sweeps in index order: fewer cache misses, though more backups
        dirty = np.zeros(n, dtype=np.uint8)
        count = np.zeros(1, dtype=np.int64)
        sweeps = _settle_lanes(
            lanes, vb, order, later, live, dirty, lay, quiet, True, max_iter, count
        )
        res = vb
        residual = 0.0 if len(order) == 0 else np.inf
        certified = len(order) == 0
        out = np.empty_like(vb)
        while not certified and sweeps < max_iter:
            out[:] = vb
            residual = _plain_backup(
                lanes, vb, out, order, goal, dist, c0, nl, pa_ptr, pa_j, pa_p, A, gamma
            )
            sweeps += 1
            res = out
            if residual * bound <= tol:
                certified = True
                break
            vb[:] = out  # settle again from T V (a lower bound above V)
            for t in range(len(order)):
                dirty[order[t]] = 1
            sweeps += _settle_lanes(
                lanes,
                vb,
                order,
                later,
                live,
                dirty,
                lay,
                quiet,
                False,
                max_iter - sweeps,
                count,
            )
            res = vb
        _greedy_lanes(
            lanes, res, order, dist, ext, c0, nl, pa_ptr, pa_j, pa_p, rank, A, gamma, tol, policy
        )
        for s in range(n):
            for lane in range(nl):
                values[ext[s], c0 + lane] = (
                    res[s * lanes + lane] if dist[s, c0 + lane] >= 0 else 0.0
                )
        stats[b, 0] = sweeps
        stats[b, 1] = residual
        stats[b, 2] = 1.0 if certified else 0.0
        stats[b, 3] = count[0]
        stats[b, 4] = len(order)


#: per block of the last solve: sweeps, residual, certified, row backups, rows swept
LAST_STATS = None


#: Relabel the rows (reverse Cuthill-McKee) from this many abstract states: below it a block's
#: values (8 or 16 contexts x 8 bytes a row) stay in the L2 cache whatever the order.
RELABEL_MIN_ROWS = 1 << 15


def _support(mats):
    """Boolean pattern of every action's transitions (the relabelling's graph)."""
    A = sp.csr_matrix(mats[0], dtype=bool)
    for M in mats[1:]:
        A = A + sp.csr_matrix(M, dtype=bool)
    return A


def stochastic_recovery(mats, goal, distance, priority, gamma, tol, max_iter, policy_dtype):
    """Values and policy of a recovery MDP with stochastic data, given the exact BFS distances.

    Parameters and results as :func:`factored_reco.recovery.solve._stochastic_recovery`
    (which computes ``distance`` and calls this); returns ``(values, policy,
    sweeps, residual)``: ``sweeps`` and ``residual`` of the slowest block.

    Examples
    --------
    A two-state chain: state 1 is the goal, state 0 moves there with 0.5
    (else stays): ``V(0) = 0.9 * 0.5 / (1 - 0.9 * 0.5)``.

    >>> P = [sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))]
    >>> goal = np.array([[False], [True]])
    >>> V, pol, sweeps, res = stochastic_recovery(P, goal, np.array([[1], [0]], np.int16),
    ...                                           np.zeros((2, 1), int), 0.9, 1e-12, 100, np.int8)
    >>> round(float(V[0, 0]), 12), pol.ravel().tolist()
    (0.818181818182, [0, -1])
    """
    n, m = goal.shape
    A = len(mats)
    values = np.zeros((n, m))
    policy = np.full((n, m), -1, dtype=policy_dtype)
    if n == 0 or m == 0:
        return values, policy, 0, 0.0
    # rows relabelled so that a row's successors lie near it (reverse Cuthill-McKee) where a
    # block's values outgrow the cache; the results are written back in the original order
    perm = None
    if n >= RELABEL_MIN_ROWS:
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        perm = reverse_cuthill_mckee(sp.csr_matrix(_support(mats)), symmetric_mode=False)
    lay = layout(mats, gamma, perm)
    rank = np.empty((n, A), dtype=np.int16)
    np.put_along_axis(
        rank, priority.astype(np.int64), np.arange(A, dtype=np.int16)[None, :], axis=1
    )
    lanes = WIDTHS[1] if m >= WIDTHS[1] else WIDTHS[0]
    n_blocks = -(-m // lanes)
    stats = np.zeros((n_blocks, 5))
    quiet = tol / (gamma / (1.0 - gamma)) * 1e-1
    work = float(np.count_nonzero(distance > 0)) * 50.0
    goal_u8 = np.ascontiguousarray(goal).view(np.uint8)
    dist = np.ascontiguousarray(distance)
    ext = np.arange(n, dtype=np.int64)
    if perm is not None:
        ext = perm.astype(np.int64)
        goal_u8, dist, rank = goal_u8[ext], dist[ext], rank[ext]
    with compiling():
        import numba

        old = numba.get_num_threads()
        numba.set_num_threads(threads(n_blocks, work))
        try:
            _solve_blocks(
                lanes,
                goal_u8,
                dist,
                ext,
                lay,
                rank,
                gamma,
                tol,
                quiet,
                max_iter,
                values,
                policy,
                stats,
            )
        finally:
            numba.set_num_threads(old)
    global LAST_STATS
    LAST_STATS = stats
    return values, policy, int(stats[:, 0].max()), float(stats[:, 1].max())


def warm() -> None:
    """Compile (or load) the solver for its common argument types: int16 distances, int8 policies.

    Other types (int32 distances past 32765 BFS levels, int32 policies with
    127 actions or more) compile on first use.
    """
    P = [sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))]
    goal = np.array([[False], [True]])
    dist = np.array([[1], [0]], dtype=np.int16)
    stochastic_recovery(P, goal, dist, np.zeros((2, 1), int), 0.9, 1e-12, 10, np.int8)


__all__ = ["layout", "stochastic_recovery", "warm", "LOCK"]
