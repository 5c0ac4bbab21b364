"""Solvers for sparse MDPs: value iteration, exact reverse BFS, greedy policies.

Every function here works on any MDP given as one scipy.sparse matrix per
action (``transitions[a][i, j] = P(j | i, a)``; an empty row means the action
leads to an absorbing zero-value sink). Values may be a vector ``(n,)`` or a
matrix ``(n, m)``: a matrix solves ``m`` MDPs that share the transitions and
differ in their rewards or fixed (goal) states, which is how the recovery MDPs
of all contexts are solved at once.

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

from factored_reco.exceptions import ParameterError

__all__ = [
    "ValueIterationResult",
    "value_iteration",
    "shortest_path_lengths",
    "discounted_reach_values",
    "greedy_actions",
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


def _as_csr_list(transitions) -> list[sp.csr_matrix]:
    mats = [sp.csr_matrix(P) for P in transitions]
    if not mats:
        raise ParameterError("transitions must hold one matrix per action; got none")
    n = mats[0].shape[0]
    for a, P in enumerate(mats):
        if P.shape != (n, n):
            raise ParameterError(
                f"transitions[{a}] has shape {P.shape}; every matrix must be ({n}, {n})"
            )
    return mats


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
    if not 0.0 <= gamma < 1.0:
        raise ParameterError(f"gamma must satisfy 0 <= gamma < 1; got {gamma}")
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
    bound = gamma / (1.0 - gamma) if gamma > 0 else 0.0
    new = np.empty_like(V)
    residual = np.inf
    it = 0
    stackable = R is None or (R.ndim >= 2 and R.shape[0] in (1, len(mats)))
    if stackable and V.size * len(mats) <= _STACKED_VI_ENTRIES:
        # small problems: one product with the stacked matrices per sweep (the same
        # row sums, so the same values bit for bit, without a sparse call per action)
        stacked = sp.vstack(mats, format="csr") if len(mats) > 1 else mats[0]
        qshape = (len(mats),) + shape
        for it in range(1, max_iter + 1):
            Q = (stacked @ V).reshape(qshape)
            Q *= gamma
            if R is not None:
                Q += R
            np.max(Q, axis=0, out=new)
            if fixed is not None:
                new[fixed] = fv[fixed]
            residual = float(np.max(np.abs(new - V))) if V.size else 0.0
            V, new = new, V
            if residual * bound <= tol:
                return ValueIterationResult(V, it, residual, True)
        return ValueIterationResult(V, it, residual, False)
    q = np.empty_like(V)
    for it in range(1, max_iter + 1):
        for a, P in enumerate(mats):
            q[...] = P @ V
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
        reach = _reverse_bfs(slots, deg, G, max_depth=max_depth)
        part = reach.stored_levels().astype(np.int32)
        part -= 1
        out = reach.scatter(part, -1, np.int32)
    else:  # a few rows with very many successors: search pair by pair
        out = _frontier_bfs(A, G, max_depth)
    return out[:, 0] if squeeze else out


def _frontier_bfs(A, G: np.ndarray, max_depth: int | None) -> np.ndarray:
    """Reverse BFS over ``(row, column)`` pairs with an explicit frontier (any graph)."""
    n, m = G.shape
    R = sp.csr_matrix(A.T)  # R[j] lists the predecessors of j
    indptr, indices = R.indptr.astype(np.int64), R.indices.astype(np.int64)
    dist = np.full(n * m, -1, dtype=np.int32)
    frontier = np.flatnonzero(G.ravel())
    dist[frontier] = 0
    depth = 0
    while len(frontier) and (max_depth is None or depth < max_depth):
        depth += 1
        rows, cols = np.divmod(frontier, m)
        starts = indptr[rows]
        counts = indptr[rows + 1] - starts
        total = int(counts.sum())
        if total == 0:
            break
        offs = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(
            total, dtype=np.int64
        )
        cand = indices[offs] * m + np.repeat(cols, counts)
        cand = cand[dist[cand] < 0]
        if len(cand) == 0:
            break
        cand = np.unique(cand)
        dist[cand] = depth
        frontier = cand
    return dist.reshape(n, m)


def discounted_reach_values(distances, gamma: float) -> np.ndarray:
    """``gamma ** d`` where ``d >= 0``, else 0: the values of a deterministic recovery MDP.

    Examples
    --------
    >>> discounted_reach_values(np.array([0, 2, -1]), 0.5)
    array([1.  , 0.25, 0.  ])
    """
    d = np.asarray(distances)
    out = np.zeros(d.shape)
    ok = d >= 0
    out[ok] = np.power(gamma, d[ok].astype(np.float64))
    return out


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
    extra = (slice(None),) + (None,) * (V.ndim - 1)
    best = np.full(V.shape, -np.inf)
    best_rank = np.full(V.shape, n_actions, dtype=np.int64)
    actions = np.zeros(V.shape, dtype=np.int64)
    for a, P in enumerate(mats):
        q = P @ V
        q *= gamma
        if R is not None:
            q += R[a] if R.shape[0] > 1 else R[0]
        r = rank[:, a][extra]
        better = (q > best + tie_tol) | ((q >= best - tie_tol) & (r < best_rank))
        best = np.where(better, q, best)
        best_rank = np.where(better, r, best_rank)
        actions = np.where(better, a, actions)
    return actions, best


# ---------------------------------------------------------------------------
# Bit-parallel reverse BFS over many goal columns at once (private)
# ---------------------------------------------------------------------------
#
# The columns (contexts) of a goal matrix are independent searches over the same
# graph. Their reached/frontier sets are stored as bits, 64 columns to a uint64
# word, so one word operation advances 64 searches; a level touches only the
# words next to the frontier (a sparse list of flat word ids). The level at which
# a bit is first set (its distance + 1) is written into bit planes, and, when
# asked, so is the index (+1) of the first successor slot that reached it (the
# recovery policy, with slots in priority order). Decoding the planes into byte
# arrays is a handful of vectorized passes at the end.

_ALL_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)


def _pack_columns(mask: np.ndarray) -> np.ndarray:
    """Bool ``(n, m)`` -> uint64 ``(n + 1, W)``: bit ``c % 64`` of word ``c // 64``; last row zero."""
    n, m = mask.shape
    W = max((m + 63) // 64, 1)
    out = np.zeros((n + 1, W * 8), dtype=np.uint8)
    if n and m:
        out[:n, : (m + 7) // 8] = np.packbits(mask, axis=1, bitorder="little")
    return out.view(np.uint64)


def _unpack_planes(planes: list, m: int) -> np.ndarray:
    """Bit planes (each ``(n, W)`` uint64) -> ``(n, m)`` codes ``sum_j bit_j << j`` (uint8/uint16)."""
    n = planes[0].shape[0]
    nb = len(planes)

    def bits(p):
        return np.unpackbits(p.view(np.uint8).reshape(n, -1), axis=1, count=m, bitorder="little")

    acc = bits(planes[0])
    for j in range(1, min(nb, 8)):
        u = bits(planes[j])
        u <<= j
        acc |= u
    if nb <= 8:
        return acc
    out = acc.astype(np.uint16)
    for j in range(8, nb):
        u = bits(planes[j]).astype(np.uint16)
        u <<= j
        out |= u
    return out


def _successor_slots(succ: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Successor table ``(q, n)`` (``n`` = none) -> valid entries first (order kept), degrees, positions.

    ``positions[r, s]`` is the original slot of compressed slot ``r`` of row ``s``.
    """
    valid = succ < n
    pos = np.argsort(~valid, axis=0, kind="stable")
    return np.take_along_axis(succ, pos, axis=0), valid.sum(axis=0), pos


def _csr_slots(A: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Distinct successors (self-loops dropped) of a square CSR adjacency as slots ``(q, n)``, degrees."""
    n = A.shape[0]
    A = sp.csr_matrix(A, copy=True)
    A.setdiag(0)
    A.eliminate_zeros()
    A.sum_duplicates()
    deg = np.diff(A.indptr).astype(np.int64)
    q = int(deg.max()) if n and A.nnz else 0
    slots = np.full((q, n), n, dtype=np.int32)
    if q:
        rows = np.repeat(np.arange(n), deg)
        rank = np.arange(A.nnz) - np.repeat(A.indptr[:-1], deg)
        slots[rank, rows] = A.indices
    return slots, deg


@dataclass
class _Reach:
    """Result of :func:`_reverse_bfs` over the rows ``rows`` and columns ``cols`` (all when None)."""

    n: int
    m: int
    rows: np.ndarray | None
    level_planes: list
    code_planes: list | None
    levels: int
    origin: np.ndarray | None = None  # (q', len(rows)): caller's slot index of each recorded slot
    cols: np.ndarray | None = None  # the columns searched (those holding a goal)

    @property
    def n_cols(self) -> int:
        """Number of columns searched."""
        return self.m if self.cols is None else len(self.cols)

    def stored_levels(self) -> np.ndarray:
        """``(len(rows), n_cols)``: distance + 1, 0 where unreached (uint8 or uint16)."""
        return _unpack_planes(self.level_planes, self.n_cols)

    def scatter(self, part: np.ndarray, fill, dtype) -> np.ndarray:
        """A full ``(n, m)`` array with ``part`` at ``(rows, cols)`` and ``fill`` elsewhere."""
        if self.rows is None and self.cols is None:
            return part.astype(dtype, copy=False)
        out = np.full((self.n, self.m), fill, dtype=dtype)
        if self.cols is None:
            out[self.rows] = part
        else:  # np.ix_ is several times faster than out[:, cols] = part
            rows = np.arange(self.n) if self.rows is None else self.rows
            out[np.ix_(rows, self.cols)] = part
        return out


def _reverse_bfs(
    slots: np.ndarray,
    deg: np.ndarray,
    goal: np.ndarray,
    *,
    max_depth: int | None = None,
    record: bool = False,
) -> _Reach:
    """Multi-column reverse BFS: fewest steps from every (row, column) to a goal of its column.

    Parameters
    ----------
    slots : int32 ``(q, n)``
        ``slots[r, s]``: the ``r``-th successor of row ``s``, valid ones first,
        ``n`` past the row's degree. With ``record``, slot order is the
        preference order of the recorded choice.
    deg : ``(n,)`` number of valid slots of each row.
    goal : bool ``(n, m)``
    record : bool
        Also record, for every reached non-goal pair, ``1 +`` the first slot
        whose successor lies one level closer.
    """
    n, m = goal.shape
    q = slots.shape[0]
    cols = None
    if m:
        # a column without a goal is unreachable everywhere: search the others only
        goal_cols = goal.any(axis=0)
        if not goal_cols.all():
            cols = np.flatnonzero(goal_cols)
            goal = goal[:, cols]
    goal_rows = goal.any(axis=1) if m else np.zeros(n, dtype=bool)
    live = (deg > 0) | goal_rows
    rows = None
    origin = np.broadcast_to(np.arange(q)[:, None], (q, n))
    if live.sum() < 0.8 * n:
        # only rows that act or hold goals can ever be reached: search those alone
        rows = np.flatnonzero(live)
        cid = np.full(n + 1, len(rows), dtype=np.int32)
        cid[rows] = np.arange(len(rows), dtype=np.int32)
        slots = cid[slots[:, rows]]
        deg = deg[rows]
        goal = goal[rows]
        # a successor outside `rows` can never be reached: drop it, keep the order
        slots, deg, pos = _successor_slots(slots, len(rows))
        origin = pos
    nn = len(deg)
    bits = _pack_columns(goal)
    W = bits.shape[1]
    # relabel rows by decreasing degree, so that the rows with a slot r form a
    # prefix of any sorted candidate list
    order = np.argsort(-deg, kind="stable").astype(np.int32)
    new_id = np.empty(nn + 1, dtype=np.int32)
    new_id[order] = np.arange(nn, dtype=np.int32)
    new_id[nn] = nn
    qq = int(deg.max()) if nn else 0
    S = new_id[slots[:qq][:, order]].astype(np.int64)
    dsorted = deg[order]
    bound = [int(np.count_nonzero(dsorted > r)) for r in range(qq)]
    # predecessors (CSR by successor), in new labels
    src = np.broadcast_to(np.arange(nn, dtype=np.int32), (qq, nn)).ravel()
    dst = S.ravel()
    keep = dst < nn
    src, dst = src[keep], dst[keep]
    pred = src[np.argsort(dst, kind="stable")]
    indptr = np.zeros(nn + 2, dtype=np.int64)
    np.cumsum(np.bincount(dst, minlength=nn + 1), out=indptr[1:])
    size = (nn + 1) * W
    widx = np.int32 if size < 2**31 - 1 else np.int64
    if W > 1:
        # per word: its row, and the word ids of its successor row's matching word
        row_of = np.repeat(np.arange(nn + 1, dtype=widx), W)
        word_of = np.tile(np.arange(W, dtype=widx), nn + 1)
        Sw = [np.append(S[r], nn).astype(widx)[row_of] * W + word_of for r in range(qq)]
    else:
        Sw = [S[r].astype(widx) for r in range(qq)]
    wbound = [b * W for b in bound]  # rows below bound[r] <=> words below bound[r] * W
    G = np.empty((nn + 1, W), dtype=np.uint64)
    G[:nn] = bits[:nn][order]
    G[nn] = 0
    G = G.ravel()
    F = G.copy()  # frontier: the bits reached at the last level
    NR = ~G  # not yet reached
    NR[nn * W :] = 0
    planes = [G.copy()]
    # recorded code of a pair = its slot r (0-based); slot 0, the commonest, writes nothing
    ncb = max(qq - 1, 1).bit_length()
    cplanes = [np.zeros(size, dtype=np.uint64) for _ in range(ncb)] if record else None
    code_bits = [[j for j in range(ncb) if r >> j & 1] for r in range(qq)]
    fw = np.flatnonzero(G)
    mark = np.zeros(size, dtype=bool)
    level = 0
    while len(fw) and (max_depth is None or level < max_depth):
        ft = row_of[fw] if W > 1 else fw
        starts = indptr[ft]
        cnt = indptr[ft + 1] - starts
        tot = int(cnt.sum())
        if tot == 0:
            break
        offs = np.repeat(starts - (np.cumsum(cnt) - cnt), cnt) + np.arange(tot)
        cand = pred[offs]
        if W > 1:
            cand = cand * W + np.repeat(word_of[fw], cnt)
        if tot * 64 < size:
            cand = np.unique(cand)
        else:
            mark[cand] = True
            cand = np.flatnonzero(mark)
            mark[cand] = False
        free0 = NR[cand]
        ok = free0 != 0
        if not ok.all():
            cand, free0 = cand[ok], free0[ok]
        if len(cand) == 0:
            break
        free = free0.copy()
        if record:
            codes = [np.zeros(len(cand), dtype=np.uint64) for _ in range(ncb)]
            used = [False] * ncb
        for r in range(qq):
            k = len(cand) if bound[r] >= nn else int(np.searchsorted(cand, wbound[r]))
            if k == 0:
                break
            g = F[Sw[r][cand[:k]]]
            g &= free[:k]
            free[:k] ^= g
            if record:
                for j in code_bits[r]:
                    codes[j][:k] |= g
                    used[j] = True
        F[fw] = 0
        new = free0
        new ^= free  # the bits reached at this level
        nz = np.flatnonzero(new)
        if len(nz) == 0:
            break
        level += 1
        if len(nz) < len(cand):
            at_new, new = cand[nz], new[nz]
        else:
            at_new = cand
        NR[at_new] ^= new
        F[at_new] = new
        code = level + 1
        dense = len(at_new) * 4 > size
        for j in range(code.bit_length()):
            if j == len(planes):
                planes.append(np.zeros(size, dtype=np.uint64))
            if code >> j & 1:
                if dense:
                    planes[j] |= F
                else:
                    planes[j][at_new] |= new
        if record:
            if any(used):
                # most pairs take slot 0, which writes nothing: update the few other words
                anyc = codes[0].copy()
                for j in range(1, ncb):
                    anyc |= codes[j]
                hit = np.flatnonzero(anyc)
                at = cand[hit]
                for j in range(ncb):
                    if used[j]:
                        cplanes[j][at] |= codes[j][hit]
        fw = at_new
    back = new_id[:nn]
    level_planes = [p.reshape(nn + 1, W)[back] for p in planes]
    code_planes = None
    if record:
        # a code means something only on recoverable pairs: reached and not a goal
        recoverable = (~NR & ~G).reshape(nn + 1, W)[back]
        code_planes = [p.reshape(nn + 1, W)[back] for p in cplanes] + [recoverable]
    origin = origin[:qq] if record else None
    return _Reach(n, m, rows, level_planes, code_planes, level, origin, cols)


def _codes_to_values(code_planes: list, value_of_code: np.ndarray) -> list:
    """Map per-pair slot codes (bit planes) through a per-row table, still as bit planes.

    ``code_planes`` are the planes of the recorded slot ``c`` followed by the
    mask of pairs that have one; ``value_of_code[s, c]`` (positive ints) is
    the value stored for slot ``c`` in row ``s``. Pairs outside the mask get 0.
    """
    *planes, mask = code_planes
    n, W = mask.shape
    nv = max(int(value_of_code.max()) if value_of_code.size else 0, 1).bit_length()
    out = [np.zeros((n, W), dtype=np.uint64) for _ in range(nv)]
    for c in range(value_of_code.shape[1]):
        match = mask.copy()
        for j, p in enumerate(planes):
            np.bitwise_and(match, p if c >> j & 1 else ~p, out=match)
        for b in range(nv):
            rowmask = np.where((value_of_code[:, c] >> b) & 1, _ALL_ONES, np.uint64(0))
            out[b] |= match & rowmask[:, None]
    return out


# ---------------------------------------------------------------------------
# Recovery MDPs: V = 1 on goal pairs, V = gamma max_a P_a V elsewhere (private)
# ---------------------------------------------------------------------------
#
# RecoveryMDP.solve calls these; they take the abstract matrices and the goal
# matrix G[s_bar, context] and never build a ground matrix. Outputs are compact where that is
# exact: policies int8 (int32 with 127+ actions), distances int16 when the BFS depth fits
# (else int32; saved solutions keep the dtype), values float64 (float32 would round
# gamma ** d by up to 6e-8, above the 1e-9 the solvers promise).


#: Store distances as int16 when they fit.
_COMPACT_DISTANCES = True


def _distance_dtype(levels: int):
    if _COMPACT_DISTANCES and levels < np.iinfo(np.int16).max - 1:
        return np.int16
    return np.int32


def _deterministic_successors(transitions: Sequence, n: int) -> np.ndarray:
    """``succ[a, s]``: the one successor of ``(s, a)``; ``n`` when unseen or a self-loop."""
    succ = np.full((len(transitions), n), n, dtype=np.int32)
    for a, P in enumerate(transitions):
        P = sp.csr_matrix(P)
        rows = np.flatnonzero(np.diff(P.indptr))
        succ[a, rows] = P.indices[P.indptr[rows]]
    succ[succ == np.arange(n, dtype=np.int32)] = n  # a self-loop never brings S_D closer
    return succ


def _deterministic_recovery(
    transitions: Sequence, goal: np.ndarray, priority: np.ndarray, policy_dtype
) -> tuple[np.ndarray, np.ndarray]:
    """Exact distances ``d`` and policy of a deterministic recovery MDP (values are ``gamma ** d``).

    One bit-parallel reverse BFS gives ``d`` and, for every pair, the most
    preferred action (``priority[s]`` order) whose successor is one step
    closer. Returns ``(distance, policy)`` over ``goal``'s shape;
    :func:`values_from_distances` turns ``d`` into the values.
    """
    n, m = goal.shape
    succ = _deterministic_successors(transitions, n)
    ordered = np.take_along_axis(succ.T, priority.astype(np.int64), axis=1).T  # priority order
    slots, deg, pos = _successor_slots(np.ascontiguousarray(ordered), n)
    reach = _reverse_bfs(slots, deg, goal, record=True)
    stored = reach.stored_levels()  # d + 1, 0 where S_D is out of reach
    ddt = _distance_dtype(reach.levels)
    dpart = stored.astype(ddt)
    dpart -= 1
    distance = reach.scatter(dpart, -1, ddt)
    del stored, dpart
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


def values_from_distances(distance: np.ndarray, gamma: float) -> np.ndarray:
    """``gamma ** d`` where ``d >= 0``, 0 where ``d = -1``, by one table look-up.

    Bit for bit :func:`discounted_reach_values` (the table holds
    ``numpy.power(gamma, k)``), without a temporary of the distances' size.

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


def _support_reach(transitions: Sequence, goal: np.ndarray) -> np.ndarray:
    """Exact fewest steps to a goal pair over positive-probability moves (int16/int32, -1 unreachable)."""
    slots, deg = _csr_slots(support_graph(transitions))
    reach = _reverse_bfs(slots, deg, goal)
    ddt = _distance_dtype(reach.levels)
    part = reach.stored_levels().astype(ddt)
    part -= 1
    return reach.scatter(part, -1, ddt)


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
            _spmm_into(M, W, out if i == 0 else tmp)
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
    flat = V.reshape(-1)
    matvecs = _csr_matvecs()
    for r0, r1, parts in blocks:
        h = r1 - r0
        o, t = out[:h], tmp[:h]
        for i, (indptr, indices, data) in enumerate(parts):
            x = o if i == 0 else t
            if matvecs is None:
                x[...] = sp.csr_matrix((data, indices, indptr), shape=(h, n)) @ V
            else:
                x.fill(0.0)
                matvecs(h, n, k, indptr, indices, data, flat, x.reshape(-1))
            if i:
                np.maximum(o, t, out=o)
        np.copyto(o, 1.0, where=goal[r0:r1])
        old = V[r0:r1]
        np.subtract(o, old, out=t)
        moved = t > quiet
        live_cols |= moved.any(axis=0)
        rows_moved[r0:r1] = moved.any(axis=1)
        old[...] = o


def _csr_matvecs():
    """scipy's in-place kernel ``Y += A @ X`` for CSR ``A`` and C-ordered ``X``, or None."""
    try:
        from scipy.sparse._sparsetools import csr_matvecs
    except ImportError:  # a scipy without it
        return None
    return csr_matvecs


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


def _spmm_into(M: sp.csr_matrix, X: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = M @ X`` for a CSR matrix and a C-contiguous float64 matrix, without allocating."""
    if not (out.flags.c_contiguous and X.flags.c_contiguous and out.dtype == X.dtype == np.float64):
        out[...] = M @ X
        return
    out.fill(0.0)
    try:
        from scipy.sparse import _sparsetools

        _sparsetools.csr_matvecs(
            M.shape[0], M.shape[1], X.shape[1], M.indptr, M.indices, M.data, X.ravel(), out.ravel()
        )
    except (ImportError, AttributeError, TypeError, ValueError):  # a scipy without it
        out[...] = M @ X


def _stochastic_recovery(
    transitions: Sequence,
    goal: np.ndarray,
    priority: np.ndarray,
    gamma: float,
    tol: float,
    max_iter: int,
    policy_dtype,
):
    """Values, distances and policy of a recovery MDP with stochastic abstract data.

    Exact reverse BFS over positive-probability moves gives the distances and
    so the recoverable set; value iteration runs on the rows holding
    recoverable pairs only (reading the rows that reach ``S_D`` at all), and
    the policy is greedy with ties to ``priority``. Where the values are too
    small to rank the actions (``best <= 10 tol``) or the greedy action cannot
    reach ``S_D``, the most preferred action that reaches a state one step
    closer is taken. Returns ``(values, distance, policy, sweeps, residual)``.
    """
    n, m = goal.shape
    mats = _as_csr_list(transitions)
    A = len(mats)
    distance = _support_reach(mats, goal)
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
    shape = (len(upd), m)
    small = np.int16 if A < np.iinfo(np.int16).max else np.int64
    rank = rank.astype(small)
    best = np.full(shape, -np.inf)
    best_rank = np.full(shape, A, dtype=small)
    actions = np.zeros(shape, dtype=small)
    big = np.iinfo(np.int32).max
    reach = np.where(d_k >= 0, d_k, big).astype(np.int32)
    d_u = distance[upd]
    closer = np.zeros(shape, dtype=small)
    closer_rank = np.full(shape, A, dtype=small)
    better = np.empty(shape, dtype=bool)
    tie = np.empty(shape, dtype=bool)
    lim = np.empty(shape)
    for a, M in enumerate(sub):
        q = M @ V
        q *= gamma
        r = rank[:, a][:, None]
        # better = (q > best + 1e-12) | ((q >= best - 1e-12) & (r < best_rank)), in place
        np.add(best, 1e-12, out=lim)
        np.greater(q, lim, out=better)
        np.subtract(best, 1e-12, out=lim)
        np.greater_equal(q, lim, out=tie)
        tie &= r < best_rank
        better |= tie
        np.copyto(best, q, where=better)
        np.copyto(best_rank, r, where=better)
        np.copyto(actions, a, where=better)
        del q
    del best_rank, lim, tie
    target = d_u.astype(np.int32)
    target -= 1  # a successor one step closer; never matches where d_u <= 0
    target[d_u <= 0] = -2
    chosen_safe = np.zeros(shape, dtype=bool)
    nearest = np.empty(shape, dtype=np.int32)
    for a, M in enumerate(sub):
        # the successor pair nearest to S_D under a (exact, over positive probabilities)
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
        np.equal(actions, a, out=better)
        better &= nearest < big
        chosen_safe |= better
    del nearest, better
    recoverable = d_u > 0
    unresolved = recoverable & ((best <= 10.0 * tol) | ~chosen_safe)
    actions = np.where(unresolved, closer, actions)
    policy[upd] = np.where(recoverable, actions, -1)
    return values, distance, policy, sweeps, residual
