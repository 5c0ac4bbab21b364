"""The checks of a data set's arrays: shapes, dtypes, domains, finiteness, and row selections.

:class:`ArrayChecker` validates each array of a
:class:`~factored_reco.data.dataset.Dataset` against its model and names the
array, row and column of the first bad entry (``states[1, 1] (x) = 7 is
outside the domain 0..4``); :func:`selection` checks a mask or index array
for :meth:`~factored_reco.data.dataset.Dataset.select`.

Examples
--------
>>> from factored_reco import load_model
>>> ArrayChecker(load_model("taxi"), "d.npz").states("states", [[0, 5, 0, 0]])
Traceback (most recent call last):
...
factored_reco.exceptions.DatasetError: d.npz: states[0, 1] (x) = 5 is outside the domain 0..4
"""

from __future__ import annotations

import numpy as np

from factored_reco.exceptions import DatasetError, ParameterError
from factored_reco.model.factored_model import FactoredModel

__all__ = ["ArrayChecker", "selection", "bound_tolerance", "snap_to_bounds"]


def bound_tolerance(model: FactoredModel) -> np.ndarray:
    """How far beyond a bound a continuous value still counts as the bound, per variable.

    Observations recorded from gymnasium's float32 spaces come back as
    ``float32(bound)`` (``-1.2`` as ``-1.2000000476837158``). A value within
    ``max(1e-6 * (high - low), two float32 steps at the bound)`` beyond a
    bound is that bound (:func:`snap_to_bounds`); one farther out is refused.
    The one rule of data sets (:class:`~factored_reco.data.dataset.Dataset`)
    and of ``collect`` (continuous models). 0 for discrete variables.

    Examples
    --------
    >>> from factored_reco import load_model
    >>> tol = bound_tolerance(load_model("mountain_car"))
    >>> bool(tol[0] > abs(float(np.float32(-1.2)) + 1.2))
    True
    """
    lows, highs = model.lows.astype(np.float64), model.highs.astype(np.float64)
    ulp = np.maximum(
        np.abs(np.spacing(lows.astype(np.float32))), np.abs(np.spacing(highs.astype(np.float32)))
    ).astype(np.float64)
    tol = np.maximum(1e-6 * (highs - lows), 2.0 * ulp)
    discrete = np.array([v.is_discrete for v in model.variables], dtype=bool)
    return np.where(discrete, 0.0, tol)


def snap_to_bounds(model: FactoredModel, values) -> tuple[np.ndarray, np.ndarray]:
    """Values of continuous variables within :func:`bound_tolerance` beyond a bound, set to it.

    Returns the values (a new array when any is snapped) and the mask of
    snapped entries; values farther out are left for the caller to refuse.

    Examples
    --------
    >>> from factored_reco import load_model
    >>> x, snapped = snap_to_bounds(load_model("mountain_car"), [[float(np.float32(-1.2)), 0.0]])
    >>> x.tolist(), snapped.tolist()
    ([[-1.2, 0.0]], [[True, False]])
    """
    x = np.asarray(values, dtype=np.float64)
    lows, highs = model.lows, model.highs
    tol = bound_tolerance(model)
    below = (x < lows) & (x >= lows - tol) & (tol > 0)
    above = (x > highs) & (x <= highs + tol) & (tol > 0)
    snapped = below | above
    if snapped.any():
        x = np.where(below, lows, np.where(above, highs, x))
    return x, snapped


class ArrayChecker:
    """Checks the arrays of one data set of ``model`` read from ``source``."""

    def __init__(self, model: FactoredModel, source: str):
        self.model = model
        self.source = source

    def _fail(self, msg: str) -> DatasetError:
        return DatasetError(f"{self.source}: {msg}")

    def as_array(self, name: str, value) -> np.ndarray:
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise self._fail(f"{name} is not a rectangular numeric array ({exc})") from None
        if arr.dtype == object:
            raise self._fail(f"{name} has dtype object; give a numeric array (int or float)")
        return arr

    def states(self, name: str, value, T: int | None = None) -> np.ndarray:
        arr = self.as_array(name, value)
        k = self.model.n_variables
        if arr.ndim == 2 and arr.shape[0] == 0 and arr.shape[1] in (0, k):
            arr = arr.reshape(0, k)
        if arr.ndim != 2 or arr.shape[1] != k:
            raise self._fail(
                f"{name} must have shape (T, {k}) for the variables {', '.join(self.model.variable_names)}; "
                f"got shape {arr.shape}"
                + (
                    f" (a data set of another model? read it with the model file it was collected "
                    f"for, not {self.model.name!r})"
                    if arr.ndim == 2 and arr.shape[0]
                    else ""
                )
            )
        if T is not None and arr.shape[0] != T:
            raise self._fail(
                f"{name} has {arr.shape[0]} rows but states has {T}; every array needs one row per transition"
            )
        if arr.dtype.kind == "b" or arr.dtype.kind not in "iuf":
            raise self._fail(
                f"{name} has dtype {arr.dtype}; expected integers (value indices) or floats (continuous values)"
            )
        if self.model.is_discrete:
            if arr.dtype.kind == "f":
                raise self._fail(
                    f"{name} has dtype {arr.dtype} but every variable of model {self.model.name!r} is discrete; "
                    "give value indices as integers (e.g. states.astype(int))"
                )
            # the domain check runs on the original dtype: a uint64 above 2**63 must not
            # wrap to a negative number (in the check or in the message)
            sizes = self.model.sizes
            bad = (arr < 0) | (arr >= sizes)
            if bad.any():
                r, c = map(int, np.argwhere(bad)[0])
                raise self._fail(
                    f"{name}[{r}, {c}] ({self.model.variables[c].name}) = {arr[r, c]} is outside the domain 0..{sizes[c] - 1}"
                )
            return np.ascontiguousarray(arr.astype(np.int64, copy=False))
        arr = arr.astype(np.float64, copy=False)
        finite = np.isfinite(arr)
        if not finite.all():
            r, c = map(int, np.argwhere(~finite)[0])
            raise self._fail(
                f"{name}[{r}, {c}] ({self.model.variables[c].name}) is {arr[r, c]}; values must be finite"
            )
        lows, highs = self.model.lows, self.model.highs
        tol = bound_tolerance(self.model)
        for c, var in enumerate(self.model.variables):
            col = arr[:, c]
            if var.is_discrete:
                bad = (col != np.round(col)) | (col < 0) | (col > var.size - 1)
                what = f"a value index 0..{var.size - 1}"
            else:
                bad = (col < lows[c] - tol[c]) | (col > highs[c] + tol[c])
                what = (
                    f"within [{var.low}, {var.high}] (or within {tol[c]:.3g}, the float32 "
                    f"tolerance, of a bound); widen the bounds in {self.model.source}"
                )
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise self._fail(f"{name}[{r}, {c}] ({var.name}) = {col[r].item()!r} is not {what}")
        return np.ascontiguousarray(snap_to_bounds(self.model, arr)[0])

    def vector(self, name: str, value, T: int) -> np.ndarray:
        arr = self.as_array(name, value)
        if arr.ndim != 1 or arr.shape[0] != T:
            raise self._fail(
                f"{name} must have shape ({T},), one entry per transition; got shape {arr.shape}"
            )
        return arr

    def int_vector(self, name: str, value, T: int) -> np.ndarray:
        arr = self.vector(name, value, T)
        if arr.dtype.kind not in "iu" and not (arr.dtype.kind == "f" and T == 0):
            raise self._fail(f"{name} has dtype {arr.dtype}; expected integers")
        if arr.dtype.kind == "u" and arr.dtype.itemsize >= 8 and T:
            big = np.flatnonzero(arr > np.iinfo(np.int64).max)
            if len(big):
                r = int(big[0])
                raise self._fail(
                    f"{name}[{r}] = {arr[r]} does not fit a 64-bit signed integer "
                    f"(at most {np.iinfo(np.int64).max})"
                )
        return np.ascontiguousarray(arr.astype(np.int64))

    def float_vector(self, name: str, value, T: int) -> np.ndarray:
        arr = self.vector(name, value, T)
        if arr.dtype.kind not in "iuf" or arr.dtype.kind == "b":
            raise self._fail(f"{name} has dtype {arr.dtype}; expected floats")
        arr = arr.astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(arr))
        if len(bad):
            raise self._fail(f"{name}[{int(bad[0])}] is {arr[bad[0]]}; rewards must be finite")
        return arr

    def bool_vector(self, name: str, value, T: int) -> np.ndarray:
        arr = self.vector(name, value, T)
        if arr.dtype.kind == "b":
            return arr.copy()
        if arr.dtype.kind in "iu":
            bad = np.flatnonzero((arr != 0) & (arr != 1))
            if len(bad) == 0:
                return arr.astype(bool)
            r = int(bad[0])
            raise self._fail(
                f"{name}[{r}] = {arr[r]} is not a boolean (allowed: true/false or 0/1)"
            )
        raise self._fail(f"{name} has dtype {arr.dtype}; expected booleans (or 0/1 integers)")


def selection(mask_or_index, n: int) -> np.ndarray:
    """A checked boolean mask of ``n`` entries or int64 indices into ``n`` rows."""
    name = "mask_or_index"
    if isinstance(mask_or_index, (str, bytes, dict, set)) or mask_or_index is None:
        raise ParameterError(
            f"{name} must be a boolean mask or integer indices; got {type(mask_or_index).__name__}"
        )
    try:
        idx = np.asarray(mask_or_index)
    except (ValueError, TypeError) as exc:
        raise ParameterError(f"{name} is not a rectangular array ({exc})") from None
    if idx.ndim != 1:
        raise ParameterError(f"{name} must be 1-D; got shape {idx.shape}")
    if idx.dtype.kind == "b":
        if len(idx) != n:
            raise ParameterError(
                f"{name}: a boolean mask needs one entry per transition ({n}); got {len(idx)}"
            )
        return idx
    if len(idx) == 0:
        return idx.astype(np.int64)
    if idx.dtype.kind not in "iu":
        raise ParameterError(
            f"{name} must be a boolean mask or integer indices; got dtype {idx.dtype}"
        )
    bad = np.flatnonzero((idx < -n) | (idx >= n))
    if len(bad):
        raise ParameterError(
            f"{name}[{int(bad[0])}] = {idx[bad[0]]} is not a transition index ({-n}..{n - 1})"
            if n
            else f"{name}: the data set has no transitions to index"
        )
    return idx.astype(np.int64)
