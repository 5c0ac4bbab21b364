"""The bit-parallel reverse BFS engine: fewest steps to a goal, for many goal columns at once.

The columns (contexts) of a goal matrix are independent searches over the same
graph. Their reached/frontier sets are stored as bits, 64 columns to a uint64
word, so one word operation advances 64 searches; a level touches only the
words next to the frontier (a sparse list of flat word ids). The level at which
a bit is first set (its distance + 1) is written into bit planes, and, when
asked, so is the index (+1) of the first successor slot that reached it (the
recovery policy, with slots in priority order). Decoding the planes into byte
arrays is a handful of vectorized passes at the end. :func:`_frontier_bfs` is
the plain explicit-frontier search for graphs with a few rows of very many
successors.

Everything here is private: :func:`factored_reco.solvers.shortest_path_lengths`
is the public entry point, and the recovery solvers
(:mod:`factored_reco.recovery.solve`) use the engine directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

_ALL_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)


def _pack_columns(mask: np.ndarray) -> np.ndarray:
    """Bool ``(n, m)`` -> uint64 ``(n + 1, W)``: bit ``c % 64`` of word ``c // 64``; last row zero."""
    n, m = mask.shape
    W = max((m + 63) // 64, 1)
    out = np.zeros((n + 1, W * 8), dtype=np.uint8)
    if n and m:
        out[:n, : (m + 7) // 8] = np.packbits(mask, axis=1, bitorder="little")
    return out.view(np.uint64)


def _spread_bytes() -> np.ndarray:
    """``table[b]``: the uint64 whose byte ``k`` is bit ``k`` of ``b`` (0 or 1), for every byte ``b``."""
    b = np.arange(256, dtype=np.uint64)
    table = np.zeros(256, dtype=np.uint64)
    for k in range(8):
        table |= ((b >> np.uint64(k)) & np.uint64(1)) << np.uint64(8 * k)
    return table


_SPREAD = _spread_bytes()


def _unpack_planes(planes: list, m: int) -> np.ndarray:
    """Bit planes (each ``(n, W)`` uint64) -> ``(n, m)`` codes ``sum_j bit_j << j`` (uint8/uint16/uint32).

    Bit ``c`` of a row is pair ``c``; its code's bit ``j`` is in plane ``j``. Eight
    planes at a time, each byte of a plane is spread by a 256-entry table into
    the eight output bytes of its pairs (one look-up per 8 pairs and plane,
    not one unpacked byte per pair and plane).

    >>> p0 = np.array([[0b0101]], dtype=np.uint64)   # pairs 0 and 2 have bit 0
    >>> p1 = np.array([[0b0110]], dtype=np.uint64)   # pairs 1 and 2 have bit 1
    >>> _unpack_planes([p0, p1], 4).tolist()
    [[1, 2, 3, 0]]
    """
    n = planes[0].shape[0]
    nb = len(planes)
    dtype = np.uint8 if nb <= 8 else np.uint16 if nb <= 16 else np.uint32
    out = np.zeros((n, m), dtype=dtype)
    if n == 0 or m == 0:
        return out
    planes = [np.ascontiguousarray(p).view(np.uint8) for p in planes]  # (n, W * 8) bytes
    # rows in chunks whose spread words (8 bytes per pair) stay in the cache
    step = max(1, (1 << 17) // planes[0].shape[1])
    acc = np.empty((min(step, n), planes[0].shape[1]), dtype=np.uint64)
    v = np.empty_like(acc)
    for r0 in range(0, n, step):
        r1 = min(n, r0 + step)
        a, t = acc[: r1 - r0], v[: r1 - r0]
        for g in range(0, nb, 8):
            for j, p in enumerate(planes[g : g + 8]):
                np.take(_SPREAD, p[r0:r1], out=a if j == 0 else t)
                if j:
                    t <<= np.uint64(j)
                    a |= t
            byte = a.view(np.uint8).reshape(r1 - r0, -1)[:, :m]
            if g == 0:
                out[r0:r1] = byte
            else:
                part = byte.astype(dtype)
                part <<= g
                out[r0:r1] |= part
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

    def distances(self, dtype) -> np.ndarray:
        """The full ``(n, m)`` distances in ``dtype``: fewest steps, ``-1`` where unreached."""
        part = np.subtract(self.stored_levels(), 1, dtype=dtype)  # one pass: cast and shift
        return self.scatter(part, -1, dtype)

    def scatter(self, part: np.ndarray, fill, dtype) -> np.ndarray:
        """A full ``(n, m)`` array with ``part`` at ``(rows, cols)`` and ``fill`` elsewhere."""
        if self.rows is None and self.cols is None:
            return part.astype(dtype, copy=False)
        if self.cols is None:
            out = np.full((self.n, self.m), fill, dtype=dtype)
            out[self.rows] = part
            return out
        # when every row was searched each is written whole below: no fill first
        if self.rows is None:
            out = np.empty((self.n, self.m), dtype=dtype)
        else:
            out = np.full((self.n, self.m), fill, dtype=dtype)
        # columns placed in row chunks that stay in the cache, then whole rows copied
        # (about 2x faster than out[np.ix_(rows, cols)] = part, itself far faster than
        # out[:, cols] = part)
        rows = np.arange(self.n) if self.rows is None else self.rows
        step = max(1, (1 << 18) // max(self.m, 1))
        tmp = np.empty((min(step, len(rows)), self.m), dtype=dtype)
        for r0 in range(0, len(rows), step):
            t = tmp[: min(step, len(rows) - r0)]
            t.fill(fill)
            t[:, self.cols] = part[r0 : r0 + step]
            out[rows[r0 : r0 + step]] = t
        return out


def _search_domain(slots: np.ndarray, deg: np.ndarray, goal: np.ndarray):
    """The part of a reverse search that can be reached: its columns with a goal, rows that act or hold one.

    Returns ``(slots, deg, goal, rows, origin, cols)``: the restricted inputs,
    the kept rows (``None``: all), each kept slot's original slot index and
    the kept columns (``None``: all).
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
        slots, deg, origin = _successor_slots(slots, len(rows))
    return slots, deg, goal, rows, origin, cols


def _predecessors(S: np.ndarray, nn: int) -> tuple[np.ndarray, np.ndarray]:
    """Predecessor lists (CSR by successor) of the successor table ``S`` (``nn`` past the end)."""

    qq = S.shape[0]
    src = np.broadcast_to(np.arange(nn, dtype=np.int32), (qq, nn)).ravel()
    dst = S.ravel()
    keep = dst < nn
    src, dst = src[keep], dst[keep]
    pred = src[np.argsort(dst, kind="stable")]
    indptr = np.zeros(nn + 2, dtype=np.int64)
    np.cumsum(np.bincount(dst, minlength=nn + 1), out=indptr[1:])
    return pred, indptr


def _record_codes(cplanes: list, codes: list, used: list, cand: np.ndarray) -> None:
    """Add one level's recorded slot codes to their bit planes, at the words that have one."""

    # most pairs take slot 0, which writes nothing: update the few other words
    anyc = codes[0].copy()
    for j in range(1, len(codes)):
        anyc |= codes[j]
    hit = np.flatnonzero(anyc)
    at = cand[hit]
    for j in range(len(codes)):
        if used[j]:
            cplanes[j][at] |= codes[j][hit]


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
    slots, deg, goal, rows, origin, cols = _search_domain(slots, deg, goal)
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
    pred, indptr = _predecessors(S, nn)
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
        if record and any(used):
            _record_codes(cplanes, codes, used, cand)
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
