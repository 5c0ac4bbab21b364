"""Argument checks at the public entry points: states, seeds, solver parameters and settings.

Every check raises :class:`~factored_reco.exceptions.ParameterError` (a
``ValueError`` and a ``TypeError``) naming the argument, what was found and
what is allowed. Integral floats such as ``2.0`` are accepted where an
integer is expected; booleans, strings, ``None``, NaN and non-integral floats
are not.

Settings (:data:`FIELDS`) are declared once, with their range: the command
line's flags, the experiments' ``--set FIELD=VALUE`` and their config
dataclasses, and the Python functions that take them all check a value with
the same :class:`Bound`. Text is read strictly (:meth:`Bound.parse`): ASCII
digits, an optional sign, no ``_`` separators, no ``nan``/``inf``, so ``1_0``,
``٣`` and ``10.0`` are not the integer they resemble. This module imports only
the standard library (numpy when a function needs it), so the command line's
parser can use it and ``--help`` stays instant.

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
factored_reco.exceptions.ParameterError: gamma must be a number in (0, 1); got str '0.9'
"""

from __future__ import annotations

import math
import numbers
import re

from factored_reco.exceptions import ParameterError

__all__ = [
    "as_rng",
    "as_states",
    "check_open_unit",
    "check_positive_int",
    "check_positive_float",
    "check_seed",
    "MAX_ITER",
    "Bound",
    "FIELDS",
    "field",
    "settings_table",
]


def _found(value) -> str:
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{type(value).__name__} {text}"


def _is_number(value) -> bool:
    # numpy's bool_ is not a numbers.Real, so numpy need not be imported here
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_open_unit(name: str, value) -> float:
    """A finite number in ``(0, 1)`` (a recovery discount, :data:`DISCOUNT`), as a float."""
    return DISCOUNT.check(name, value)


def check_positive_float(name: str, value) -> float:
    """A finite number ``> 0`` (a tolerance), as a float."""
    if not _is_number(value) or not math.isfinite(float(value)) or not float(value) > 0.0:
        raise ParameterError(f"{name} must be a finite number > 0; got {_found(value)}")
    return float(value)


#: The most sweeps or iterations an iterative solver may be asked for.
MAX_ITER = 10**9


def check_positive_int(name: str, value, *, minimum: int = 1, maximum: int | None = None) -> int:
    """An integer ``>= minimum`` (and ``<= maximum``; integral floats such as ``2.0`` accepted)."""
    ok = _is_number(value)
    if ok and not isinstance(value, numbers.Integral):
        v = float(value)
        ok = math.isfinite(v) and v.is_integer()
    if not ok or int(value) < minimum or (maximum is not None and int(value) > maximum):
        allowed = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise ParameterError(f"{name} must be an integer {allowed}; got {_found(value)}")
    return int(value)


def as_states(model, states, *, single: bool = False, name: str | None = None):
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
    import numpy as np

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


def as_rng(seed, name: str = "seed"):
    """Turn a seed argument into a ``numpy.random.Generator``.

    A ``Generator`` is returned as it is (so that a caller's stream goes on);
    an integer ``>= 0`` (or a ``SeedSequence``, a bit generator) or ``None``
    seeds a new one (``numpy.random.default_rng``).

    Raises
    ------
    ParameterError
        Anything else: a negative integer, a float, a boolean, a string.

    Examples
    --------
    >>> int(as_rng(1).integers(10)) == int(as_rng(1).integers(10))
    True
    >>> as_rng(-1)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ParameterError: seed must be None, an integer >= 0 or a numpy.random.Generator; got int -1
    """
    import numpy as np

    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (np.random.SeedSequence, np.random.BitGenerator)):
        return np.random.default_rng(seed)
    return np.random.default_rng(check_seed(seed, name))


def check_seed(seed, name: str = "seed"):
    """``None`` or an integer ``>= 0`` (integral floats such as ``3.0`` accepted), as an int.

    Examples
    --------
    >>> check_seed(3.0), check_seed(None)
    (3, None)
    """
    if seed is None:
        return None
    ok = _is_number(seed)
    if ok and not isinstance(seed, numbers.Integral):
        v = float(seed)
        ok = math.isfinite(v) and v.is_integer()
    if not ok or int(seed) < 0:
        raise ParameterError(
            f"{name} must be None, an integer >= 0 or a numpy.random.Generator; got {_found(seed)}"
        )
    return int(seed)


# ------------------------------------------------------------ declared settings

_INT_TEXT = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT_TEXT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
#: Longest integer text converted (longer ones are out of every range; ``int`` refuses > 4300).
_MAX_DIGITS = 40


def _shown(text: str) -> str:
    return repr(text) if len(text) <= 40 else f"{text[:20]!r}... ({len(text)} characters)"


class Bound:
    """The kind and range of one setting, declared once (:data:`FIELDS`).

    Parameters
    ----------
    kind : {"int", "float"}
    low, high : number, optional
        The ends of the range (``None``: unbounded on that side).
    low_open, high_open : bool
        Whether an end is excluded (``0 < gamma < 1``).
    note : str
        What special values mean, for messages (``"0: the environment's limit"``).
    exclude : tuple
        Values inside the range that are not allowed (``n_jobs = 0``).

    Examples
    --------
    >>> b = Bound("int", 1, 10**6)
    >>> b.parse("25"), b.describe()
    (25, 'an integer in 1..1000000')
    >>> b.parse("1_0")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ParameterError: expected an integer in 1..1000000; got '1_0'
    >>> b.check("trials", 10**20)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ParameterError: trials must be an integer in 1..1000000; got int 100000000000000000000
    >>> b.parse("0")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ParameterError: expected an integer in 1..1000000; got 0
    >>> Bound("float", 0, 1, low_open=True, high_open=True).parse("1e-3")
    0.001
    """

    def __init__(
        self,
        kind: str,
        low=None,
        high=None,
        *,
        low_open: bool = False,
        high_open: bool = False,
        note: str = "",
        exclude: tuple = (),
    ):
        if kind not in ("int", "float"):
            raise ValueError(f"kind must be 'int' or 'float'; got {kind!r}")
        self.kind, self.low, self.high = kind, low, high
        self.low_open, self.high_open = low_open, high_open
        self.note, self.exclude = note, tuple(exclude)

    def __repr__(self) -> str:
        return f"Bound({self.kind!r}, {self.low!r}, {self.high!r})"

    def replace(self, **changes) -> Bound:
        """A copy with some parameters changed (``low=1`` for a flag that refuses 0)."""
        kw = {
            "low": self.low,
            "high": self.high,
            "low_open": self.low_open,
            "high_open": self.high_open,
            "note": self.note,
            "exclude": self.exclude,
        }
        kw.update(changes)
        return Bound(self.kind, **kw)

    def describe(self) -> str:
        """The allowed values in words: ``'an integer in 1..1000000'``, ``'a number in (0, 1)'``."""
        lo, hi = self.low, self.high
        if self.kind == "int":
            if lo is not None and hi is not None:
                text = f"an integer in {lo}..{hi}"
            elif lo is not None:
                text = f"an integer >= {lo}"
            else:
                text = "an integer" if hi is None else f"an integer <= {hi}"
            if self.exclude:
                text += " except " + ", ".join(str(x) for x in self.exclude)
        else:
            if lo is not None and hi is not None:
                left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
                text = f"a number in {left}{lo:g}, {hi:g}{right}"
            elif lo is not None:
                text = f"a finite number {'>' if self.low_open else '>='} {lo:g}"
            elif hi is not None:
                text = f"a finite number {'<' if self.high_open else '<='} {hi:g}"
            else:
                text = "a finite number"
        return f"{text} ({self.note})" if self.note else text

    def _inside(self, v) -> bool:
        lo, hi = self.low, self.high
        if lo is not None and (v < lo or (self.low_open and v == lo)):
            return False
        if hi is not None and (v > hi or (self.high_open and v == hi)):
            return False
        return v not in self.exclude

    def check(self, name: str, value):
        """``value`` (a Python or numpy number) as an int or float within the range.

        Raises
        ------
        ParameterError
            ``name must be <describe()>; got <type> <value>``.
        """
        ok = _is_number(value)
        if ok:
            v = float(value)
            if self.kind == "int" and not isinstance(value, numbers.Integral):
                ok = math.isfinite(v) and v.is_integer()
            ok = ok and math.isfinite(v)
        if ok:
            out = int(value) if self.kind == "int" else float(value)
            ok = self._inside(out)
        if not ok:
            raise ParameterError(f"{name} must be {self.describe()}; got {_found(value)}")
        return out

    def parse(self, text: str):
        """The value of command-line text, read strictly, within the range.

        Raises
        ------
        ParameterError
            ``expected <describe()>; got <text>``.
        """
        raw = text if isinstance(text, str) else str(text)
        grammar = _INT_TEXT if self.kind == "int" else _FLOAT_TEXT
        if not grammar.fullmatch(raw):
            raise ParameterError(f"expected {self.describe()}; got {_shown(raw)}")
        value = None
        if self.kind == "float":
            value = float(raw)
        elif len(raw.lstrip("+-").lstrip("0")) <= _MAX_DIGITS:  # beyond: out of every range
            value = int(raw)
        if value is None or not math.isfinite(value) or not self._inside(value):
            # a number out of range, shown as typed (unquoted)
            shown = raw if len(raw) <= 40 else f"{raw[:20]}... ({len(raw)} digits)"
            raise ParameterError(f"expected {self.describe()}; got {shown}")
        return value

    def parse_list(self, text: str, example: str = "1,5,10") -> tuple:
        """Comma-separated values, each read by :meth:`parse` (empty items skipped)."""
        items = [x.strip() for x in str(text).split(",") if x.strip()]
        try:
            if not items:
                raise ParameterError("")
            return tuple(self.parse(x) for x in items)
        except ParameterError:
            raise ParameterError(
                f"expected comma-separated values, each {self.describe()}, such as {example}; "
                f"got {_shown(str(text))}"
            ) from None


#: A recovery discount ``gamma_O``: in ``(0, 1)`` (at 0 nothing outside the data is recoverable).
DISCOUNT = Bound("float", 0, 1, low_open=True, high_open=True)
#: A planning discount (value iteration, the optimal expert, Factored Batch RL): in ``[0, 1)``.
PLANNING_DISCOUNT = Bound("float", 0, 1, high_open=True)
_DISCOUNT = DISCOUNT
_SHARE = Bound("float", 0, 1)
_SEED = Bound("int", 0, 2**32 - 1)
_COUNT = Bound("int", 1, 10**7)

#: Every numeric setting, by name: the same bound for the command line's flag, the
#: experiments' ``--set`` field and config field, and the Python argument of that name.
FIELDS: dict[str, Bound] = {
    "trajectories": _COUNT,
    "trials": Bound("int", 1, 10**6),
    "episodes": _COUNT,
    "trials_per_task": Bound("int", 1, 10**6),
    "max_steps": Bound("int", 0, 10**7, note="0: the environment's limit"),
    "sim_max_steps": Bound("int", 1, 10**6),
    "peer_steps": Bound("int", 0, 10**9, note="0: the defaults"),
    "ppo_timesteps": Bound("int", 1, 10**10),
    "hidden": Bound("int", 1, 10**5),
    "imitation_epochs": _COUNT,
    "transition_epochs": _COUNT,
    "figure_trajectories": _COUNT,
    "seed": _SEED,
    "data_seed": _SEED,
    "n_jobs": Bound("int", -1, 4096, exclude=(0,), note="-1: all cores"),
    "min_count": Bound("int", 1, 10**9),
    "width": Bound("int", 1, 10**4),
    "height": Bound("int", 1, 10**4),
    "locations": Bound("int", 1, 10**4),
    "destinations": Bound("int", 1, 10**4),
    "gamma": _DISCOUNT,
    "gamma_o": _DISCOUNT,
    "fbrl_gamma": PLANNING_DISCOUNT,
    "epsilon": _SHARE,
    "wall_density": _SHARE,
    "slip": _SHARE,
    "alpha": Bound("float", 1e-12, 0.5),
    "min_coverage": Bound("float", 0, 1, low_open=True),
    "quantile_d": _DISCOUNT,
    "quantile_mu": _DISCOUNT,
    "zeta_d": Bound("float", 0, None, low_open=True),
    "zeta_mu": Bound("float", 0, None, low_open=True),
    "timeout_reward": Bound("float"),
}


def field(name: str, value, *, where: str | None = None):
    """Check ``value`` against the declared :data:`FIELDS` bound of ``name``.

    ``where`` names the argument in the message (default ``name``).

    Examples
    --------
    >>> field("trials", 3.0), field("gamma", 0.9)
    (3, 0.9)
    """
    return FIELDS[name].check(where or name, value)


def settings_table() -> str:
    """The rows of docs/robustness.md's table of settings: each setting and what it allows.

    Examples
    --------
    >>> settings_table().splitlines()[0]
    '| `trajectories` | an integer in 1..10000000 |'
    """
    return "\n".join(f"| `{name}` | {bound.describe()} |" for name, bound in FIELDS.items())
