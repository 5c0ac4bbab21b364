"""What every experiment configuration shares: JSON form, ``--set`` overrides, checks.

An experiment's ``@dataclass`` config inherits :class:`ExperimentConfig` to get
:meth:`~ExperimentConfig.field_names`, :meth:`~ExperimentConfig.to_dict` (what
``config.json`` records) and the checks common to all sweeps;
:func:`apply_overrides` applies the CLI's ``--set FIELD=VALUE`` strings,
converting each value by the field's annotated type.

One rule per setting. :data:`RULES` holds, per field name (the experiments
share their names: ``trials`` means the same everywhere), the type and the
documented range of a setting as a :class:`Rule`: it reads ``--set`` text
(decimal digits only: ``1_0``, ``0x10``, ``nan``, a 5000-digit number are
refused) and checks a value from Python or a command-line flag, with one
message template (``trials must be >= 1 and <= 100000; got 0``), so a flag and
its ``--set`` field can never disagree. Fields without a rule are checked by
their experiment against the model (names of abstractions, agents, starts).
:func:`check_rows` refuses, with a
:class:`~factored_reco.exceptions.CapacityError`, a grid whose result rows
would not fit in memory, before any work.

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
import math
import numbers
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from factored_reco.exceptions import CapacityError, ConfigError

__all__ = [
    "ExperimentConfig",
    "apply_overrides",
    "convert_field",
    "Rule",
    "RULES",
    "check_field",
    "check_rows",
]

_INT = re.compile(r"[+-]?[0-9]{1,30}")
_FLOAT = re.compile(r"[+-]?([0-9]{1,30}(\.[0-9]{0,30})?|\.[0-9]{1,30})([eE][+-]?[0-9]{1,3})?")


@dataclass(frozen=True)
class Rule:
    """The type and range of one setting (scikit-learn's ``_param_validation`` in small).

    Attributes
    ----------
    kind : {"int", "float", "ints"}
        An integer, a finite number, or a comma-separated list of integers.
    low, high : float
        The bounds (inclusive, unless ``open``).
    open : bool
        Exclusive bounds (a discount: ``0 < gamma < 1``).
    unit : str
        What a value counts, for the message (``"steps"``).

    Examples
    --------
    >>> RULES["trials"].parse("trials", "30")
    30
    >>> RULES["trials"].parse("trials", "1_0")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --set trials=1_0: expected int (an integer >= 1 and <= 100000; decimal digits only)
    >>> RULES["gamma_o"].check("gamma_o", 1.0)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: gamma_o must satisfy 0 < gamma_o < 1; got 1.0
    """

    kind: str
    low: float
    high: float
    open: bool = False

    def describe(self, name: str) -> str:
        """The range in words: ``>= 1 and <= 100000``, ``0 < gamma < 1``."""
        if self.open:
            return f"{_num(self.low)} < {name} < {_num(self.high)}"
        return f">= {_num(self.low)} and <= {_num(self.high)}"

    def _error(self, name: str, value) -> ConfigError:
        if self.open:
            return ConfigError(f"{name} must satisfy {self.describe(name)}; got {value!r}")
        return ConfigError(f"{name} must be {self.describe(name)}; got {value!r}")

    def check(self, name: str, value):
        """``value`` when it has the right type and lies in range, else one ConfigError."""
        if self.kind == "ints":
            if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                raise ConfigError(
                    f"{name} must be a list of integers such as 1,5,10; got {value!r}"
                )
            each = Rule("int", self.low, self.high)
            return tuple(each.check(f"a size in {name}", v) for v in value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(
                f"{name} must be a{'n integer' if self.kind == 'int' else ' number'} "
                f"({self.describe(name)}); got {type(value).__name__} {value!r}"
            )
        if self.kind == "int" and not isinstance(value, int):
            if not (math.isfinite(value) and float(value).is_integer()):
                raise ConfigError(
                    f"{name} must be an integer ({self.describe(name)}); got {value!r}"
                )
            value = int(value)
        if self.kind == "float" and not math.isfinite(value):
            raise self._error(name, value)
        inside = self.low < value < self.high if self.open else self.low <= value <= self.high
        if not inside:
            raise self._error(name, value)
        return float(value) if self.kind == "float" else value

    def parse(self, name: str, text: str):
        """``--set`` text as a checked value."""
        raw = text.strip()
        if self.kind == "ints":
            parts = [p.strip() for p in raw.split(",") if p.strip()]
            if not parts or not all(_INT.fullmatch(p) for p in parts):
                raise ConfigError(
                    f"--set {name}={text}: expected comma-separated integers such as 1,5,10 "
                    f"(each {self.describe(name)}; decimal digits only)"
                )
            return self.check(name, tuple(int(p) for p in parts))
        pattern, word = (_INT, "int") if self.kind == "int" else (_FLOAT, "float")
        if not pattern.fullmatch(raw):
            what = "an integer" if self.kind == "int" else "a number"
            raise ConfigError(
                f"--set {name}={text}: expected {word} ({what} {self.describe(name)}; decimal "
                "digits only)"
            )
        return self.check(name, int(raw) if self.kind == "int" else float(raw))


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else repr(x)


#: The rule of every numeric setting, by field name (what the experiments' fields mean).
RULES: dict[str, Rule] = {
    "trajectories": Rule("ints", 1, 1_000_000),
    "trials": Rule("int", 1, 100_000),
    "episodes": Rule("int", 1, 1_000_000),
    "seed": Rule("int", 0, 2**63 - 1),
    "trials_per_task": Rule("int", 1, 10_000),
    "max_steps": Rule("int", 0, 1_000_000),
    "peer_steps": Rule("int", 0, 100_000_000),
    "ppo_timesteps": Rule("int", 1, 100_000_000),
    "sim_max_steps": Rule("int", 1, 100_000),
    "hidden": Rule("int", 1, 10_000),
    "imitation_epochs": Rule("int", 1, 1_000_000),
    "transition_epochs": Rule("int", 1, 1_000_000),
    "figure_trajectories": Rule("int", 1, 1_000_000),
    "gamma_o": Rule("float", 0.0, 1.0, open=True),
    "gamma": Rule("float", 0.0, 1.0, open=True),
    "fbrl_gamma": Rule("float", 0.0, 1.0, open=True),
    "quantile_d": Rule("float", 0.0, 1.0, open=True),
    "quantile_mu": Rule("float", 0.0, 1.0, open=True),
}


def check_field(name: str, value):
    """``value`` checked by the rule of field ``name`` (as it is when the field has none).

    The one check of a setting, whether it comes from Python, a flag
    (``--trials``) or ``--set``.

    Examples
    --------
    >>> check_field("trials", 99999999999999999999)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: trials must be >= 1 and <= 100000; got 99999999999999999999
    """
    rule = RULES.get(name)
    return value if rule is None else rule.check(name, value)


#: Memory a result row takes while a run holds it (the row dict, its CSV line, the summary's share).
ROW_BYTES = 2_000


def check_rows(n_rows: int, what: str) -> None:
    """Refuse, before any work, a grid whose ``n_rows`` result rows would not fit in memory.

    Raises
    ------
    CapacityError
    """
    from factored_reco._memory import available_memory, format_bytes

    need = int(n_rows) * ROW_BYTES
    have = available_memory()
    if need > have:
        raise CapacityError(
            f"{what} gives {n_rows} result rows, about {format_bytes(need)} to hold "
            f"({ROW_BYTES} bytes each), but {format_bytes(have)} of memory is available (room "
            f"for about {have // ROW_BYTES} rows); use fewer trials, data sizes or agents"
        )


_TRUE = ("1", "true", "yes")
_FALSE = ("0", "false", "no")


class ExperimentConfig:
    """Mixin of experiment dataclasses (fields whose names start with ``_`` are private)."""

    def __post_init__(self):
        """Sequence fields as tuples, whatever the caller passed (``tuple[int, ...]``: numpy ints as ints; the rules refuse the rest)."""
        for f in dataclasses.fields(self):
            ann = f.type if isinstance(f.type, str) else str(f.type)
            if ann.startswith("tuple[") and ann.endswith(", ...]"):
                items = getattr(self, f.name)
                setattr(
                    self,
                    f.name,
                    tuple(int(n) if isinstance(n, numbers.Integral) else n for n in items)
                    if ann == "tuple[int, ...]"
                    else tuple(items),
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

    def check_fields(self) -> None:
        """Every field that has a rule (:data:`RULES`), checked by it.

        Raises
        ------
        ConfigError
        """
        for name in self.field_names():
            if name in RULES:
                check_field(name, getattr(self, name))

    def check_sweep(self, positive: Sequence[str], example: str = "1,5,10") -> None:
        """The checks every sweep needs: every field's rule, data sizes, positive counts, a seed >= 0.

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
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0; got {self.seed}")


def convert_field(cls, name: str, text: str):
    """Convert ``--set`` text for field ``name`` of dataclass ``cls`` by its annotation."""
    ann = {f.name: f.type for f in dataclasses.fields(cls)}[name]
    ann = ann if isinstance(ann, str) else getattr(ann, "__name__", str(ann))
    if name in RULES and ann in ("int", "float", "tuple[int, ...]"):
        return RULES[name].parse(name, text)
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
