"""Factored models: variables, actions, a two-slice DBN and candidate abstractions.

A model is declared in a TOML file (schema in ``docs/model-format.md``) and
loaded with :func:`load_model`; :meth:`FactoredModel.from_dict` builds one
from the same structure in Python, and :meth:`FactoredModel.to_toml` writes it
back. Every schema error raises :class:`~factored_reco.exceptions.ModelFileError`
naming the file, the TOML key path, what was found and what is allowed.

Examples
--------
>>> model = load_model("taxi")
>>> model.variable_names
('y', 'x', 'passenger', 'destination')
>>> model.n_states, model.n_actions
(500, 6)
>>> model.abstraction("xy")
('y', 'x')
>>> model.dbn.parents("x", "east")
('y', 'x')
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from factored_reco._names import name_problem, quote
from factored_reco.dbn import DBN
from factored_reco.exceptions import AbstractionError, ModelFileError

__all__ = ["Variable", "FactoredModel", "load_model", "bundled_models", "MODEL_DIRS"]

#: Folders searched, in order, for a bundled model given by name.
MODEL_DIRS = (
    Path(__file__).resolve().parent / "models",
    Path(__file__).resolve().parent.parent / "models",
)

_TOP_TABLES = ("model", "variables", "actions", "dbn", "abstractions")
_MODEL_KEYS = ("name", "description", "env", "env_kwargs", "grid")
_DISCRETE_KEYS = ("size", "values")
_CONTINUOUS_KEYS = ("low", "high", "weight")
#: Largest domain of one discrete variable (its values are held as a tuple).
MAX_DOMAIN_SIZE = 1_000_000
#: Tabular models index their ground states with int64 ids.
MAX_STATES = 2**62
_DBN_KEYS = ("default", "action", "ends", "reward", "terminal", "failure")
#: Keys of ``[dbn.ends.ACTION]``: the end nodes whose parents it overrides.
_END_KEYS = ("reward", "terminal", "failure")
_RESERVED_NAMES = (
    "action",
    "action_name",
    "action_index",
    "reward",
    "terminated",
    "episode",
    "explored",
)
#: The name rules, as error messages state them.
NAME_RULES = (
    "names are printable, without leading or trailing whitespace, ',' or '=' "
    "(see docs/robustness.md, Names)"
)


@dataclass(frozen=True)
class Variable:
    """One state variable: discrete (finite domain) or continuous (an interval).

    Parameters
    ----------
    name : str
        The variable's name, unique in its model.
    values : tuple or None
        Labels of a discrete variable's values; the data stores indices into it.
    low, high : float or None
        Bounds of a continuous variable.
    weight : float
        Weight of the variable in weighted-L1 distances (continuous RECO).

    Examples
    --------
    >>> Variable("y", values=(0, 1, 2)).size
    3
    >>> Variable("px", low=0.0, high=10.0).is_discrete
    False
    """

    name: str
    values: tuple | None = None
    low: float | None = None
    high: float | None = None
    weight: float = 1.0

    @property
    def is_discrete(self) -> bool:
        """True for a finite domain."""
        return self.values is not None

    @property
    def size(self) -> int:
        """Number of values of a discrete variable (0 for a continuous one)."""
        return len(self.values) if self.values is not None else 0

    def describe(self) -> str:
        """A one-line description, e.g. ``'y: 5 values'`` or ``'px: [0.0, 10.0]'``."""
        if self.is_discrete:
            return f"{self.name}: {self.size} values"
        return f"{self.name}: [{self.low}, {self.high}]"


@dataclass(frozen=True, eq=False)
class FactoredModel:
    """A factored MDP description: variables, actions, DBN and abstractions.

    Build one with :func:`load_model` (from TOML) or :meth:`from_dict`.

    Attributes
    ----------
    name : str
    variables : tuple of Variable
        In state-vector order.
    actions : tuple of str
        Action names; the data stores indices into it.
    dbn : DBN or None
        Parents of every next-slice variable under every action; None when the
        model file declares no ``[dbn]`` (learn one with
        :func:`~factored_reco.learn.learn_dbn`).
    abstractions : dict of str to tuple of str
        Named candidate abstractions, each a tuple of variable names in model order.
    description, env : str
        ``env`` is the gymnasium id the model describes (optional).
    env_kwargs : dict
        Keyword arguments for ``gymnasium.make(env, **env_kwargs)``.
    grid : tuple of str or None
        Two variables ``(row, column)`` drawn as a grid in plots.
    source : str
        The file it was read from, or ``"<dict>"``.
    content_hash : str
        SHA-256 of the model's canonical TOML text; saved files record it so that
        loading them against another model is refused.
    """

    name: str
    variables: tuple[Variable, ...]
    actions: tuple[str, ...]
    dbn: DBN | None
    abstractions: dict[str, tuple[str, ...]] = field(default_factory=dict)
    description: str = ""
    env: str = ""
    grid: tuple[str, ...] | None = None
    env_kwargs: dict = field(default_factory=dict)
    source: str = "<dict>"
    content_hash: str = ""

    # ------------------------------------------------------------------ queries
    @property
    def variable_names(self) -> tuple[str, ...]:
        """Names of the variables in state-vector order."""
        return tuple(v.name for v in self.variables)

    @property
    def n_variables(self) -> int:
        return len(self.variables)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def is_discrete(self) -> bool:
        """True when every variable is discrete (a tabular model)."""
        return all(v.is_discrete for v in self.variables)

    @property
    def sizes(self) -> np.ndarray:
        """Domain sizes as an int64 array (0 for continuous variables)."""
        return np.array([v.size for v in self.variables], dtype=np.int64)

    @property
    def n_states(self) -> int:
        """Number of ground states of a tabular model."""
        self.require_discrete("n_states")
        return math.prod(v.size for v in self.variables)

    @property
    def weights(self) -> np.ndarray:
        """Distance weights of the variables, as a float64 array."""
        return np.array([v.weight for v in self.variables], dtype=np.float64)

    @property
    def lows(self) -> np.ndarray:
        """Lower bounds (0 for a discrete variable)."""
        return np.array([0.0 if v.is_discrete else v.low for v in self.variables])

    @property
    def highs(self) -> np.ndarray:
        """Upper bounds (size - 1 for a discrete variable)."""
        return np.array([v.size - 1.0 if v.is_discrete else v.high for v in self.variables])

    @property
    def has_dbn(self) -> bool:
        """True when the model declares a DBN (``[dbn]`` tables)."""
        return self.dbn is not None

    def require_dbn(self, what: str) -> DBN:
        """The DBN; raise a :class:`ModelFileError` naming ``what`` needs it when there is none.

        Examples
        --------
        >>> m = FactoredModel.from_dict({"variables": {"a": {"size": 2}},
        ...                              "actions": {"names": ["go"]}}, source="m.toml")
        >>> m.has_dbn
        False
        >>> m.require_dbn("Factored Batch RL")
        Traceback (most recent call last):
        ...
        factored_reco.exceptions.ModelFileError: m.toml: Factored Batch RL needs the DBN, and the model file declares none ([dbn] tables); learn one from data with `factored-reco learn-dbn m.toml --data DATA -o learned.toml` (or learn_dbn in Python)
        """
        if self.dbn is None:
            raise ModelFileError(
                f"{self.source}: {what} needs the DBN, and the model file declares none "
                f"([dbn] tables); learn one from data with `factored-reco learn-dbn "
                f"{self.source if self.source != '<dict>' else 'MODEL'} --data DATA -o learned.toml` "
                "(or learn_dbn in Python)"
            )
        return self.dbn

    def require_discrete(self, what: str) -> None:
        """Raise unless the model is tabular; ``what`` names the caller."""
        if not self.is_discrete:
            cont = ", ".join(v.name for v in self.variables if not v.is_discrete)
            raise ModelFileError(
                f"{self.source}: {what} needs a tabular model (every variable discrete); "
                f"continuous variables: {cont}"
            )

    def variable_index(self, name: str) -> int:
        """Position of variable ``name`` in the state vector."""
        try:
            return self.variable_names.index(name)
        except ValueError:
            raise AbstractionError(
                f"{self.source}: unknown variable {name!r} (variables: {', '.join(self.variable_names)})"
            ) from None

    def action_index(self, action: str | int) -> int:
        """Index of an action given by name or index."""
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            if 0 <= int(action) < self.n_actions:
                return int(action)
            raise AbstractionError(
                f"{self.source}: action index {action} out of range 0..{self.n_actions - 1}"
            )
        try:
            return self.actions.index(action)
        except ValueError:
            raise AbstractionError(
                f"{self.source}: unknown action {action!r} (actions: {', '.join(self.actions)})"
            ) from None

    def abstraction(self, spec: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
        """Resolve an abstraction given by declared name or by variable names.

        Returns the variable names in model order.

        Raises
        ------
        AbstractionError
            For an unknown name, unknown variables, a duplicate or an empty set.

        Examples
        --------
        >>> m = load_model("taxi")
        >>> m.abstraction(["x", "y"])
        ('y', 'x')
        >>> m.abstraction("nope")
        Traceback (most recent call last):
        ...
        factored_reco.exceptions.AbstractionError: ...unknown abstraction 'nope' (declared: y, xy, xyp; or give a list of variables)
        """
        if isinstance(spec, str):
            if spec in self.abstractions:
                return self.abstractions[spec]
            if spec in self.variable_names:  # a single variable by its name
                return (spec,)
            declared = ", ".join(self.abstractions) or "none"
            raise AbstractionError(
                f"{self.source}: unknown abstraction {spec!r} (declared: {declared}; "
                "or give a list of variables)"
            )
        names = list(spec)
        if not names:
            raise AbstractionError(f"{self.source}: an abstraction needs at least one variable")
        for n in names:
            if not isinstance(n, str) or n not in self.variable_names:
                raise AbstractionError(
                    f"{self.source}: abstraction {names}: unknown variable {n!r} "
                    f"(variables: {', '.join(self.variable_names)})"
                )
        if len(set(names)) != len(names):
            raise AbstractionError(f"{self.source}: abstraction {names} names a variable twice")
        return tuple(v for v in self.variable_names if v in names)

    def abstraction_name(self, variables: tuple[str, ...]) -> str:
        """The declared name of an abstraction, or its variables joined by '+'."""
        for name, vs in self.abstractions.items():
            if vs == tuple(variables):
                return name
        return "+".join(variables)

    def abstract_size(self, spec) -> int:
        """``|S_bar|``: the product of the abstraction's domain sizes."""
        names = self.abstraction(spec)
        return math.prod(self.variables[self.variable_index(n)].size for n in names)

    def format_state(self, state, variables=None) -> str:
        """A state as ``name=value`` pairs, using value labels.

        ``variables`` names the variables ``state`` holds, in its order (an
        abstract state); default: all of them.

        Examples
        --------
        >>> load_model("taxi").format_state([0, 1, 4, 2])
        'y=0, x=1, passenger=taxi, destination=Y'
        >>> load_model("taxi").format_state([4, 2], ["passenger", "destination"])
        'passenger=taxi, destination=Y'
        """
        from factored_reco._validation import as_states

        parts = []
        vs = (
            self.variables
            if variables is None
            else [self.variables[self.variable_index(n)] for n in variables]
        )
        values = (
            as_states(self, state, single=True)[0]
            if variables is None
            else np.asarray(state).reshape(-1)
        )
        for var, v in zip(vs, values.tolist()):
            if var.is_discrete:
                parts.append(f"{var.name}={var.values[int(v)]}")
            else:
                parts.append(f"{var.name}={v:.4g}")
        return ", ".join(parts)

    def __repr__(self) -> str:
        return (
            f"FactoredModel(name={self.name!r}, variables={list(self.variable_names)}, "
            f"actions={list(self.actions)}, abstractions={list(self.abstractions)})"
        )

    # ----------------------------------------------------------- construction
    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> FactoredModel:
        """Build and validate a model from the TOML structure (a dict).

        Parameters
        ----------
        data : dict
            The parsed TOML document.
        source : str
            Named in error messages (the file path for :func:`load_model`).

        Examples
        --------
        >>> m = FactoredModel.from_dict({
        ...     "variables": {"a": {"size": 2}, "b": {"values": ["lo", "hi"]}},
        ...     "actions": {"names": ["stay", "flip"]},
        ...     "dbn": {"default": {"a": ["a"], "b": ["a", "b"]}},
        ...     "abstractions": {"only_b": ["b"]},
        ... })
        >>> m.n_states, m.dbn.parents("b", "flip")
        (4, ('a', 'b'))
        """
        return _parse(data, source)

    def to_dict(self) -> dict:
        """The TOML structure of this model (inverse of :meth:`from_dict`)."""
        model: dict[str, Any] = {"name": self.name}
        if self.description:
            model["description"] = self.description
        if self.env:
            model["env"] = self.env
        if self.env_kwargs:
            model["env_kwargs"] = dict(self.env_kwargs)
        if self.grid:
            model["grid"] = list(self.grid)
        variables: dict[str, Any] = {}
        for v in self.variables:
            if v.is_discrete:
                if v.values == tuple(range(v.size)):
                    variables[v.name] = {"size": v.size}
                else:
                    variables[v.name] = {"values": list(v.values)}
            else:
                d = {"low": v.low, "high": v.high}
                if v.weight != 1.0:
                    d["weight"] = v.weight
                variables[v.name] = d
        out: dict[str, Any] = {
            "model": model,
            "variables": variables,
            "actions": {"names": list(self.actions)},
        }
        if self.dbn is not None:
            out["dbn"] = self.dbn.to_dict()
        if self.abstractions:
            out["abstractions"] = {k: list(v) for k, v in self.abstractions.items()}
        return out

    def to_toml(self) -> str:
        """This model as TOML text that :func:`load_model` reads back.

        Examples
        --------
        >>> m = load_model("taxi")
        >>> FactoredModel.from_dict(tomllib.loads(m.to_toml())).content_hash == m.content_hash
        True
        """
        return _dumps_toml(self.to_dict())

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_toml` to ``path`` atomically; returns the path."""
        from factored_reco._io import atomic_write_text

        return atomic_write_text(path, self.to_toml())


def bundled_models() -> list[str]:
    """Names of the models shipped with the toolkit.

    Examples
    --------
    >>> "taxi" in bundled_models()
    True
    """
    names: set[str] = set()
    for d in MODEL_DIRS:
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.toml"))
    return sorted(names)


def load_model(path_or_name: str | os.PathLike | FactoredModel) -> FactoredModel:
    """Load a model file, or a bundled model by name (``"taxi"``).

    Parameters
    ----------
    path_or_name : str or path-like or FactoredModel
        A path to a ``.toml`` file, or the name of a bundled model
        (see :func:`bundled_models`). A model is returned as it is.

    Raises
    ------
    ModelFileError
        The file does not exist, is not valid TOML, or breaks the schema.

    Examples
    --------
    >>> load_model("taxi").name
    'taxi'
    >>> load_model("no_such_model")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ModelFileError: no_such_model: no such model file, and no bundled model of that name (bundled: ...)
    """
    if isinstance(path_or_name, FactoredModel):
        return path_or_name
    path = Path(path_or_name)
    if os.path.lexists(path) and not path.is_file():
        from factored_reco._io import check_input_file

        check_input_file(path, "model file", ModelFileError)
    if not path.is_file():
        for d in MODEL_DIRS:
            candidate = d / f"{path_or_name}.toml"
            if str(path_or_name) and os.sep not in str(path_or_name) and candidate.is_file():
                path = candidate
                break
        else:
            raise ModelFileError(
                f"{path_or_name}: no such model file, and no bundled model of that name "
                f"(bundled: {', '.join(bundled_models())})"
            )
    from factored_reco._io import read_input_bytes

    raw = read_input_bytes(path, "model file", ModelFileError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(
            f"{path}: cannot read the model file (not UTF-8: byte 0x{raw[exc.start]:02x} at "
            f"offset {exc.start}); save it as UTF-8"
        ) from None
    data = _parse_toml(text, str(path))
    try:
        return _parse(data, str(path))
    except RecursionError:  # quoting a deeply nested value in a message
        raise ModelFileError(
            f"{path}: not valid for a model file: values nested too deep"
        ) from None


def _parse_toml(text: str, source: str) -> dict:
    """``tomllib.loads`` with every failure (syntax, nesting too deep) as a ModelFileError."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ModelFileError(
            f"{source}: not valid for a model file: nested too deep for the TOML parser"
        ) from None


# ---------------------------------------------------------------------------
# Parsing and validation
# ---------------------------------------------------------------------------


def _type_name(value: Any) -> str:
    return {
        dict: "table",
        list: "array",
        str: "string",
        bool: "boolean",
        int: "integer",
        float: "float",
    }.get(type(value), type(value).__name__)


def _err(source: str, key: str, msg: str) -> ModelFileError:
    if len(msg) > 1000:  # a huge value quoted in the message
        msg = msg[:1000] + "... (message cut at 1000 characters)"
    return ModelFileError(f"{source}: [{key}] {msg}")


def _expect_table(source: str, key: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise _err(source, key, f"must be a table; got {_type_name(value)} {value!r}")
    return value


def _expect_name_list(
    source: str,
    key: str,
    value: Any,
    allowed: tuple[str, ...] | None,
    what: str,
    *,
    allow_empty: bool,
) -> tuple[str, ...]:
    if not isinstance(value, list):
        raise _err(
            source, key, f"must be an array of {what} names; got {_type_name(value)} {value!r}"
        )
    if not value and not allow_empty:
        raise _err(source, key, f"must name at least one {what}; got an empty array")
    seen: dict[str, None] = {}
    allowed_set = None if allowed is None else set(allowed)
    for item in value:
        if not isinstance(item, str):
            raise _err(
                source,
                key,
                f"must be an array of {what} names (strings); got {_type_name(item)} {item!r}",
            )
        if not item.strip():
            raise _err(source, key, f"{what} names must be non-empty strings; got {quote(item)}")
        problem = name_problem(item)
        if problem is not None:
            raise _err(source, key, f"{what} name {quote(item)} {problem}; {NAME_RULES}")
        if allowed_set is not None and item not in allowed_set:
            raise _err(source, key, f"unknown {what} {item!r} (allowed: {', '.join(allowed)})")
        if item in seen:
            raise _err(source, key, f"names {what} {item!r} twice")
        seen[item] = None
    return tuple(seen)


def _check_unknown(source: str, key: str, table: dict, allowed: tuple[str, ...]) -> None:
    for k in table:
        if k not in allowed:
            raise _err(source, key, f"unknown key {k!r} (allowed: {', '.join(allowed)})")


def _check_identifier(source: str, key: str, name: Any, what: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise _err(source, key, f"{what} names must be non-empty strings; got {quote(name)}")
    problem = name_problem(name)
    if problem is not None:
        raise _err(source, key, f"{what} name {quote(name)} {problem}; {NAME_RULES}")
    return name


def _parse_variable(source: str, name: str, spec: Any) -> Variable:
    key = "variables"
    _check_identifier(source, key, name, "variable")
    if not isinstance(spec, dict):
        raise _err(
            source,
            key,
            f"{name}: must be a table such as {{ size = 5 }}, {{ values = [...] }} "
            f"or {{ low = 0.0, high = 1.0 }}; got {_type_name(spec)} {spec!r}",
        )
    keys = set(spec)
    discrete = keys & set(_DISCRETE_KEYS)
    continuous = keys & {"low", "high"}
    unknown = keys - set(_DISCRETE_KEYS) - set(_CONTINUOUS_KEYS)
    if unknown:
        k = sorted(unknown)[0]
        raise _err(
            source,
            key,
            f"{name}: unknown key {k!r} (allowed: size, values for discrete; low, high, weight for continuous)",
        )
    if discrete and continuous:
        raise _err(
            source,
            key,
            f"{name}: mixes discrete ({', '.join(sorted(discrete))}) and continuous "
            f"({', '.join(sorted(continuous))}) keys; give either size/values or low/high",
        )
    if not discrete and not continuous:
        raise _err(
            source,
            key,
            f"{name}: needs a domain: size = N, values = [...], or low = ..., high = ...",
        )
    if discrete:
        if "size" in spec and "values" in spec:
            raise _err(source, key, f"{name}: give either size or values, not both")
        if "weight" in spec:
            w = spec["weight"]
            if (
                isinstance(w, bool)
                or not isinstance(w, (int, float))
                or not math.isfinite(w)
                or w < 0
            ):
                raise _err(source, key, f"{name}: weight must be a finite number >= 0; got {w!r}")
        weight = float(spec.get("weight", 1.0))
        if "size" in spec:
            size = spec["size"]
            if isinstance(size, bool) or not isinstance(size, int):
                raise _err(
                    source,
                    key,
                    f"{name}: size must be a positive integer; got {_type_name(size)} {size!r}",
                )
            if size < 1:
                raise _err(
                    source,
                    key,
                    f"{name}: size must be a positive integer; got {size} (an empty domain)",
                )
            if size > MAX_DOMAIN_SIZE:
                raise _err(
                    source,
                    key,
                    f"{name}: size must be at most {MAX_DOMAIN_SIZE:_} values; got {size}",
                )
            return Variable(name, values=tuple(range(size)), weight=weight)
        values = spec["values"]
        if not isinstance(values, list):
            raise _err(
                source,
                key,
                f"{name}: values must be an array of strings or integers; got {_type_name(values)} {values!r}",
            )
        if not values:
            raise _err(source, key, f"{name}: values must not be empty (an empty domain)")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (str, int)):
                raise _err(
                    source,
                    key,
                    f"{name}: values must be strings or integers; got {_type_name(v)} {v!r}",
                )
            if isinstance(v, str) and name_problem(v) is not None:
                raise _err(
                    source,
                    key,
                    f"{name}: value label {quote(v)} {name_problem(v)}; labels follow the name "
                    f"rules: {NAME_RULES}",
                )
        if len(set(values)) != len(values):
            dup = next(v for v in values if values.count(v) > 1)
            raise _err(source, key, f"{name}: values name {dup!r} twice")
        return Variable(name, values=tuple(values), weight=weight)
    for bound in ("low", "high"):
        if bound not in spec:
            raise _err(
                source,
                key,
                f"{name}: a continuous variable needs both low and high; {bound} is missing",
            )
        b = spec[bound]
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b):
            raise _err(
                source, key, f"{name}: {bound} must be a finite number; got {_type_name(b)} {b!r}"
            )
    low, high = float(spec["low"]), float(spec["high"])
    if not low < high:
        raise _err(source, key, f"{name}: low ({low}) must be < high ({high})")
    w = spec.get("weight", 1.0)
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
        raise _err(source, key, f"{name}: weight must be a finite number >= 0; got {w!r}")
    return Variable(name, low=low, high=high, weight=float(w))


def _parse(data: dict, source: str) -> FactoredModel:
    if not isinstance(data, dict):
        raise ModelFileError(
            f"{source}: the model must be a TOML document (a table); got {_type_name(data)}"
        )
    for k in data:
        if k not in _TOP_TABLES:
            raise ModelFileError(
                f"{source}: unknown table [{k}] (allowed: {', '.join(_TOP_TABLES)})"
            )
    for k in ("variables", "actions"):
        if k not in data:
            raise ModelFileError(
                f"{source}: missing table [{k}] (required: variables, actions; optional: "
                "model, dbn, abstractions)"
            )

    meta = _expect_table(source, "model", data.get("model", {}))
    _check_unknown(source, "model", meta, _MODEL_KEYS)
    default_name = Path(source).stem if source != "<dict>" else "model"
    name = meta.get("name", default_name)
    for k in ("name", "description", "env"):
        if k in meta and not isinstance(meta[k], str):
            raise _err(
                source, "model", f"{k} must be a string; got {_type_name(meta[k])} {meta[k]!r}"
            )
    if not name.strip():
        raise _err(source, "model", "name must be a non-empty string")
    for k in ("name", "env"):
        v = meta.get(k, name if k == "name" else "")
        if v and (v != v.strip() or not v.isprintable()):
            raise _err(
                source,
                "model",
                f"{k} {quote(v)} must be printable, without leading or trailing whitespace",
            )

    var_table = _expect_table(source, "variables", data["variables"])
    if not var_table:
        raise _err(source, "variables", "declares no variables; add one such as y = { size = 5 }")
    variables = tuple(_parse_variable(source, n, s) for n, s in var_table.items())
    var_names = tuple(v.name for v in variables)
    for n in var_names:
        # these are the data set's own CSV columns (see Dataset.to_csv)
        if n in _RESERVED_NAMES or (n.startswith("next_") and n[5:] in var_names):
            raise _err(
                source,
                "variables",
                f"{n!r} is reserved for a data set column; rename the variable "
                f"(reserved: {', '.join(_RESERVED_NAMES)}, and next_<variable>)",
            )
    if all(v.is_discrete for v in variables):
        n_states = math.prod(v.size for v in variables)
        if n_states >= MAX_STATES:
            sizes = ", ".join(f"{v.name}={v.size}" for v in variables)
            raise _err(
                source,
                "variables",
                f"the {len(variables)} variables make {n_states} states; a tabular model can index "
                f"at most 2**62 (sizes: {sizes})",
            )

    act_table = _expect_table(source, "actions", data["actions"])
    _check_unknown(source, "actions", act_table, ("names",))
    if "names" not in act_table:
        raise _err(source, "actions", 'missing key names (e.g. names = ["left", "right"])')
    actions = _expect_name_list(
        source, "actions", act_table["names"], None, "action", allow_empty=False
    )
    for a in actions:
        if not a.strip():
            raise _err(source, "actions", "action names must be non-empty strings")

    dbn = _parse_dbn(source, data["dbn"], var_names, actions) if "dbn" in data else None

    abs_table = _expect_table(source, "abstractions", data.get("abstractions", {}))
    abstractions: dict[str, tuple[str, ...]] = {}
    for aname, vars_ in abs_table.items():
        key = "abstractions"
        _check_identifier(source, key, aname, "abstraction")
        if not isinstance(vars_, list):
            raise _err(
                source,
                key,
                f"{aname}: must be an array of variable names; got {_type_name(vars_)} {vars_!r}",
            )
        if not vars_:
            raise _err(source, key, f"{aname}: must name at least one variable; got an empty array")
        for v in vars_:
            if not isinstance(v, str):
                raise _err(
                    source,
                    key,
                    f"{aname}: must be an array of variable names (strings); got {_type_name(v)} {v!r}",
                )
            if v not in var_names:
                raise _err(
                    source,
                    key,
                    f"{aname}: {v!r} is not a variable (variables: {', '.join(var_names)})",
                )
        if len(set(vars_)) != len(vars_):
            dup = next(v for v in vars_ if vars_.count(v) > 1)
            raise _err(source, key, f"{aname}: names variable {dup!r} twice")
        abstractions[aname] = tuple(v for v in var_names if v in vars_)
        if aname in var_names and abstractions[aname] != (aname,):
            raise _err(
                source,
                key,
                f"{aname}: is named like the variable {aname!r} but keeps "
                f"{', '.join(abstractions[aname])}; a name given to --abstraction would mean "
                f"either, so rename the abstraction (or make it [{quote(aname)}])",
            )

    env_kwargs = meta.get("env_kwargs", {})
    if not isinstance(env_kwargs, dict):
        raise _err(
            source,
            "model",
            "env_kwargs must be a table of keyword arguments for gymnasium.make, such as "
            f"{{ is_rainy = true }}; got {_type_name(env_kwargs)} {env_kwargs!r}",
        )
    for k, v in env_kwargs.items():
        if not isinstance(v, (str, int, float, bool)):
            raise _err(
                source,
                "model",
                f"env_kwargs.{k}: must be a string, number or boolean; got {_type_name(v)}",
            )
    grid = None
    if "grid" in meta:
        g = meta["grid"]
        if not isinstance(g, list) or len(g) != 2 or not all(isinstance(x, str) for x in g):
            raise _err(
                source,
                "model",
                f"grid must be an array of two variable names [row, column]; got {g!r}",
            )
        for gv in g:
            if gv not in var_names:
                raise _err(
                    source,
                    "model",
                    f"grid: {gv!r} is not a variable (variables: {', '.join(var_names)})",
                )
            if not variables[var_names.index(gv)].is_discrete:
                raise _err(source, "model", f"grid: {gv!r} must be a discrete variable")
        if g[0] == g[1]:
            raise _err(source, "model", f"grid: needs two different variables; got {g!r}")
        grid = tuple(g)

    model = FactoredModel(
        name=name,
        variables=variables,
        actions=actions,
        dbn=dbn,
        abstractions=abstractions,
        description=meta.get("description", ""),
        env=meta.get("env", ""),
        grid=grid,
        env_kwargs=dict(env_kwargs),
        source=source,
    )
    digest = hashlib.sha256(_dumps_toml(model.to_dict()).encode()).hexdigest()
    object.__setattr__(model, "content_hash", digest)
    return model


def _parse_dbn(source: str, table: Any, var_names: tuple, actions: tuple) -> DBN:
    """The ``[dbn]`` tables of a model file (present: ``[dbn.default]`` names every variable)."""
    dbn_table = _expect_table(source, "dbn", table)
    _check_unknown(source, "dbn", dbn_table, _DBN_KEYS)
    if "default" not in dbn_table:
        raise ModelFileError(
            f"{source}: missing table [dbn.default] (parents of every variable under all actions)"
        )
    default_t = _expect_table(source, "dbn.default", dbn_table["default"])
    default: dict[str, tuple[str, ...]] = {}
    for var, parents in default_t.items():
        if var not in var_names:
            raise _err(
                source,
                "dbn.default",
                f"{var!r} is not a variable (variables: {', '.join(var_names)})"
                + _end_key_hint(var, None),
            )
        default[var] = _parents(source, "dbn.default", var, parents, var_names)
    missing = [v for v in var_names if v not in default]
    if missing:
        raise _err(
            source,
            "dbn.default",
            f"variable {missing[0]!r} has no parents declared; every variable must "
            f"appear in [dbn.default] (missing: {', '.join(missing)})",
        )
    overrides: dict[str, dict[str, tuple[str, ...]]] = {}
    action_t = _expect_table(source, "dbn.action", dbn_table.get("action", {}))
    for act, table in action_t.items():
        key = f"dbn.action.{act}"
        if act not in actions:
            raise _err(source, key, f"unknown action {act!r} (actions: {', '.join(actions)})")
        table = _expect_table(source, key, table)
        overrides[act] = {}
        for var, parents in table.items():
            if var not in var_names:
                raise _err(
                    source,
                    key,
                    f"{var!r} is not a variable (variables: {', '.join(var_names)})"
                    + _end_key_hint(var, act),
                )
            overrides[act][var] = _parents(source, key, var, parents, var_names)
    top: dict[str, tuple[str, ...] | None] = {}
    for node in _END_KEYS:
        top[node] = (
            _parents(source, "dbn", node, dbn_table[node], var_names) if node in dbn_table else None
        )
    ends: dict[str, dict[str, tuple[str, ...]]] = {}
    ends_t = _expect_table(source, "dbn.ends", dbn_table.get("ends", {}))
    for act, table in ends_t.items():
        key = f"dbn.ends.{act}"
        if act not in actions:
            raise _err(source, key, f"unknown action {act!r} (actions: {', '.join(actions)})")
        table = _expect_table(source, key, table)
        _check_unknown(source, key, table, _END_KEYS)
        ends[act] = {
            node: _parents(source, key, node, table[node], var_names)
            for node in _END_KEYS
            if node in table
        }
    dbn = DBN(
        var_names,
        actions,
        default,
        overrides,
        top["reward"],
        top["terminal"],
        top["failure"],
        ends,
    )
    for act, table in ends.items():
        if table.get("failure") and not dbn.terminal_parents(act):
            where = f"[dbn.ends.{act}] terminal" if "terminal" in table else "[dbn] terminal"
            raise _err(
                source,
                f"dbn.ends.{act}",
                f"failure: a failure is an episode end, but {where} = [] says {act} never "
                f"ends an episode; give the parents of {act}'s episode end in [dbn.ends.{act}] "
                "terminal, or drop failure",
            )

    return dbn


def _end_key_hint(key: str, action: str | None) -> str:
    """For a DBN key named like an end node: where that node's parents go."""
    if key not in _END_KEYS:
        return ""
    what = {"reward": "the reward", "terminal": "the episode end", "failure": "a failure end"}[key]
    if action is None:
        return f"; the parents of {what} under every action go in [dbn] {key}"
    return f"; the parents of {what} under {action} go in [dbn.ends.{action}] {key}"


def _parents(
    source: str, key: str, var: str, parents: Any, var_names: tuple[str, ...]
) -> tuple[str, ...]:
    if not isinstance(parents, list):
        raise _err(
            source,
            key,
            f"{var}: parents must be an array of variable names; got {_type_name(parents)} {parents!r}",
        )
    out: list[str] = []
    for p in parents:
        if not isinstance(p, str):
            raise _err(
                source,
                key,
                f"{var}: parents must be variable names (strings); got {_type_name(p)} {p!r}",
            )
        if p not in var_names:
            raise _err(
                source,
                key,
                f"{var}: parent {p!r} is not a variable (variables: {', '.join(var_names)})",
            )
        if p in out:
            raise _err(source, key, f"{var}: parent {p!r} is listed twice")
        out.append(p)
    return tuple(v for v in var_names if v in out)


# ---------------------------------------------------------------------------
# A small TOML writer for the model structure (tomllib reads only)
# ---------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return repr(v)  # inf, -inf and nan are TOML too
    if isinstance(v, str):
        return '"' + v.translate(_TOML_ESCAPES) + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


# TOML basic strings: escape the backslash, the quote and every control character
_TOML_ESCAPES = {i: f"\\u{i:04x}" for i in [*range(0x20), 0x7F]}
_TOML_ESCAPES.update(
    {ord("\\"): "\\\\", ord('"'): '\\"', 8: "\\b", 9: "\\t", 10: "\\n", 12: "\\f", 13: "\\r"}
)
_BARE_KEY_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _toml_key(k: str) -> str:
    # TOML bare keys are ASCII letters, digits, '_' and '-' only; quote everything else
    if k and all(c in _BARE_KEY_CHARS for c in k):
        return k
    return _toml_value(k)


def _dumps_toml(doc: dict, comments: dict | None = None) -> str:
    """The model structure as TOML text.

    ``comments`` (optional) maps ``(table, key)`` to comment lines written
    above that key, ``(table, None)`` to lines above the table's header and
    ``("", None)`` to the file's header; tables are named with raw names
    (``"dbn.action.east"``), whatever quoting the header needs.
    """
    comments = comments or {}
    lines: list[str] = []

    def note(table: str, key: str | None) -> None:
        lines.extend(f"# {c}" if c else "#" for c in comments.get((table, key), ()))

    def table(name: str, header: str, items) -> None:
        note(name, None)
        lines.append(f"[{header}]")
        for k, v in items:
            note(name, k)
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        lines.append("")

    if ("", None) in comments:
        note("", None)
        lines.append("")
    for name in ("model", "variables", "actions"):
        if name in doc:
            table(name, name, doc[name].items())
    dbn = doc.get("dbn")
    if dbn is not None:
        table("dbn", "dbn", [(k, dbn[k]) for k in _END_KEYS if k in dbn])
        table("dbn.default", "dbn.default", dbn["default"].items())
        for act, t in dbn.get("action", {}).items():
            table(f"dbn.action.{act}", f"dbn.action.{_toml_key(act)}", t.items())
        for act, t in dbn.get("ends", {}).items():
            table(f"dbn.ends.{act}", f"dbn.ends.{_toml_key(act)}", t.items())
    if doc.get("abstractions"):
        table("abstractions", "abstractions", doc["abstractions"].items())
    return "\n".join(lines)
