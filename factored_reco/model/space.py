"""Vectorized indexing of factored state spaces.

States are integer vectors of value indices; :class:`FactoredSpace` maps them
to flat ids (mixed radix, the first variable most significant) and back. An
:class:`AbstractionIndex` splits a state into its abstract part
``s_bar = mu(s)`` and its *context* (the non-abstracted variables), so that a
ground state is the pair ``(s_bar, context)``. Recovery solvers store values
as a matrix ``V[s_bar, context]``: one column per assignment of the
non-abstracted variables.

Examples
--------
>>> import numpy as np
>>> space = FactoredSpace([5, 5, 5, 4])
>>> space.encode([[1, 2, 3, 0], [4, 4, 4, 3]])
array([152, 499])
>>> space.decode(np.array([152]))
array([[1, 2, 3, 0]])
>>> space.encode([[5, 0, 0, 0]])          # out of range: refused, never aliased
Traceback (most recent call last):
...
factored_reco.exceptions.ParameterError: states[0, 0] = 5 is outside the domain 0..4
>>> ab = AbstractionIndex(space, [0, 1])          # keep y and x
>>> ab.n_abstract, ab.n_context
(25, 20)
>>> ab.split([[1, 2, 3, 0]])
(array([7]), array([12]))
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from factored_reco.exceptions import ParameterError

__all__ = ["FactoredSpace", "AbstractionIndex", "radix_multipliers", "column_ids"]


def radix_multipliers(sizes: Sequence[int]) -> np.ndarray:
    """Place values of a mixed-radix number with the first digit most significant.

    Examples
    --------
    >>> radix_multipliers([5, 5, 5, 4])
    array([100,  20,   4,   1])
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    mult = np.ones(len(sizes), dtype=np.int64)
    if len(sizes) > 1:
        mult[:-1] = np.cumprod(sizes[::-1])[::-1][1:]
    return mult


def column_ids(states, columns, sizes) -> np.ndarray:
    """Mixed-radix ids of some columns of value vectors, the first column given most significant.

    The id of the values ``states[:, columns]`` in the space of those
    variables (domain sizes ``sizes[columns]``): what
    :meth:`FactoredSpace.encode` gives for every column, for a subset such as
    the parents of a DBN node. ``0`` for every state when ``columns`` is empty.

    Examples
    --------
    >>> column_ids([[1, 2, 3, 0], [4, 4, 4, 3]], [2, 0], [5, 5, 5, 4])     # 5 * s[2] + s[0]
    array([16, 24])
    >>> column_ids([[1, 2, 3, 0]], [], [5, 5, 5, 4])
    array([0])
    """
    columns = np.asarray(columns, dtype=np.int64)
    return _weighted_columns(states, columns, radix_multipliers(np.asarray(sizes)[columns]))


def _weighted_columns(states, columns, multipliers) -> np.ndarray:
    """``sum_j states[..., columns[j]] * multipliers[j]`` in int64.

    A column-by-column sum: numpy's integer matmul has no BLAS kernel and is
    several times slower on millions of rows.
    """
    states = np.asarray(states)
    columns = np.asarray(columns, dtype=np.int64)
    if states.ndim == 2 and len(states) <= 64:  # a few states (act): one small product
        mult = np.asarray(multipliers, dtype=np.int64)[: len(columns)]
        return states[:, columns].astype(np.int64, copy=False) @ mult
    out = np.zeros(states.shape[:-1], dtype=np.int64)
    for c, m in zip(np.asarray(columns).tolist(), np.asarray(multipliers).tolist()):
        col = states[..., c]
        out += np.multiply(col, m, dtype=np.int64) if m != 1 else col
    return out


def _as_sizes(sizes) -> np.ndarray:
    """Domain sizes as int64: integers >= 1 (integral floats accepted), a 1-D sequence."""
    if isinstance(sizes, np.ndarray) and sizes.dtype == np.int64 and sizes.ndim == 1:
        if sizes.size == 0 or sizes.min() >= 1:  # already checked sizes (the common case)
            return sizes.copy()
    try:
        arr = np.asarray(sizes)
    except (ValueError, TypeError):
        arr = None
    ok = arr is not None and arr.ndim == 1 and (arr.dtype.kind in "iu" or arr.dtype.kind == "f")
    if ok and not isinstance(sizes, np.ndarray):
        ok = not any(isinstance(v, (bool, np.bool_)) for v in sizes)  # True is not a size
    if ok and arr.dtype.kind == "f":
        ok = bool(np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)))
    if ok and arr.dtype.kind == "u":
        ok = bool(np.all(arr <= np.iinfo(np.int64).max))
    if ok:
        ok = bool(np.all(arr >= 1)) and (arr.dtype.kind != "f" or bool(np.all(arr < 2**62)))
    if not ok:
        found = repr(sizes)
        found = found if len(found) <= 80 else found[:77] + "..."
        raise ParameterError(f"sizes must be a 1-D sequence of integers >= 1; got {found}")
    return arr.astype(np.int64)


def _integral(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` of integers or integral floats; refuses booleans, other dtypes, NaN, fractions."""
    if arr.dtype.kind == "b" or arr.dtype.kind not in "iuf":
        raise ParameterError(f"{name} must hold integers; got dtype {arr.dtype}")
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr) | (arr != np.round(arr))
        if bad.any():
            i = tuple(int(x) for x in np.argwhere(bad)[0])
            raise ParameterError(f"{name}[{', '.join(map(str, i))}] = {arr[i]} is not an integer")
    return arr


def _check_values(states, sizes: np.ndarray) -> np.ndarray:
    """``states`` as value indices of ``sizes``: shape ``(n, k)`` or ``(k,)``, in their domains."""
    k = len(sizes)
    try:
        arr = np.asarray(states)
    except (ValueError, TypeError) as exc:
        raise ParameterError(f"states is not a rectangular array ({exc})") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != k:
        raise ParameterError(f"states must have shape (n, {k}) or ({k},); got shape {arr.shape}")
    arr = _integral(arr, "states")
    bad = (arr < 0) | (arr >= sizes)  # on the original dtype: no wrap of big unsigned values
    if bad.any():
        i = tuple(int(x) for x in np.argwhere(bad)[0])
        c = i[-1]
        v = arr[i].item()
        raise ParameterError(
            f"states[{', '.join(map(str, i))}] = {int(v)} is outside the domain 0..{sizes[c] - 1}"
        )
    return arr.astype(np.int64, copy=False)


def _check_ids(ids, n: int) -> np.ndarray:
    """``ids`` as flat ids of a space of ``n`` states (``0..n-1``)."""
    try:
        arr = np.asarray(ids)
    except (ValueError, TypeError) as exc:
        raise ParameterError(f"ids is not a rectangular array ({exc})") from None
    arr = _integral(arr, "ids")
    bad = (arr < 0) | (arr >= n)
    if bad.any():
        i = tuple(int(x) for x in np.argwhere(bad)[0])
        where = f"[{', '.join(map(str, i))}]" if i else ""
        raise ParameterError(f"ids{where} = {int(arr[i])} is outside 0..{n - 1}")
    return arr.astype(np.int64, copy=False)


class FactoredSpace:
    """The product of finite domains, with vectorized encode/decode.

    Parameters
    ----------
    sizes : sequence of int
        Domain size of each variable, in state-vector order.
    """

    def __init__(self, sizes: Sequence[int]):
        self.sizes = _as_sizes(sizes)
        self.multipliers = radix_multipliers(self.sizes)
        self.n = int(np.prod(self.sizes, dtype=object))
        if self.n >= 2**62:
            raise ParameterError(
                f"the state space has {self.n} states; at most 2**62 can be indexed"
            )

    @property
    def k(self) -> int:
        """Number of variables."""
        return len(self.sizes)

    def encode(self, states, *, check_input: bool = True) -> np.ndarray:
        """Flat ids of an ``(n, k)`` array of value indices (or one state of shape ``(k,)``).

        Parameters
        ----------
        states : array_like
        check_input : bool
            Check the shape and that every value lies in its domain (a value
            out of range would alias another state's id). ``False`` skips it
            for states already checked (by a data set or
            :func:`~factored_reco._validation.as_states`), as scikit-learn's
            ``predict(check_input=False)``.

        Raises
        ------
        ParameterError
            A value outside its domain, a non-integral value, or the wrong shape.
        """
        if check_input:
            states = _check_values(states, self.sizes)
        return _weighted_columns(states, np.arange(self.k), self.multipliers)

    def decode(self, ids, *, check_input: bool = True) -> np.ndarray:
        """Value indices (``(n, k)`` int64) of flat ids.

        Raises
        ------
        ParameterError
            With ``check_input``, an id outside ``0..n-1`` or not an integer.
        """
        if check_input:
            ids = _check_ids(ids, self.n)
        ids = np.asarray(ids, dtype=np.int64)
        return (ids[..., None] // self.multipliers) % self.sizes

    def all_states(self) -> np.ndarray:
        """Every state, in id order, as an ``(n, k)`` array."""
        return self.decode(np.arange(self.n, dtype=np.int64), check_input=False)

    def __repr__(self) -> str:
        return f"FactoredSpace(sizes={self.sizes.tolist()})"


class AbstractionIndex:
    """Split ground states into (abstract id, context id) for one abstraction.

    Parameters
    ----------
    space : FactoredSpace
        The ground space.
    keep : sequence of int
        Indices of the abstracted variables (those ``mu`` keeps), in any order;
        they are stored sorted.

    Attributes
    ----------
    keep, rest : ndarray of int
        Indices of the kept and the other variables.
    abstract_space, context_space : FactoredSpace
        The spaces of ``s_bar`` and of the context.
    """

    def __init__(self, space: FactoredSpace, keep: Sequence[int]):
        self.space = space
        self.keep = np.array(sorted(set(int(i) for i in keep)), dtype=np.int64)
        if len(self.keep) == 0 or self.keep[0] < 0 or self.keep[-1] >= space.k:
            raise ParameterError(f"keep must name variables 0..{space.k - 1}; got {list(keep)}")
        self.rest = np.array(
            [i for i in range(space.k) if i not in set(self.keep.tolist())], dtype=np.int64
        )
        self.abstract_space = FactoredSpace(space.sizes[self.keep])
        self.context_space = (
            FactoredSpace(space.sizes[self.rest]) if len(self.rest) else FactoredSpace([1])
        )
        # ground id = abstract part + context part, each a dot product with the
        # ground multipliers restricted to its variables
        self._abs_ground_mult = space.multipliers[self.keep]
        self._ctx_ground_mult = space.multipliers[self.rest]

    @property
    def n_abstract(self) -> int:
        """``|S_bar|``."""
        return self.abstract_space.n

    @property
    def n_context(self) -> int:
        """Number of assignments of the non-abstracted variables."""
        return self.context_space.n

    def abstract_ids(self, states) -> np.ndarray:
        """Abstract ids ``mu(s)`` of ground states given as value vectors."""
        return _weighted_columns(states, self.keep, self.abstract_space.multipliers)

    def context_ids(self, states) -> np.ndarray:
        """Context ids of ground states given as value vectors."""
        return _weighted_columns(states, self.rest, self.context_space.multipliers)

    def split(self, states) -> tuple[np.ndarray, np.ndarray]:
        """``(abstract_ids, context_ids)`` of ground states."""
        return self.abstract_ids(states), self.context_ids(states)

    def split_ids(self, ground_ids) -> tuple[np.ndarray, np.ndarray]:
        """``(abstract_ids, context_ids)`` of flat ground ids (no decode to vectors)."""
        ground_ids = np.asarray(ground_ids, dtype=np.int64)
        a = np.zeros(ground_ids.shape, dtype=np.int64)
        c = np.zeros(ground_ids.shape, dtype=np.int64)
        for j, i in enumerate(self.keep):
            a += (
                (ground_ids // self.space.multipliers[i]) % self.space.sizes[i]
            ) * self.abstract_space.multipliers[j]
        for j, i in enumerate(self.rest):
            c += (
                (ground_ids // self.space.multipliers[i]) % self.space.sizes[i]
            ) * self.context_space.multipliers[j]
        return a, c

    def ground_ids(self, abstract_ids, context_ids) -> np.ndarray:
        """Flat ground ids of ``(abstract id, context id)`` pairs (broadcasting)."""
        abs_vals = self.abstract_space.decode(abstract_ids, check_input=False)
        out = abs_vals @ self._abs_ground_mult
        if len(self.rest):
            out = (
                out
                + self.context_space.decode(context_ids, check_input=False) @ self._ctx_ground_mult
            )
        return out

    def ground_id_matrix(self) -> np.ndarray:
        """``G[s_bar, c]`` = ground id of the pair, an ``(n_abstract, n_context)`` array (read-only, made once)."""
        found = self.__dict__.get("_ground_ids")
        if found is None:
            found = self.__dict__["_ground_ids"] = self._ground_id_matrix()
            found.flags.writeable = False
        return found

    def _ground_id_matrix(self) -> np.ndarray:
        a = (
            self.abstract_space.decode(np.arange(self.n_abstract), check_input=False)
            @ self._abs_ground_mult
        )
        if len(self.rest) == 0:
            return a[:, None]
        c = (
            self.context_space.decode(np.arange(self.n_context), check_input=False)
            @ self._ctx_ground_mult
        )
        return a[:, None] + c[None, :]

    def __repr__(self) -> str:
        return f"AbstractionIndex(keep={self.keep.tolist()}, n_abstract={self.n_abstract}, n_context={self.n_context})"
