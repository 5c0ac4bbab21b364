"""A user's expert at the toolkit's boundary: loaded one way, every answer checked.

The expert that demonstrates a task (and, in an experiment, answers the
agents' requests) is often the user's own code: a scripted policy, a trained
agent, a lookup table of logged play. :func:`load_expert` imports the one
named ``package.module:attribute`` on the command line (``--expert``; the
user's explicit choice, never a model file's), and :class:`CheckedExpert`
wraps whatever the user hands over, in Python or on the command line, so that
collection, the tabular and the continuous experiment all ask it the same
way. Accepted forms, in this order of preference:

- an object with ``act_batch(states) -> actions`` (one call per batch);
- an object with ``act(state) -> action``;
- a callable ``state -> action`` (a function, or an instance with ``__call__``);
- a class: instantiated without arguments, then one of the above.

A state is the model's state vector: value indices of a tabular model (an
``int64`` array), values of a continuous one (``float64``). An answer is one
action per state, an index ``0 .. n_actions - 1`` or an action name. Anything
else is refused with one line naming the expert, the state and what came
back: ``None``, NaN, inf, ``1.7``, a bool, a pair, an array where one action
was due, a batch of the wrong length (an empty one included), a 2-D array,
an unknown name, an index out of range, :data:`~factored_reco.base.REQUEST`.
An expert that raises (when imported, constructed or asked) is an
:class:`~factored_reco.exceptions.ExpertError` naming the expert, the state
and the exception, with the user's exception chained (``--debug`` prints its
traceback).

Examples
--------
>>> from factored_reco import load_model
>>> model = load_model("hazard_grid")
>>> expert = CheckedExpert(lambda s: "down" if s[0] < 4 else "right", model, name="walker")
>>> expert.act_batch([[0, 0, 0], [4, 1, 1]]).tolist()
[0, 2]
>>> CheckedExpert(lambda s: 1.7, model, name="walker").act([0, 0, 0])
Traceback (most recent call last):
...
factored_reco.exceptions.ExpertError: expert walker: returned float 1.7 for state (row=0, col=0, goal=A); expected one action per state: an index 0..3 or a name (down, up, right, left)
>>> CheckedExpert(lambda s: 1 / 0, model, name="walker").act([0, 0, 0])
Traceback (most recent call last):
...
factored_reco.exceptions.ExpertError: expert walker raised ZeroDivisionError: division by zero, asked for state (row=0, col=0, goal=A)
"""

from __future__ import annotations

import importlib
import math
import os
import sys

import numpy as np

from factored_reco.base import REQUEST, BasePolicy
from factored_reco.exceptions import ExpertError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["CheckedExpert", "checked_expert", "load_expert", "expert_spec", "EXAMPLE_EXPERT"]

#: The example of ``--expert`` that messages show.
EXAMPLE_EXPERT = "factored_reco.experts:mountain_car_expert"

#: At most this many states of a failed batch are asked one at a time to find the one that fails.
_LOCATE = 1000


def _found(value) -> str:
    """``type repr`` of a value, shortened, on one line."""
    if isinstance(value, np.ndarray) and value.ndim:
        body = np.array2string(value, threshold=6, edgeitems=2, separator=", ")
        return f"{value.dtype} array {' '.join(body.split())}"
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _spec_error(spec) -> ExpertError:
    return ExpertError(
        f"--expert {spec!r}: expected package.module:function, e.g. {EXAMPLE_EXPERT}"
    )


def load_expert(spec: str):
    """The expert named ``package.module:attribute`` (imported: the user's explicit choice).

    The module is searched on ``sys.path`` and then in the current directory
    (as ``python -m`` and ``uvicorn MODULE:APP`` do), so a module beside the
    command works. A dotted attribute (``module:Class.method``) is followed; a
    class is instantiated without arguments. The result must have
    ``act_batch`` or ``act``, or be callable.

    Raises
    ------
    ExpertError
        A malformed name, a module that cannot be found or raises when
        imported, a missing attribute, a constructor that raises, an object
        that is not an expert. An exception of the user's code is chained.

    Examples
    --------
    >>> load_expert("factored_reco.experts:mountain_car_expert")([-0.5, 0.01])
    2
    >>> load_expert("nomodule")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ExpertError: --expert 'nomodule': expected package.module:function, e.g. factored_reco.experts:mountain_car_expert
    """
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise _spec_error(spec)
    mod_name, attr = spec.split(":")
    if not all(p.isidentifier() for p in mod_name.split(".") + attr.split(".")):
        raise _spec_error(spec)
    module = _import(spec, mod_name)
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ExpertError(f"--expert {spec!r}: module {mod_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    obj = _instance(obj, spec)
    _ask(obj, spec)
    return obj


def _instance(obj, name: str):
    """A class instantiated without arguments (the user's constructor may raise), else ``obj``."""
    if not isinstance(obj, type):
        return obj
    try:
        return obj()
    except Exception as exc:  # the user's constructor: any error it raises
        raise ExpertError(
            f"expert {name}: constructing {obj.__qualname__}() raised {type(exc).__name__}: {exc}"
        ) from exc


def _import(spec: str, mod_name: str):
    """Import the user's module; the current directory is searched after ``sys.path``."""
    try:
        return importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        here = os.getcwd()
        if exc.name != mod_name.split(".")[0] or here in sys.path:
            raise ExpertError(f"--expert {spec!r}: cannot import {mod_name!r} ({exc})") from None
    except Exception as exc:  # the user's module: any error it raises
        raise ExpertError(
            f"expert {spec}: importing {mod_name!r} raised {type(exc).__name__}: {exc}"
        ) from exc
    sys.path.append(here)  # kept: the module may import its neighbours when it runs
    try:
        return importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        raise ExpertError(
            f"--expert {spec!r}: cannot import {mod_name!r} ({exc}; searched sys.path and the "
            f"current directory {here})"
        ) from None
    except Exception as exc:  # the user's module: any error it raises
        raise ExpertError(
            f"expert {spec}: importing {mod_name!r} raised {type(exc).__name__}: {exc}"
        ) from exc


def _ask(expert, name: str):
    """``(how, function)``: how the expert is asked (``"batch"`` or ``"single"``) and with what."""
    if isinstance(expert, CheckedExpert):
        return _ask(expert.expert, name)
    for attr, how in (("act_batch", "batch"), ("act", "single")):
        fn = getattr(expert, attr, None)
        if callable(fn):
            return how, fn
    if callable(expert):
        return "single", expert
    raise ExpertError(
        f"expert {name}: an expert must be a callable state -> action or have act_batch/act; "
        f"got {_found(expert)}"
    )


def expert_spec(expert) -> str:
    """The ``package.module:attribute`` name of an importable expert (a config records it).

    A string is returned as it is (checked for its form); a function or
    class is named by its module and qualified name, when importing that name
    gives it back.

    Examples
    --------
    >>> from factored_reco.experts import mountain_car_expert
    >>> expert_spec(mountain_car_expert)
    'factored_reco.experts:mountain_car_expert'
    >>> expert_spec(lambda s: 0)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ExpertError: expert <lambda>: a configuration records the expert by name; give 'package.module:function' for a function or class defined at the top level of a module (got function <lambda>)
    """
    if isinstance(expert, str):
        if expert.count(":") != 1 or not all(expert.split(":")):
            raise _spec_error(expert)
        return expert
    module = getattr(expert, "__module__", None)
    qual = getattr(expert, "__qualname__", None)
    if module and qual and "<" not in qual:
        obj = sys.modules.get(module)
        for part in qual.split("."):
            obj = getattr(obj, part, None)
        if obj is expert:
            return f"{module}:{qual}"
    raise ExpertError(
        f"expert {_describe(expert)}: a configuration records the expert by name; give "
        "'package.module:function' for a function or class defined at the top level of a "
        f"module (got {type(expert).__name__} {_describe(expert)})"
    )


def _describe(expert) -> str:
    for attr in ("__qualname__", "__name__"):
        v = getattr(expert, attr, None)
        if isinstance(v, str):
            return v
    return type(expert).__name__


class CheckedExpert(BasePolicy):
    """A user's expert behind the toolkit's checks (the policy protocol: ``act``, ``act_batch``).

    Parameters
    ----------
    expert : object, callable or str
        One of the accepted forms (see the module notes), or a
        ``package.module:attribute`` name (:func:`load_expert`).
    model : FactoredModel or str
        The model whose states the expert is asked about and whose actions it answers.
    name : str, optional
        How messages name the expert (default: the name given, or the
        callable's qualified name).

    Attributes
    ----------
    expert : object
        The user's expert, as loaded.
    batched : bool
        Whether it is asked once per batch (``act_batch``) or once per state.
    """

    def __init__(self, expert, model: FactoredModel | str, name: str | None = None):
        self.model = load_model(model)
        if isinstance(expert, CheckedExpert):
            name = name or expert.name
            expert = expert.expert
        elif isinstance(expert, str):
            name = name or expert
            expert = load_expert(expert)
        name = name or _describe(expert)
        self.expert = expert = _instance(expert, name)
        self.name = name
        how, self._fn = _ask(expert, self.name)
        self.batched = how == "batch"
        self._names = {a: i for i, a in enumerate(self.model.actions)}

    def _state_model(self):
        return self.model

    def _n_actions(self) -> int:
        return self.model.n_actions

    # ------------------------------------------------------------------ answers
    def act_batch(self, states) -> np.ndarray:
        """One checked action index per row of ``states`` (``(n, k)``)."""
        states = np.asarray(states)
        if states.ndim == 1:
            states = states[None, :]
        n = len(states)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        if not self.batched:
            return np.array(
                [self._one(self._call(s[None, :], s), s) for s in states], dtype=np.int64
            )
        raw = self._call(states, None)
        return self._batch(raw, states)

    def __call__(self, state) -> int:
        return self.act(state)

    def _call(self, arg, state):
        """Ask the user's code; any exception it raises becomes one ExpertError naming the state."""
        try:
            return self._fn(arg if state is None else state)
        except Exception as exc:  # the user's code: any error it raises
            where = state if state is not None else self._failing_state(arg)
            raise ExpertError(
                f"expert {self.name} raised {type(exc).__name__}: {exc}, asked for "
                f"{self._where(where, arg)}"
            ) from exc

    def _failing_state(self, states):
        """The first state of a batch on which ``act_batch`` alone raises (``None``: none does)."""
        for s in states[:_LOCATE]:
            try:
                self._fn(s[None, :])
            except Exception:  # the user's code: looking for the state it fails on
                return s
        return None

    def _where(self, state, batch=None) -> str:
        if state is None:
            return f"a batch of {len(batch)} states, the first ({self._state(batch[0])})"
        return f"state ({self._state(state)})"

    def _state(self, state) -> str:
        try:
            return self.model.format_state(state)
        except Exception:  # a state we could not format: show its numbers
            return np.array2string(np.asarray(state), separator=", ")

    def _expected(self) -> str:
        return (
            f"expected one action per state: an index 0..{self.model.n_actions - 1} or a name "
            f"({', '.join(self.model.actions)})"
        )

    def _bad(self, value, state, what: str | None = None) -> ExpertError:
        found = what or _found(value)
        return ExpertError(
            f"expert {self.name}: returned {found} for {self._where(state)}; {self._expected()}"
        )

    def _one(self, value, state) -> int:
        """One answer as an action index, or the error saying why it is none."""
        if isinstance(value, (str, np.str_)):
            if value in self._names:
                return self._names[value]
            raise self._bad(value, state, f"the unknown action name {str(value)!r}")
        if value is None or isinstance(value, (bool, np.bool_)):
            raise self._bad(value, state)
        if isinstance(value, (int, np.integer)):  # Python ints of any size, numpy ints
            return self._index(int(value), value, state)
        try:
            arr = np.asarray(value)
        except Exception:  # an object numpy cannot read: refused as it is
            raise self._bad(value, state) from None
        if arr.ndim != 0:
            what = f"{_found(value)} (shape {arr.shape})" if arr.size != 2 else None
            raise self._bad(value, state, what)
        kind = arr.dtype.kind
        if kind in "US":
            return self._one(str(arr), state)
        if kind in "iu":
            a = int(arr)
        elif kind == "f":
            x = float(arr)
            if not math.isfinite(x) or not x.is_integer():
                raise self._bad(value, state)
            a = int(x)
        else:
            raise self._bad(value, state)
        return self._index(a, value, state)

    def _index(self, a: int, value, state) -> int:
        if a == REQUEST:
            raise self._bad(value, state, f"{a} (REQUEST: an expert answers every state itself)")
        if not 0 <= a < self.model.n_actions:
            raise self._bad(value, state, f"action {a} (out of range)")
        return a

    def _batch(self, raw, states) -> np.ndarray:
        """``act_batch``'s answer as ``n`` action indices, or the error saying why not."""
        n = len(states)
        if raw is None:
            raise ExpertError(
                f"expert {self.name}: act_batch returned None for {self._where(None, states)}; "
                f"{self._expected()}"
            )
        try:
            arr = np.asarray(raw)
        except Exception:  # ragged or unreadable: answers one by one below
            arr = np.asarray(list(raw) if hasattr(raw, "__len__") else [raw], dtype=object)
        if arr.ndim != 1 or len(arr) != n:
            shape = "a scalar" if arr.ndim == 0 else f"shape {arr.shape}"
            raise ExpertError(
                f"expert {self.name}: act_batch returned {shape} ({_found(raw)}) for {n} "
                f"state{'s' if n != 1 else ''}, the first ({self._state(states[0])}); expected "
                f"shape ({n},): one action per state, an index 0..{self.model.n_actions - 1} or "
                f"a name ({', '.join(self.model.actions)})"
            )
        kind = arr.dtype.kind
        if kind in "iu" or (kind == "f" and np.all(np.isfinite(arr)) and np.all(arr % 1 == 0)):
            a = arr.astype(np.int64)
            bad = (a < 0) | (a >= self.model.n_actions)
            if kind == "u":
                bad |= arr > np.iinfo(np.int64).max
            if not bad.any():
                return a
        # something is wrong (or names, or objects): find the first bad answer
        return np.array([self._one(v, s) for v, s in zip(arr.tolist(), states)], dtype=np.int64)


def checked_expert(expert, model: FactoredModel | str, name: str | None = None) -> CheckedExpert:
    """``expert`` behind the checks (:class:`CheckedExpert`); one already checked is re-bound.

    Examples
    --------
    >>> e = checked_expert("factored_reco.experts:mountain_car_expert", "mountain_car")
    >>> e.name, e.act([-0.5, 0.01]), checked_expert(e, "mountain_car") is not e
    ('factored_reco.experts:mountain_car_expert', 2, True)
    """
    return CheckedExpert(expert, model, name)
