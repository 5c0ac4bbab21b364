"""The model-file writer: a model's TOML structure (a dict) as TOML text.

:func:`dumps` writes the tables of a model file in the schema's order
(``[model]``, ``[variables]``, ``[actions]``, ``[failure]``, the ``[dbn]`` tables,
``[abstractions]``), with optional comment lines; ``tomllib`` reads it back.
Keys that are not bare TOML keys are quoted, strings escaped.

Examples
--------
>>> print(dumps({"model": {"name": "m"}, "variables": {"a b": {"size": 2}},
...              "actions": {"names": ["go"]}}, comments={("", None): ["generated"]}))
# generated
<BLANKLINE>
[model]
name = "m"
<BLANKLINE>
[variables]
"a b" = { size = 2 }
<BLANKLINE>
[actions]
names = ["go"]
<BLANKLINE>
"""

from __future__ import annotations

from typing import Any

import numpy as np

from factored_reco.exceptions import ParameterError
from factored_reco.model.dbn import END_NODES

__all__ = ["dumps"]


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
    raise ParameterError(
        f"cannot write {type(v).__name__} {v!r} to TOML (allowed: booleans, numbers, strings, arrays, tables)"
    )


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


def dumps(doc: dict, comments: dict | None = None) -> str:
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
    for name in ("model", "variables", "actions", "failure"):
        if name in doc:
            table(name, name, doc[name].items())
    dbn = doc.get("dbn")
    if dbn is not None:
        table("dbn", "dbn", [(k, dbn[k]) for k in END_NODES if k in dbn])
        table("dbn.default", "dbn.default", dbn["default"].items())
        for act, t in dbn.get("action", {}).items():
            table(f"dbn.action.{act}", f"dbn.action.{_toml_key(act)}", t.items())
        for act, t in dbn.get("ends", {}).items():
            table(f"dbn.ends.{act}", f"dbn.ends.{_toml_key(act)}", t.items())
    if doc.get("abstractions"):
        table("abstractions", "abstractions", doc["abstractions"].items())
    return "\n".join(lines)
