"""Argument checks at the public entry points: states, seeds and solver parameters.

Every check raises :class:`~factored_reco.exceptions.ParameterError` (a
``ValueError`` and a ``TypeError``) naming the argument, what was found and
what is allowed. Integral floats such as ``2.0`` are accepted where an
integer is expected; booleans, strings, ``None``, NaN and non-integral floats
are not.

Examples
--------
>>> from factored_reco import load_model
>>> model = load_model("taxi")
>>> as_states(model, [0, 1, 4.0, 2], single=True)
array([[0, 1, 4, 2]])
>>> as_states(model, [0, 5, 0, 0], single=True)
Traceback (most recent call last):
...
factored_reco.exceptions.ParameterError: state[1] (x) = 5 is outside the domain 0..4
>>> check_open_unit("gamma", "0.9")
Traceback (most recent call last):
...
factored_reco.exceptions.ParameterError: gamma must be a number with 0 < gamma < 1; got str '0.9'
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from factored_reco.exceptions import ParameterError

__all__ = [
    "as_rng",
    "as_states",
    "check_open_unit",
    "check_positive_int",
    "check_positive_float",
]


def _found(value) -> str:
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{type(value).__name__} {text}"


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_open_unit(name: str, value) -> float:
    """A finite number in ``(0, 1)`` (a discount), as a float."""
    if not _is_number(value) or not math.isfinite(float(value)) or not 0.0 < float(value) < 1.0:
        raise ParameterError(f"{name} must be a number with 0 < {name} < 1; got {_found(value)}")
    return float(value)


def check_positive_float(name: str, value) -> float:
    """A finite number ``> 0`` (a tolerance), as a float."""
    if not _is_number(value) or not math.isfinite(float(value)) or not float(value) > 0.0:
        raise ParameterError(f"{name} must be a finite number > 0; got {_found(value)}")
    return float(value)


def check_positive_int(name: str, value, *, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (integral floats such as ``2.0`` accepted), as an int."""
    ok = _is_number(value)
    if ok and not isinstance(value, numbers.Integral):
        v = float(value)
        ok = math.isfinite(v) and v.is_integer()
    if not ok or int(value) < minimum:
        raise ParameterError(f"{name} must be an integer >= {minimum}; got {_found(value)}")
    return int(value)


def as_states(model, states, *, single: bool = False, name: str | None = None) -> np.ndarray:
    """Validate states of ``model`` and return them as an ``(n, k)`` array.

    Parameters
    ----------
    model : FactoredModel
    states : array_like
        ``(n, k)`` (or one state of shape ``(k,)``): value indices of a
        tabular model (integers, or integral floats), values of a continuous one.
    single : bool
        Exactly one state is expected (``act``, ``explain``, ``format_state``).
    name : str, optional
        The argument's name in messages (default ``state`` or ``states``).

    Returns
    -------
    ndarray of shape (n, k)
        int64 for a tabular model, float64 otherwise.

    Raises
    ------
    ParameterError
        ``None``, a non-numeric or ragged array, booleans, the wrong number of
        values, NaN, non-integral or out-of-domain values.
    """
    name = name or ("state" if single else "states")
    k = model.n_variables
    names = ", ".join(model.variable_names)
    if states is None or isinstance(states, (str, bytes, dict, set)):
        raise ParameterError(
            f"{name} must be {'a sequence of' if single else 'an (n, k) array of'} {k} values "
            f"({names}); got {_found(states)}"
        )
    try:
        arr = np.asarray(states)
    except (ValueError, TypeError) as exc:
        raise ParameterError(f"{name} is not a rectangular numeric array ({exc})") from None
    if arr.dtype.kind == "b" or arr.dtype.kind not in "iuf":
        raise ParameterError(
            f"{name} must hold numbers ({'value indices' if model.is_discrete else 'values'} of "
            f"{names}); got dtype {arr.dtype}"
        )
    if single:
        if arr.ndim == 2 and arr.shape[0] == 1:
            arr = arr[0]
        if arr.ndim != 1 or arr.shape[0] != k:
            raise ParameterError(f"{name} must have {k} values ({names}); got shape {arr.shape}")
        arr = arr[None, :]
        label = lambda r, c: f"{name}[{c}]"  # noqa: E731
    else:
        if arr.ndim == 1 and arr.shape[0] == k:
            arr = arr[None, :]
        if arr.ndim == 2 and arr.shape[0] == 0 and arr.shape[1] in (0, k):
            arr = arr.reshape(0, k)
        if arr.ndim != 2 or arr.shape[1] != k:
            raise ParameterError(
                f"{name} must have shape (n, {k}) for the variables {names}; got shape {arr.shape}"
            )
        label = lambda r, c: f"{name}[{r}, {c}]"  # noqa: E731
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr)
        if bad.any():
            r, c = map(int, np.argwhere(bad)[0])
            raise ParameterError(
                f"{label(r, c)} ({model.variables[c].name}) is {arr[r, c]}; values must be finite"
            )
    if not model.is_discrete:
        return np.ascontiguousarray(arr, dtype=np.float64)
    if arr.dtype.kind == "f":
        frac = arr != np.round(arr)
        if frac.any():
            r, c = map(int, np.argwhere(frac)[0])
            raise ParameterError(
                f"{label(r, c)} ({model.variables[c].name}) = {arr[r, c]} is not a value index "
                "(an integer)"
            )
    sizes = model.sizes
    bad = (arr < 0) | (arr >= sizes)  # on the original dtype: no wrap of big unsigned values
    if bad.any():
        r, c = map(int, np.argwhere(bad)[0])
        v = arr[r, c]
        v = int(v) if arr.dtype.kind == "f" else v
        raise ParameterError(
            f"{label(r, c)} ({model.variables[c].name}) = {v} is outside the domain 0..{sizes[c] - 1}"
        )
    return np.ascontiguousarray(arr, dtype=np.int64)


def as_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """Turn a seed argument into a ``numpy.random.Generator``.

    A ``Generator`` is returned as it is (so that a caller's stream goes on);
    an int or ``None`` seeds a new one (``numpy.random.default_rng``).

    Examples
    --------
    >>> int(as_rng(1).integers(10)) == int(as_rng(1).integers(10))
    True
    """
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)
