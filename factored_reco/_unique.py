"""``numpy.unique`` for integer arrays, by counting where the values are dense and by sorting otherwise.

numpy 2.x's ``np.unique`` hashes when no inverse is asked for and argsorts
when one is: on 10^7 int64 values both take seconds, where counting
(``np.bincount`` over a value range not much larger than the array) takes
tens of milliseconds and ``np.sort`` (SIMD) a fraction of a second. The data
checks group millions of rows by small-integer codes, so they call
:func:`unique` instead; the results are equal to ``np.unique``'s, element for
element and dtype for dtype (tested against it).

Examples
--------
>>> import numpy as np
>>> values, inverse, counts = unique(np.array([5, 3, 5, 9]), return_inverse=True,
...                                  return_counts=True)
>>> values.tolist(), inverse.tolist(), counts.tolist()
([3, 5, 9], [1, 0, 1, 2], [1, 2, 1])
"""

from __future__ import annotations

import numpy as np

__all__ = ["unique"]

#: Count over a value range up to this many times the array's length (at least 2^22 values,
#: or :data:`_SMALL_FACTOR` times the length for short arrays: counting a range walks all of it,
#: where sorting a few thousand values costs microseconds).
_DENSE_FACTOR = 2
_DENSE_MIN = 1 << 22
_SMALL_FACTOR = 32


def unique(x, return_inverse: bool = False, return_counts: bool = False):
    """``np.unique(x, return_inverse=..., return_counts=...)``, faster on integer arrays.

    Parameters
    ----------
    x : array_like
        Any array; integer arrays take the fast paths, anything else (floats,
        objects) is handed to ``np.unique`` as it is. Flattened, as
        ``np.unique`` does without ``axis``.
    return_inverse, return_counts : bool
        As for ``np.unique``: the inverse has ``x``'s shape, both are int64.

    Returns
    -------
    ndarray or tuple
        The sorted distinct values (``x``'s dtype), then the inverse and the
        counts where asked for, exactly as ``np.unique`` returns them.

    Examples
    --------
    >>> unique(np.array([[2, 2], [0, 7]])).tolist()
    [0, 2, 7]
    >>> unique(np.array([10**15, -1, 10**15]), return_counts=True)[1].tolist()
    [1, 2]
    """
    a = np.asarray(x)
    if a.dtype.kind not in "iu" or a.size == 0:
        return np.unique(a, return_inverse=return_inverse, return_counts=return_counts)
    flat = a.ravel()
    lo, hi = int(flat.min()), int(flat.max())
    span = hi - lo + 1
    if span <= max(min(_DENSE_MIN, _SMALL_FACTOR * flat.size), _DENSE_FACTOR * flat.size):
        if lo == 0:
            shifted = flat.astype(np.intp, copy=False)
        elif a.dtype == np.uint64:  # no wider type: subtract in it (the span is small)
            shifted = (flat - np.uint64(lo)).astype(np.intp)
        else:
            shifted = flat.astype(np.intp) - lo
        counts = np.bincount(shifted, minlength=span)
        present = np.flatnonzero(counts)
        values = (present + lo).astype(a.dtype, copy=False)
        out = [values]
        if return_inverse:
            rank = np.zeros(span, dtype=np.int64)
            rank[present] = np.arange(len(present), dtype=np.int64)
            out.append(rank[shifted].reshape(a.shape))
        if return_counts:
            out.append(counts[present].astype(np.int64, copy=False))
    else:
        order = np.argsort(flat) if return_inverse else None
        s = flat[order] if return_inverse else np.sort(flat)
        first = np.empty(len(s), dtype=bool)
        first[0] = True
        np.not_equal(s[1:], s[:-1], out=first[1:])
        values = s[first]
        out = [values]
        if return_inverse:
            inverse = np.empty(len(s), dtype=np.int64)
            inverse[order] = np.cumsum(first, dtype=np.int64) - 1
            out.append(inverse.reshape(a.shape))
        if return_counts:
            out.append(np.diff(np.r_[np.flatnonzero(first), len(s)]).astype(np.int64))
    return out[0] if len(out) == 1 else tuple(out)


def stable_argsort(x) -> np.ndarray:
    """``np.argsort(x, kind="stable")`` of a 1-D integer array, by one plain sort of codes.

    Where ``value * len(x) + position`` fits in int64, sorting those codes (a
    SIMD sort, several times faster than a stable argsort) gives the same
    order; otherwise ``np.argsort(kind="stable")`` itself.

    Examples
    --------
    >>> stable_argsort(np.array([2, 0, 2, 1, 0])).tolist()
    [1, 4, 3, 0, 2]
    """
    a = np.asarray(x)
    n = len(a)
    if a.dtype.kind not in "iu" or n == 0:
        return np.argsort(a, kind="stable")
    lo, hi = int(a.min()), int(a.max())
    if (hi - lo + 1) * n >= 2**62:
        return np.argsort(a, kind="stable")
    if a.dtype == np.uint64:  # no wider type: subtract in it (the span is small)
        codes = (a - np.uint64(lo)).astype(np.int64) * n
    else:
        codes = (a.astype(np.int64) - lo) * n
    codes += np.arange(n, dtype=np.int64)
    codes.sort()
    codes %= n
    return codes


def runs(sorted_x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(values, first index, length)`` of the runs of equal values of a sorted 1-D array.

    ``np.unique(x, return_index=True, return_counts=True)`` for a sorted ``x``,
    without sorting it again.

    Examples
    --------
    >>> [v.tolist() for v in runs(np.array([1, 1, 4, 6, 6, 6]))]
    [[1, 4, 6], [0, 2, 3], [2, 1, 3]]
    """
    a = np.asarray(sorted_x)
    if len(a) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return a.copy(), empty, empty.copy()
    first = np.empty(len(a), dtype=bool)
    first[0] = True
    np.not_equal(a[1:], a[:-1], out=first[1:])
    start = np.flatnonzero(first)
    return a[start], start.astype(np.int64), np.diff(np.r_[start, len(a)]).astype(np.int64)
