"""What every experiment configuration shares: JSON form, ``--set`` overrides, checks.

An experiment's ``@dataclass`` config inherits :class:`ExperimentConfig` to get
:meth:`~ExperimentConfig.field_names`, :meth:`~ExperimentConfig.to_dict` (what
``config.json`` records) and the checks common to all sweeps;
:func:`apply_overrides` applies the CLI's ``--set FIELD=VALUE`` strings,
converting each value by the field's annotated type. A numeric field declared
in :data:`~factored_reco._validation.FIELDS` is read and checked by that one
declaration, as the command line's flag of the same name is (``--set
trials=1_0`` and ``--trials 1_0`` are refused alike); the experiment's
``validate`` checks every such field again (a config built in Python) and that
its results fit in memory (:meth:`~ExperimentConfig.check_capacity`).

Examples
--------
>>> from dataclasses import dataclass
>>> @dataclass
... class Demo(ExperimentConfig):
...     trajectories: tuple[int, ...] = (1, 5)
...     trials: int = 3
...     greedy: bool = False
>>> cfg = apply_overrides(Demo(), ["trajectories=2,4", "greedy=true"])
>>> cfg.to_dict()
{'trajectories': [2, 4], 'trials': 3, 'greedy': True}
>>> apply_overrides(Demo(), ["trails=3"])
Traceback (most recent call last):
...
factored_reco.exceptions.ConfigError: --set 'trails=3': expected FIELD=VALUE with FIELD one of: trajectories, trials, greedy
>>> apply_overrides(Demo(), ["trials=99999999999999999999"])
Traceback (most recent call last):
...
factored_reco.exceptions.ConfigError: --set trials=99999999999999999999: expected an integer in 1..1000000; got 99999999999999999999
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

from factored_reco._memory import available_memory, format_bytes
from factored_reco._validation import FIELDS, Bound, _shown
from factored_reco.exceptions import CapacityError, ConfigError, ParameterError

__all__ = ["ExperimentConfig", "apply_overrides", "convert_field", "ROW_BYTES"]

#: Memory a results row takes while a run holds it (the row's dict, its task, its CSV line).
ROW_BYTES = 2048

_TRUE = ("1", "true", "yes")
_FALSE = ("0", "false", "no")


class ExperimentConfig:
    """Mixin of experiment dataclasses (fields whose names start with ``_`` are private)."""

    def __post_init__(self):
        """Sequence fields as tuples, whatever the caller passed; declared numbers checked.

        An ``expert`` given as a function or class (defined at the top level
        of a module) is recorded by its ``package.module:attribute`` name.
        """
        for f in dataclasses.fields(self):
            ann = f.type if isinstance(f.type, str) else str(f.type)
            if ann.startswith("tuple[") and ann.endswith(", ...]"):
                items = getattr(self, f.name)
                if isinstance(items, (str, bytes)) or not hasattr(items, "__iter__"):
                    raise ParameterError(
                        f"{f.name} must be a sequence; got {type(items).__name__} {items!r}"
                    )
                items = tuple(items)
                if ann == "tuple[int, ...]":
                    bound = FIELDS.get(f.name, Bound("int"))
                    items = tuple(bound.check(f"{f.name}[{i}]", n) for i, n in enumerate(items))
                setattr(self, f.name, items)
            elif f.name == "expert" and not isinstance(getattr(self, f.name), str):
                # an expert given as the function or class itself: recorded by its name
                from factored_reco.data.user_expert import expert_spec

                setattr(self, f.name, expert_spec(getattr(self, f.name)))

    def check_fields(self) -> None:
        """Every numeric field declared in :data:`~factored_reco._validation.FIELDS`, checked.

        Raises
        ------
        ParameterError
            A field outside its declared range (also a :class:`ConfigError`).
        """
        for f in dataclasses.fields(self):
            ann = f.type if isinstance(f.type, str) else str(f.type)
            if f.name in FIELDS and ann in ("int", "float"):
                setattr(self, f.name, FIELDS[f.name].check(f.name, getattr(self, f.name)))

    def check_capacity(self, rows: int, what: str = "results rows") -> None:
        """Refuse, before any work, a run whose ``rows`` results would not fit in memory.

        Raises
        ------
        CapacityError
            Saying how many rows, how much memory they need and how much is available.
        """
        need = int(rows) * ROW_BYTES
        room = available_memory()
        if room is not None and need > room:
            raise CapacityError(
                f"this run would hold {rows} {what} (about {format_bytes(need)} at "
                f"{ROW_BYTES} bytes each), but {format_bytes(room)} of memory is available; "
                "lower trials, episodes or the data sizes"
            )

    @classmethod
    def field_names(cls) -> list[str]:
        """The public fields, in declaration order (what ``--set`` accepts)."""
        return [f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")]

    def to_dict(self) -> dict:
        """The configuration as JSON-ready values (tuples become lists)."""
        out = {}
        for name in self.field_names():
            v = getattr(self, name)
            out[name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_record(cls, record: dict):
        """The configuration ``config.json`` recorded (its ``"inputs"``, the content digests, left out).

        Examples
        --------
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Demo(ExperimentConfig):
        ...     trials: int = 3
        >>> Demo.from_record({"trials": 5, "inputs": {"key": "ab12"}})
        Demo(trials=5)
        """
        return cls(**{k: v for k, v in record.items() if k != "inputs"})

    def check_sweep(self, positive: Sequence[str], example: str = "1,5,10") -> None:
        """The checks every sweep needs: data sizes, positive counts, a seed >= 0.

        Raises
        ------
        ConfigError
        """
        self.check_fields()
        sizes = list(self.trajectories)
        if not sizes or any(n < 1 for n in sizes):
            raise ConfigError(
                f"trajectories must be positive integers such as {example}; got {sizes}"
            )
        if len(set(sizes)) != len(sizes):
            raise ConfigError(f"trajectories lists a size twice: {sizes}")
        for name in positive:  # a field without a declared bound (the declared ones are checked)
            if name not in FIELDS and int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1; got {getattr(self, name)}")


def convert_field(cls, name: str, text: str):
    """Convert ``--set`` text for field ``name`` of dataclass ``cls`` by its annotation.

    Numbers are read strictly (:meth:`~factored_reco._validation.Bound.parse`),
    by the field's declared bound when :data:`~factored_reco._validation.FIELDS`
    has one.
    """
    ann = {f.name: f.type for f in dataclasses.fields(cls)}[name]
    ann = ann if isinstance(ann, str) else getattr(ann, "__name__", str(ann))
    try:
        if ann.startswith("tuple[int"):
            return FIELDS.get(name, Bound("int")).parse_list(text)
        if ann.startswith("tuple"):
            return tuple(v.strip() for v in text.split(",") if v.strip())
        if ann == "bool":
            low = text.strip().lower()
            if low not in _TRUE + _FALSE:
                raise ParameterError(f"expected true or false (or 1/0, yes/no); got {_shown(text)}")
            return low in _TRUE
        if ann in ("int", "float"):
            return FIELDS.get(name, Bound(ann)).parse(text)
        return text.strip()
    except ParameterError as exc:
        shown = text if len(text) <= 40 else f"{text[:20]}... ({len(text)} characters)"
        raise ConfigError(f"--set {name}={shown}: {exc}") from None


def apply_overrides(cfg, assignments: Iterable[str] | None):
    """Apply ``FIELD=VALUE`` strings (``--set``) to a config; returns a new config."""
    cls = type(cfg)
    allowed = cls.field_names()
    changes = {}
    for item in assignments or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in allowed:
            raise ConfigError(
                f"--set {item!r}: expected FIELD=VALUE with FIELD one of: {', '.join(allowed)}"
            )
        changes[name] = convert_field(cls, name, value)
    return dataclasses.replace(cfg, **changes) if changes else cfg
