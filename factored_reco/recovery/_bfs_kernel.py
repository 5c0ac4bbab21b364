"""The compiled bit-parallel reverse BFS: fewest steps to a goal, and the recorded action, for 64 contexts a word.

What :func:`factored_reco.recovery.solve._deterministic_recovery` (distances
and policy) and the stochastic solver's reachability
(:func:`factored_reco.recovery.solve._support_reach`) run when numba is
there (:mod:`factored_reco.recovery._jit`); the same results as the numpy engine of
:mod:`factored_reco._bfs`, bit for bit. Imported only on that path.

The contexts are independent searches over one graph, 64 to a ``uint64``
word; the words are searched in parallel (numba ``prange``). A level pushes
each frontier row's new bits to its predecessors (a predecessor keeps those
it has not reached), then resolves each predecessor that gained bits by
reading its successors' frontier bits in slot order (the expert's
preference order for a deterministic recovery MDP): the first slot that
delivers a bit is that pair's recorded action. (Pulling instead, every row
next to the frontier scanning all its successors whether or not it gains a
bit, took 1.2-1.3x the time at 10^7 states: 0.28 s against 0.21 s on the
grid taxi's ``{y, x, passenger}`` with covering data.)
Distances and actions are written into the full ``(n, m)`` arrays as the
bits arrive, so nothing is decoded afterwards.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from factored_reco.recovery._jit import LOCK, compiling, njit, threads

_ONE = np.uint64(1)


@njit
def _low_bit(x):
    """Index of the lowest set bit of a non-zero uint64."""
    i = 0
    if x & np.uint64(0xFFFFFFFF) == 0:
        x >>= np.uint64(32)
        i += 32
    if x & np.uint64(0xFFFF) == 0:
        x >>= np.uint64(16)
        i += 16
    if x & np.uint64(0xFF) == 0:
        x >>= np.uint64(8)
        i += 8
    if x & np.uint64(0xF) == 0:
        x >>= np.uint64(4)
        i += 4
    if x & np.uint64(0x3) == 0:
        x >>= np.uint64(2)
        i += 2
    if x & _ONE == 0:
        i += 1
    return i


@njit
def _search_word(
    w, per_word, goal, succ_ptr, succ_j, slot_act, pred_ptr, pred_j, record, distance, policy
):
    """Reverse BFS of the contexts ``per_word * w ..`` (at most 64); returns the number of levels."""
    n, m = goal.shape
    c0 = w * per_word
    width = min(per_word, m - c0)
    reached = np.zeros(n, dtype=np.uint64)
    front = np.zeros(n, dtype=np.uint64)  # bits reached at the last level
    new_front = np.zeros(n, dtype=np.uint64)
    rows = np.empty(n, dtype=np.int64)
    next_rows = np.empty(n, dtype=np.int64)
    seen = np.full(n, -1, dtype=np.int64)  # level at which a row was last a candidate
    n_rows = 0
    for s in range(n):
        bits = np.uint64(0)
        for c in range(width):
            if goal[s, c0 + c]:
                bits |= _ONE << np.uint64(c)
                distance[s, c0 + c] = 0
        if bits:
            reached[s] = bits
            front[s] = bits
            rows[n_rows] = s
            n_rows += 1
    level = 0
    while n_rows:
        level += 1
        n_next = 0
        # push: each frontier row offers its new bits to its predecessors; a predecessor
        # keeps the ones it has not reached (bits arriving at this level)
        for t in range(n_rows):
            u = rows[t]
            f = front[u]
            for q in range(pred_ptr[u], pred_ptr[u + 1]):
                p = pred_j[q]
                g = f & ~reached[p]
                if g:
                    if seen[p] != level:
                        seen[p] = level
                        new_front[p] = g
                        next_rows[n_next] = p
                        n_next += 1
                    else:
                        new_front[p] |= g
        # resolve: each bit's action is the first slot (preference order) that delivers it
        for t in range(n_next):
            p = next_rows[t]
            free = new_front[p]
            reached[p] |= free
            for k in range(succ_ptr[p], succ_ptr[p + 1]):
                g = front[succ_j[k]] & free
                if g:
                    free ^= g
                    while g:
                        c = _low_bit(g)
                        g &= g - _ONE
                        distance[p, c0 + c] = level
                        if record:
                            policy[p, c0 + c] = slot_act[k]
                    if free == 0:
                        break
        for t in range(n_rows):
            front[rows[t]] = 0
        for t in range(n_next):
            u = next_rows[t]
            front[u] = new_front[u]
            new_front[u] = 0
        rows, next_rows = next_rows, rows
        n_rows = n_next
    return level - 1 if level else 0


@njit(parallel=True)
def _search(
    per_word, goal, succ_ptr, succ_j, slot_act, pred_ptr, pred_j, record, distance, policy, levels
):
    """Every word of contexts (see :func:`_search_word`), in parallel."""
    for w in prange(len(levels)):
        levels[w] = _search_word(
            w,
            per_word,
            goal,
            succ_ptr,
            succ_j,
            slot_act,
            pred_ptr,
            pred_j,
            record,
            distance,
            policy,
        )


@njit
def deterministic_slots(succ, priority):
    """Successor slots of a deterministic recovery MDP in the expert's preference order.

    ``succ[a, s]`` is the successor of ``(s, a)`` (``n``: none); returns the CSR
    ``(succ_ptr, succ_j, slot_act)`` of each row's valid successors, most
    preferred action first, and the action of each slot.
    """
    A, n = succ.shape
    succ_ptr = np.zeros(n + 1, dtype=np.int64)
    succ_j = np.empty(A * n, dtype=np.int32)
    slot_act = np.empty(A * n, dtype=np.int64)
    k = 0
    for s in range(n):
        for r in range(A):
            a = priority[s, r]
            j = succ[a, s]
            if j < n:
                succ_j[k] = j
                slot_act[k] = a
                k += 1
        succ_ptr[s + 1] = k
    return succ_ptr, succ_j[:k], slot_act[:k]


def reverse_bfs(succ_ptr, succ_j, slot_act, goal, distance_dtype, policy_dtype=None):
    """Fewest steps to a goal per ``(row, context)`` (-1 unreached) and, optionally, the recorded action.

    Parameters
    ----------
    succ_ptr, succ_j : CSR of the successors of each row, in slot order (no self-loops)
    slot_act : int array, the action recorded for each slot (with ``policy_dtype``)
    goal : bool ``(n, m)``
    distance_dtype : int16 or int32
    policy_dtype : None (no policy) or the policy's integer dtype

    Returns
    -------
    distance, policy, levels : the policy is None without ``policy_dtype``;
        pairs not reached and goal pairs have policy -1.

    Examples
    --------
    A chain ``0 -> 1 -> 2`` with the goal at 2, in one context:

    >>> d, pol, levels = reverse_bfs(np.array([0, 1, 2, 2]), np.array([1, 2], np.int32),
    ...                              np.array([5, 7], np.int8), np.array([[False], [False], [True]]),
    ...                              np.int16, np.int8)
    >>> d.ravel().tolist(), pol.ravel().tolist(), levels
    ([2, 1, 0], [5, 7, -1], 2)
    """
    n, m = goal.shape
    record = policy_dtype is not None
    distance = np.full((n, m), -1, dtype=distance_dtype)
    policy = np.full((n, m) if record else (1, 1), -1, dtype=policy_dtype or np.int8)
    if n == 0 or m == 0:
        return distance, (policy if record else None), 0
    # contexts split into words of at most 64; fewer per word when that gives every thread one
    n_threads = threads(m, float(n) * m, 1e6)
    per_word = max(1, min(64, -(-m // n_threads)))
    n_words = -(-m // per_word)
    succ_ptr = np.ascontiguousarray(succ_ptr, dtype=np.int64)
    succ_j = np.ascontiguousarray(succ_j, dtype=np.int32)
    slot_act = np.ascontiguousarray(slot_act, dtype=policy.dtype)
    src = np.repeat(np.arange(n, dtype=np.int32), np.diff(succ_ptr))
    order = np.argsort(succ_j, kind="stable")
    pred_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(succ_j, minlength=n), out=pred_ptr[1:])
    pred_j = src[order]
    levels = np.zeros(n_words, dtype=np.int64)
    goal_u8 = np.ascontiguousarray(goal).view(np.uint8)
    with compiling():
        import numba

        old = numba.get_num_threads()
        numba.set_num_threads(min(n_threads, n_words))
        try:
            _search(
                per_word,
                goal_u8,
                succ_ptr,
                succ_j,
                slot_act,
                pred_ptr,
                pred_j,
                record,
                distance,
                policy,
                levels,
            )
        finally:
            numba.set_num_threads(old)
    return distance, (policy if record else None), int(levels.max())


@njit
def _small_recovery(succ, goal, priority, policy):
    """:func:`small_recovery`'s search: distances (int32) and levels; ``policy`` filled in place."""
    A, n = succ.shape
    m = goal.shape[1]
    # predecessors of every state over all actions (succ == n: no successor, or a self-loop)
    count = np.zeros(n + 2, dtype=np.int64)
    for a in range(A):
        for s in range(n):
            count[succ[a, s] + 2] += 1
    for t in range(n + 1):
        count[t + 1] += count[t]
    preds = np.empty(A * n, dtype=np.int64)
    for a in range(A):
        for s in range(n):
            t = succ[a, s] + 1
            preds[count[t]] = s
            count[t] += 1
    # bucket t + 1 holds t's predecessors: they now lie at count[t] .. count[t + 1]
    distance = np.full((n, m), -1, dtype=np.int32)
    queue = np.empty(n, dtype=np.int64)
    levels = 0
    for c in range(m):
        head = 0
        tail = 0
        for s in range(n):
            if goal[s, c]:
                distance[s, c] = 0
                queue[tail] = s
                tail += 1
        while head < tail:
            t = queue[head]
            head += 1
            d = distance[t, c] + 1
            for k in range(count[t], count[t + 1]):
                s = preds[k]
                if distance[s, c] < 0:
                    distance[s, c] = d
                    if d > levels:
                        levels = d
                    queue[tail] = s
                    tail += 1
    # a pair's action: the first in its state's priority order whose successor is one closer
    for s in range(n):
        for c in range(m):
            d = distance[s, c]
            if d > 0:
                for r in range(A):
                    a = priority[s, r]
                    t = succ[a, s]
                    if t < n and distance[t, c] == d - 1:
                        policy[s, c] = a
                        break
    return distance, levels


def small_recovery(succ, goal, priority, policy_dtype):
    """Distances and policy of a small deterministic recovery MDP, compiled: the dense search's, bit for bit.

    What :func:`factored_reco.recovery.solve._dense_deterministic_recovery`
    computes (``succ[a, s]`` the successor, ``n`` for none or a self-loop;
    ``priority[s]`` the actions from most to least preferred): fewest steps
    to a goal pair per context by one breadth-first search each, then the
    first action in priority order whose successor is one step closer.
    Returns ``(distance, levels, policy)``, the distances int32 (the caller
    narrows them as the dense search does).

    Examples
    --------
    >>> succ = np.array([[1, 2, 3]], dtype=np.int32)   # 0 -> 1 -> 2, nothing from 2
    >>> d, levels, pol = small_recovery(succ, np.array([[False], [False], [True]]),
    ...                                 np.zeros((3, 1), dtype=np.int64), np.int8)
    >>> d.ravel().tolist(), levels, pol.ravel().tolist()
    ([2, 1, 0], 2, [0, 0, -1])
    """
    n, m = goal.shape
    policy = np.full((n, m), -1, dtype=policy_dtype)
    distance, levels = _small_recovery(
        np.ascontiguousarray(succ, dtype=np.int64),
        np.ascontiguousarray(goal, dtype=np.bool_),
        np.ascontiguousarray(priority, dtype=np.int64),
        policy,
    )
    return distance, int(levels), policy


def warm() -> None:
    """Compile (or load) the search for its common types: int16 or int32 distances, int8 or no policies.

    The distances are int32 from 32765 abstract states on (the most levels a
    search may need), so both are common; int32 policies (127 actions or
    more) compile on first use.
    """
    args = (np.array([0, 1, 1]), np.array([1], np.int32), np.array([0], np.int8))
    goal = np.array([[False], [True]])
    for distance_dtype in (np.int16, np.int32):
        reverse_bfs(*args, goal, distance_dtype, np.int8)
        reverse_bfs(*args, goal, distance_dtype, None)
    with compiling():
        deterministic_slots(np.array([[1, 2]], dtype=np.int32), np.zeros((2, 1), dtype=np.int64))
    warm_small((np.int8, np.int32))


def warm_small(policy_dtypes=(np.int8,)) -> None:
    """Compile (or load) :func:`small_recovery` alone (it starts no thread pool: safe before a fork)."""
    goal = np.array([[False], [True]])
    for dtype in policy_dtypes:
        small_recovery(np.array([[1, 2]], dtype=np.int32), goal, np.zeros((2, 1), np.int64), dtype)


__all__ = ["reverse_bfs", "deterministic_slots", "small_recovery", "warm", "warm_small", "LOCK"]
