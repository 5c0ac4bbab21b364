"""The CSV form of a data set: field parsers that say which line and column is wrong.

:meth:`Dataset.from_csv <factored_reco.data.dataset.Dataset.from_csv>` reads one
row per transition; these helpers parse integers, floats and booleans
strictly (no Python literal forms beyond the documented ones) and name the
line of a bad field.
"""

from __future__ import annotations

import re

import numpy as np

_INT64 = np.iinfo(np.int64)
_BLANKS = " \t\r\n"


_ACTION_COLUMNS = ("action", "action_name", "action_index")


_INT_RE = re.compile(r"[+-]?[0-9]{1,19}", re.ASCII)


_FLOAT_RE = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)",
    re.ASCII | re.IGNORECASE,
)


class _Ambiguous(Exception):
    """A CSV action entry that names one action and indexes another."""


def _parse_int(v: str) -> int:
    if not _INT_RE.fullmatch(v):
        raise ValueError(v)
    i = int(v)
    if not _INT64.min <= i <= _INT64.max:
        raise ValueError(v)
    return i


def _parse_float(v: str) -> float:
    if len(v) > 400 or not _FLOAT_RE.fullmatch(v):
        raise ValueError(v)
    return float(v)


def _with_csv_line(msg: str, lines: list[int]) -> str:
    """Add the CSV line to an array-row message (``states[3, 1]`` -> ``line 5``)."""
    m = re.search(r"\b[a-z_]+\[(\d+)[,\]]", msg)
    if m is None:
        return msg
    row = int(m.group(1))
    if row >= len(lines):
        return msg
    return msg.replace(m.group(0), f"line {lines[row]}: {m.group(0)}", 1)


def _parse_bool(v: str) -> bool:
    low = v.lower()
    if low in ("1", "true"):
        return True
    if low in ("0", "false"):
        return False
    raise ValueError(v)
