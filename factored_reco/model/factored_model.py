"""Factored models: variables, actions, a two-slice DBN and candidate abstractions.

A model is declared in a TOML file (schema in ``docs/model-format.md``) and
loaded with :func:`load_model`; :meth:`FactoredModel.from_dict` builds one
from the same structure in Python, and :meth:`FactoredModel.to_toml` writes it
back. The schema is checked by :mod:`factored_reco.model.schema` (every error a
:class:`~factored_reco.exceptions.ModelFileError` naming the file, the TOML
key path, what was found and what is allowed); the text is written by
:mod:`factored_reco.model.toml_writer`.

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
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from factored_reco._io import atomic_write_text, check_input_file, read_input_bytes
from factored_reco._validation import as_states
from factored_reco.exceptions import (
    AbstractionError,
    ModelFileError,
    ModelMismatchError,
    ParameterError,
)
from factored_reco.model.dbn import DBN
from factored_reco.model.failure import FailureRule
from factored_reco.model.schema import parse_toml, validate
from factored_reco.model.space import AbstractionIndex, FactoredSpace
from factored_reco.model.toml_writer import dumps

__all__ = [
    "Variable",
    "FactoredModel",
    "load_model",
    "model_file",
    "bundled_models",
    "require_same_model",
    "MODEL_DIRS",
]

#: Folders searched, in order, for a bundled model given by name.
MODEL_DIRS = (
    Path(__file__).resolve().parent / "models",
    Path(__file__).resolve().parent.parent / "models",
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

    def __post_init__(self):
        w = self.weight
        ok = isinstance(w, (int, float, np.integer, np.floating)) and not isinstance(w, bool)
        if not (ok and math.isfinite(w) and w >= 0):
            raise ParameterError(
                f"Variable {self.name!r}: weight must be a finite number >= 0; got {w!r}"
            )
        if self.values is None:  # continuous: an interval of finite numbers
            ends = (self.low, self.high)
            ok = all(
                isinstance(v, (int, float, np.integer, np.floating))
                and not isinstance(v, (bool, np.bool_))
                and math.isfinite(v)
                for v in ends
            )
            if not ok or not self.low < self.high:
                raise ParameterError(
                    f"Variable {self.name!r}: a continuous variable needs finite numbers low < "
                    f"high (or values for a discrete one); got low={self.low!r}, high={self.high!r}"
                )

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


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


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
        :func:`~factored_reco.learn.learner.learn_dbn`).
    abstractions : dict of str to tuple of str
        Named candidate abstractions, each a tuple of variable names in model order.
    description, env : str
        ``env`` is the gymnasium id the model describes (optional).
    env_kwargs : dict
        Keyword arguments for ``gymnasium.make(env, **env_kwargs)``.
    grid : tuple of str or None
        Two variables ``(row, column)`` drawn as a grid in plots.
    failure : FailureRule or None
        What a failure is (``[failure]``); None: the default rule, an end
        whose reward is below the best end's in the data
        (:mod:`factored_reco.model.failure`).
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
    failure: FailureRule | None = None
    source: str = "<dict>"
    content_hash: str = ""

    # ------------------------------------------------------------------ queries
    # The model is immutable after load: derived values are computed once (arrays read-only).
    @cached_property
    def variable_names(self) -> tuple[str, ...]:
        """Names of the variables in state-vector order."""
        return tuple(v.name for v in self.variables)

    @property
    def n_variables(self) -> int:
        return len(self.variables)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    def abstraction_index(self, abstraction) -> AbstractionIndex:
        """The :class:`~factored_reco.model.space.AbstractionIndex` of an abstraction (made once per model).

        ``abstraction``: a declared name or a list of variable names (see
        :meth:`abstraction`). The index is shared: treat it as read-only.

        Examples
        --------
        >>> m = load_model("taxi")
        >>> m.abstraction_index("xy").n_abstract, m.abstraction_index(["x", "y"]) is m.abstraction_index("xy")
        (25, True)
        """
        names = self.abstraction(abstraction)
        cache = self.__dict__.setdefault("_abstraction_indices", {})
        index = cache.get(names)
        if index is None:
            self.require_discrete("abstraction_index")
            index = cache[names] = AbstractionIndex(
                FactoredSpace(self.sizes), [self.variable_index(n) for n in names]
            )
        return index

    @cached_property
    def is_discrete(self) -> bool:
        """True when every variable is discrete (a tabular model)."""
        return all(v.is_discrete for v in self.variables)

    @cached_property
    def sizes(self) -> np.ndarray:
        """Domain sizes as a read-only int64 array (0 for continuous variables)."""
        return _frozen(np.array([v.size for v in self.variables], dtype=np.int64))

    @property
    def n_states(self) -> int:
        """Number of ground states of a tabular model."""
        self.require_discrete("n_states")
        return self._n_states

    @cached_property
    def _n_states(self) -> int:
        return math.prod(v.size for v in self.variables)

    @cached_property
    def weights(self) -> np.ndarray:
        """Distance weights of the variables, as a read-only float64 array."""
        return _frozen(np.array([v.weight for v in self.variables], dtype=np.float64))

    @cached_property
    def lows(self) -> np.ndarray:
        """Lower bounds (0 for a discrete variable), read-only."""
        return _frozen(np.array([0.0 if v.is_discrete else v.low for v in self.variables]))

    @cached_property
    def highs(self) -> np.ndarray:
        """Upper bounds (size - 1 for a discrete variable), read-only."""
        return _frozen(
            np.array([v.size - 1.0 if v.is_discrete else v.high for v in self.variables])
        )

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
        return _build(data, source)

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
        if self.failure is not None:
            out["failure"] = self.failure.to_dict()
        if self.dbn is not None:
            out["dbn"] = self.dbn.to_dict()
        if self.abstractions:
            out["abstractions"] = {k: list(v) for k, v in self.abstractions.items()}
        return out

    def to_toml(self) -> str:
        """This model as TOML text that :func:`load_model` reads back.

        Examples
        --------
        >>> import tomllib
        >>> m = load_model("taxi")
        >>> FactoredModel.from_dict(tomllib.loads(m.to_toml())).content_hash == m.content_hash
        True
        """
        return dumps(self.to_dict())

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_toml` to ``path`` atomically; returns the path."""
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


def model_file(path_or_name: str | os.PathLike) -> Path | None:
    """The file :func:`load_model` reads for ``path_or_name``: the file, else the bundled model's.

    ``None`` when there is neither.

    Examples
    --------
    >>> model_file("taxi").name
    'taxi.toml'
    >>> model_file("no_such_model") is None
    True
    """
    path = Path(path_or_name)
    if path.is_file():
        return path
    name = str(path_or_name)
    if name and os.sep not in name:
        for d in MODEL_DIRS:
            candidate = d / f"{name}.toml"
            if candidate.is_file():
                return candidate
    return None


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
        check_input_file(path, "model file", ModelFileError)
    path = model_file(path_or_name)
    if path is None:
        raise ModelFileError(
            f"{path_or_name}: no such model file, and no bundled model of that name "
            f"(bundled: {', '.join(bundled_models())})"
        )
    raw = read_input_bytes(path, "model file", ModelFileError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(
            f"{path}: cannot read the model file (not UTF-8: byte 0x{raw[exc.start]:02x} at "
            f"offset {exc.start}); save it as UTF-8"
        ) from None
    data = parse_toml(text, str(path))
    try:
        return _build(data, str(path))
    except RecursionError:  # quoting a deeply nested value in a message
        raise ModelFileError(
            f"{path}: not valid for a model file: values nested too deep"
        ) from None


def require_same_model(
    found: FactoredModel | Mapping,
    model: FactoredModel,
    *,
    where: str,
    what: str = "the data set",
    verb: str = "belongs to",
    against: str = "",
    fix: str = "",
    saved: bool = False,
) -> None:
    """The one check that data, transitions or a saved file belong to ``model``.

    ``found`` is the model the data was validated against, or the
    ``{"name", "content_hash", "source"}`` record a saved file holds
    (``saved=True``). Two models are the same when their content hashes are.

    Raises
    ------
    ModelMismatchError
        ``WHERE: WHAT VERB model 'A', not AGAINST'B'; FIX``; each model is
        shown with its content hash and source where the names do not tell
        them apart, and always for a saved file (what it records).

    Examples
    --------
    >>> taxi, rainy = load_model("taxi"), load_model("taxi_rainy")
    >>> require_same_model(load_model("taxi"), taxi, where="d.npz")   # the same content
    >>> require_same_model(rainy, taxi, where="d.npz", fix="load it with Dataset.load(path, model)")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ModelMismatchError: d.npz: the data set belongs to model 'taxi_rainy', not 'taxi'; load it with Dataset.load(path, model)
    """
    if isinstance(found, FactoredModel):
        if found is model or found.content_hash == model.content_hash:
            return
        name, digest, source = found.name, found.content_hash, found.source
    else:
        name, digest, source = found.get("name"), found.get("content_hash"), found.get("source")
        if digest == model.content_hash:
            return
    detailed = saved or name == model.name

    def describe(n, h, src) -> str:
        if not detailed:
            return repr(n)
        where_from = f", {src}" if src else ""
        return f"{n!r} (content hash {str(h)[:12]}{where_from})"

    subject = f"{what} " if what else ""
    raise ModelMismatchError(
        f"{where}: {subject}{verb} model {describe(name, digest, source)}, not {against}"
        f"{describe(model.name, model.content_hash, model.source)}" + (f"; {fix}" if fix else "")
    )


def _build(data: Any, source: str) -> FactoredModel:
    """The model of a parsed TOML document, validated (:func:`~factored_reco.model.schema.validate`)."""
    fields = validate(data, source)
    fields["variables"] = tuple(Variable(**v) for v in fields["variables"])
    model = FactoredModel(**fields)
    digest = hashlib.sha256(dumps(model.to_dict()).encode()).hexdigest()
    object.__setattr__(model, "content_hash", digest)
    return model
