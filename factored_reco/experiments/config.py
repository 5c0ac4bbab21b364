"""What every experiment configuration shares: JSON form, ``--set`` overrides, checks.

An experiment's ``@dataclass`` config inherits :class:`ExperimentConfig` to get
:meth:`~ExperimentConfig.field_names`, :meth:`~ExperimentConfig.to_dict` (what
``config.json`` records) and the checks common to all sweeps;
:func:`apply_overrides` applies the CLI's ``--set FIELD=VALUE`` strings,
converting each value by the field's annotated type.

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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

from factored_reco.exceptions import ConfigError

__all__ = ["ExperimentConfig", "apply_overrides", "convert_field"]

_TRUE = ("1", "true", "yes")
_FALSE = ("0", "false", "no")


class ExperimentConfig:
    """Mixin of experiment dataclasses (fields whose names start with ``_`` are private)."""

    def __post_init__(self):
        """Sequence fields as tuples, whatever the caller passed (``tuple[int, ...]``: of ints)."""
        for f in dataclasses.fields(self):
            ann = f.type if isinstance(f.type, str) else str(f.type)
            if ann.startswith("tuple[") and ann.endswith(", ...]"):
                items = getattr(self, f.name)
                setattr(
                    self,
                    f.name,
                    tuple(int(n) for n in items) if ann == "tuple[int, ...]" else tuple(items),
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
        sizes = list(self.trajectories)
        if not sizes or any(n < 1 for n in sizes):
            raise ConfigError(
                f"trajectories must be positive integers such as {example}; got {sizes}"
            )
        if len(set(sizes)) != len(sizes):
            raise ConfigError(f"trajectories lists a size twice: {sizes}")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0; got {self.seed}")


def convert_field(cls, name: str, text: str):
    """Convert ``--set`` text for field ``name`` of dataclass ``cls`` by its annotation."""
    ann = {f.name: f.type for f in dataclasses.fields(cls)}[name]
    ann = ann if isinstance(ann, str) else getattr(ann, "__name__", str(ann))
    try:
        if ann.startswith("tuple[int"):
            return tuple(int(v) for v in text.split(",") if v.strip())
        if ann.startswith("tuple"):
            return tuple(v.strip() for v in text.split(",") if v.strip())
        if ann == "bool":
            low = text.strip().lower()
            if low not in _TRUE + _FALSE:
                raise ValueError(text)
            return low in _TRUE
        if ann == "int":
            return int(text)
        if ann == "float":
            return float(text)
        return text.strip()
    except ValueError:
        raise ConfigError(f"--set {name}={text}: expected {ann}") from None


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
