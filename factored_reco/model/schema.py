"""The model-file schema: a parsed TOML document checked key by key (``docs/model-format.md``).

:func:`validate` checks every table, key and value of a model file's
document and returns the fields of a
:class:`~factored_reco.model.factored_model.FactoredModel` as plain values (each variable a
dict, the DBN built). Every error is a
:class:`~factored_reco.exceptions.ModelFileError` naming the file, the TOML
key path, what was found and what is allowed.

Examples
--------
>>> fields = validate({"variables": {"a": {"size": 2}}, "actions": {"names": ["go"]}}, "m.toml")
>>> fields["name"], fields["variables"], fields["dbn"]
('m', ({'name': 'a', 'values': (0, 1), 'weight': 1.0},), None)
>>> validate({"variables": {"a": {"size": 0}}, "actions": {"names": ["go"]}}, "m.toml")
Traceback (most recent call last):
...
factored_reco.exceptions.ModelFileError: m.toml: [variables] a: size must be a positive integer; got 0 (an empty domain)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import tomllib

from factored_reco._names import name_problem, quote
from factored_reco.exceptions import ModelFileError
from factored_reco.model.dbn import ALWAYS, DBN, END_NODES
from factored_reco.model.failure import FAILURE_KEYS, FailureRule

__all__ = ["validate", "parse_toml", "NAME_RULES", "MAX_DOMAIN_SIZE", "MAX_STATES"]

_TOP_TABLES = ("model", "variables", "actions", "dbn", "failure", "abstractions")
_MODEL_KEYS = ("name", "description", "env", "env_kwargs", "grid")
_DISCRETE_KEYS = ("size", "values")
_CONTINUOUS_KEYS = ("low", "high", "weight")
#: Largest domain of one discrete variable (its values are held as a tuple).
MAX_DOMAIN_SIZE = 1_000_000
#: Tabular models index their ground states with int64 ids.
MAX_STATES = 2**62
_DBN_KEYS = ("default", "action", "ends", "reward", "terminal", "failure")
#: Keys of ``[dbn]`` and ``[dbn.ends.ACTION]`` naming end nodes, whose parents they give.
_END_KEYS = END_NODES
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


def parse_toml(text: str, source: str) -> dict:
    """``tomllib.loads`` with every failure (syntax, nesting too deep) as a ModelFileError."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ModelFileError(
            f"{source}: not valid for a model file: nested too deep for the TOML parser"
        ) from None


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


def _parse_variable(source: str, name: str, spec: Any) -> dict:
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
        weight = _weight(source, key, name, spec)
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
            return {"name": name, "values": tuple(range(size)), "weight": weight}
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
        if (dup := _first_twice(values)) is not None:
            raise _err(source, key, f"{name}: values name {dup!r} twice")
        return {"name": name, "values": tuple(values), "weight": weight}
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
    return {"name": name, "low": low, "high": high, "weight": _weight(source, key, name, spec)}


def _weight(source: str, key: str, name: str, spec: dict) -> float:
    """Variable ``name``'s distance ``weight`` (default 1), a finite number >= 0."""
    w = spec.get("weight", 1.0)
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
        raise _err(source, key, f"{name}: weight must be a finite number >= 0; got {w!r}")
    return float(w)


def _first_twice(items: list):
    """The first item of ``items`` that stands in it twice, else None.

    >>> _first_twice(["a", "b", "a"]), _first_twice([1, 2])
    ('a', None)
    """
    return next((v for v in items if items.count(v) > 1), None)


def _parse_abstractions(source: str, table: Any, var_names: tuple) -> dict[str, tuple[str, ...]]:
    """The ``[abstractions]`` table: each name's kept variables, in the model's order."""

    abs_table = _expect_table(source, "abstractions", table)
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
        if (dup := _first_twice(vars_)) is not None:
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
    return abstractions


def _parse_env_kwargs(source: str, meta: dict) -> dict:
    """``[model] env_kwargs``: keyword arguments for ``gymnasium.make`` (strings, numbers, booleans)."""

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
    return env_kwargs


def _parse_grid(source: str, meta: dict, variables: tuple, var_names: tuple) -> tuple | None:
    """``[model] grid``: the [row, column] variables of a grid domain's plots, or ``None``."""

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
            if "values" not in variables[var_names.index(gv)]:
                raise _err(source, "model", f"grid: {gv!r} must be a discrete variable")
        if g[0] == g[1]:
            raise _err(source, "model", f"grid: needs two different variables; got {g!r}")
        grid = tuple(g)
    return grid


def validate(data: Any, source: str) -> dict:
    """Check a parsed model document and return its normalised parts (``ModelFileError`` naming the key)."""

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
                "model, dbn, failure, abstractions)"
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
    var_names = tuple(v["name"] for v in variables)
    for n in var_names:
        # these are the data set's own CSV columns (see Dataset.to_csv)
        if n in _RESERVED_NAMES or (n.startswith("next_") and n[5:] in var_names):
            raise _err(
                source,
                "variables",
                f"{n!r} is reserved for a data set column; rename the variable "
                f"(reserved: {', '.join(_RESERVED_NAMES)}, and next_<variable>)",
            )
    if all("values" in v for v in variables):
        n_states = math.prod(len(v["values"]) for v in variables)
        if n_states >= MAX_STATES:
            sizes = ", ".join(f"{v['name']}={len(v['values'])}" for v in variables)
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

    failure = _parse_failure(source, data["failure"]) if "failure" in data else None
    dbn = _parse_dbn(source, data["dbn"], var_names, actions, failure) if "dbn" in data else None

    abstractions = _parse_abstractions(source, data.get("abstractions", {}), var_names)

    env_kwargs = _parse_env_kwargs(source, meta)
    grid = _parse_grid(source, meta, variables, var_names)

    return {
        "name": name,
        "variables": variables,
        "actions": actions,
        "dbn": dbn,
        "failure": failure,
        "abstractions": abstractions,
        "description": meta.get("description", ""),
        "env": meta.get("env", ""),
        "grid": grid,
        "env_kwargs": dict(env_kwargs),
        "source": source,
    }


def _parse_failure(source: str, table: Any) -> FailureRule:
    """The ``[failure]`` table: ``reward_below``, ``end_reward_below`` (finite numbers), ``every_end``.

    >>> _parse_failure("m.toml", {"reward_below": -50})
    FailureRule(reward_below=-50.0, end_reward_below=None, every_end=False)
    >>> _parse_failure("m.toml", {"reward_below": "low"})
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ModelFileError: m.toml: [failure] reward_below must be a finite number (a step whose reward is below it is a failure); got string 'low'
    """
    table = _expect_table(source, "failure", table)
    _check_unknown(source, "failure", table, FAILURE_KEYS)
    meaning = {
        "reward_below": "a step whose reward is below it is a failure",
        "end_reward_below": "an episode end whose reward is below it is a failure",
    }
    for key, what in meaning.items():
        if key not in table:
            continue
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _err(
                source,
                "failure",
                f"{key} must be a finite number ({what}); got {_type_name(v)} {v!r}",
            )
    if "every_end" in table and not isinstance(table["every_end"], bool):
        v = table["every_end"]
        raise _err(
            source,
            "failure",
            f"every_end must be true or false (true: every episode end is a failure); got "
            f"{_type_name(v)} {v!r}",
        )
    return FailureRule.from_table(table)


def _parse_dbn(
    source: str, table: Any, var_names: tuple, actions: tuple, failure: FailureRule | None = None
) -> DBN:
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
    top: dict[str, tuple[str, ...] | str | None] = {}
    for node in _END_KEYS:
        top[node] = (
            _end_parents(source, "dbn", node, dbn_table[node], var_names)
            if node in dbn_table
            else None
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
            node: _end_parents(source, key, node, table[node], var_names)
            for node in _END_KEYS
            if node in table
        }
    step_failures = failure is not None and failure.fires_on_steps
    dbn = DBN(
        var_names,
        actions,
        default,
        overrides,
        top["reward"],
        top["terminal"],
        top["failure"],
        ends,
        step_failures=step_failures,
    )
    for act, table in ends.items():
        if (
            table.get("failure")
            and not dbn.terminal_parents(act)
            and not dbn.ends_always(act)
            and not step_failures
        ):
            where = f"[dbn.ends.{act}] terminal" if "terminal" in table else "[dbn] terminal"
            raise _err(
                source,
                f"dbn.ends.{act}",
                f"failure: {where} = [] says {act} never ends an episode, and the model's "
                "failures are episode ends (no [failure] reward_below), so a failure cannot "
                f"happen under {act}; declare [failure] reward_below = R when a step that does "
                f"not end the episode can fail, give the parents of {act}'s episode end in "
                f"[dbn.ends.{act}] terminal, or drop failure",
            )

    return dbn


def _end_parents(source: str, key: str, node: str, parents: Any, var_names: tuple[str, ...]):
    """An end node's parents; the episode end may also be ``"always"`` (the action always ends)."""
    if node == "terminal" and parents == ALWAYS:
        return ALWAYS
    if node == "terminal" and isinstance(parents, str):
        raise _err(
            source,
            key,
            f'{node}: parents must be an array of variable names, or "always" (the action always '
            f"ends the episode); got string {parents!r}",
        )
    return _parents(source, key, node, parents, var_names)


def _end_key_hint(key: str, action: str | None) -> str:
    """For a DBN key named like an end node: where that node's parents go."""
    if key not in _END_KEYS:
        return ""
    what = {"reward": "the reward", "terminal": "the episode end", "failure": "a failure"}[key]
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
