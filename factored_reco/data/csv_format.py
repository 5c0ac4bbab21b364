"""The CSV form of a data set: its columns, the writer, and a reader that names the bad line.

:meth:`Dataset.to_csv <factored_reco.data.dataset.Dataset.to_csv>` and
:meth:`Dataset.from_csv <factored_reco.data.dataset.Dataset.from_csv>` call
:func:`write_csv` and :func:`read_csv`: one row per transition, the
variables' value indices (or values), the action, the next state's values,
then the optional columns (:data:`OPTIONAL_COLUMNS`). The field parsers read
integers, floats and booleans strictly (no Python literal forms beyond the
documented ones) and name the line and column of a bad field.
"""

from __future__ import annotations

import csv
import io
import re

import numpy as np

from factored_reco.data.npz import MAX_ROWS
from factored_reco.exceptions import DatasetError

#: Optional CSV columns, in the order they are written: (column, Dataset attribute, kind).
OPTIONAL_COLUMNS = (
    ("reward", "rewards", "float"),
    ("terminated", "terminated", "bool"),
    ("failed", "failed", "bool"),
    ("episode", "episode", "int"),
    ("supervised", "supervised", "bool"),
    ("explored", "explored", "bool"),
)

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


def csv_header(data) -> list[str]:
    """The CSV columns :func:`write_csv` writes for ``data`` (``action_name`` holds action names)."""
    names = list(data.model.variable_names)
    header = names + ["action_name"] + [f"next_{n}" for n in names]
    for col, attr, _ in OPTIONAL_COLUMNS:
        if col == "episode" or getattr(data, attr) is not None:
            header.append(col)
    return header


def write_csv(data) -> str:
    """A data set as CSV text: value indices (or values), action names, the optional columns."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_header(data))
    fmt = (lambda v: str(int(v))) if data.model.is_discrete else (lambda v: repr(float(v)))
    names = data.model.actions
    fields = {"float": lambda v: repr(float(v)), "bool": lambda v: "1" if v else "0"}
    fields["int"] = lambda v: str(int(v))
    optional = [
        (getattr(data, attr), fields[kind])
        for col, attr, kind in OPTIONAL_COLUMNS
        if col == "episode" or getattr(data, attr) is not None
    ]
    for t in range(len(data)):
        row = (
            [fmt(v) for v in data.states[t]]
            + [names[int(data.actions[t])]]
            + [fmt(v) for v in data.next_states[t]]
        )
        row += [f(arr[t]) for arr, f in optional]
        w.writerow(row)
    return buf.getvalue()


def read_csv(cls, text: str, model, source: str = "<csv>"):
    """Parse CSV text into ``cls`` (:class:`~factored_reco.data.dataset.Dataset`) of ``model``.

    See :meth:`Dataset.from_csv <factored_reco.data.dataset.Dataset.from_csv>`.
    """
    reader = csv.reader(io.StringIO(text, newline=""))
    records: list[tuple[int, list[str]]] = []  # (first line of the record, fields)
    line = 1
    try:
        for fields in reader:
            records.append((line, fields))
            line = reader.line_num + 1
    except csv.Error as exc:
        raise DatasetError(f"{source}: line {line}: not valid CSV ({exc})") from None
    if not records:
        raise DatasetError(f"{source}: empty CSV file; the first line must be the header")
    header = [h.strip(_BLANKS) for h in records[0][1]]
    names = list(model.variable_names)
    action_cols = [h for h in _ACTION_COLUMNS if h in header]
    action_col = action_cols[0] if len(action_cols) == 1 else "action"
    required = names + [action_col] + [f"next_{n}" for n in names]
    optional = [c for c, _, _ in OPTIONAL_COLUMNS]
    if len(action_cols) > 1:
        raise DatasetError(
            f"{source}: line 1: columns {' and '.join(action_cols)} both give the action; keep one"
        )
    for h in header:
        if h not in required + optional:
            raise DatasetError(
                f"{source}: line 1: unknown column {h!r} (columns: {', '.join(required)}, "
                f"optional {', '.join(optional)}); the action column may instead be "
                "action_name (names) or action_index (indices)"
            )
    for h in required:
        if h not in header:
            raise DatasetError(
                f"{source}: line 1: missing column {h!r} (required: {', '.join(required)})"
            )
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise DatasetError(f"{source}: line 1: column {dup!r} appears twice")
    body = [(n, r) for n, r in records[1:] if r and any(c.strip(_BLANKS) for c in r)]
    if len(body) > MAX_ROWS:
        raise DatasetError(f"{source}: {len(body)} rows; at most {MAX_ROWS} can be read")
    for n, r in body:
        if len(r) != len(header):
            raise DatasetError(f"{source}: line {n}: {len(r)} fields, the header has {len(header)}")
    lines = [n for n, _ in body]
    col = {h: i for i, h in enumerate(header)}
    converters = _converters(model)

    def column(h: str, kind: str) -> np.ndarray:
        convert, dtype, expect = converters[kind]
        j = col[h]
        out = []
        for n, r in body:
            v = r[j].strip(_BLANKS)
            try:
                out.append(convert(v))
            except (ValueError, KeyError):
                raise DatasetError(
                    f"{source}: line {n}, column {h}: {v[:100]!r} is not {expect}"
                ) from None
            except _Ambiguous as exc:
                raise DatasetError(f"{source}: line {n}, column {h}: {exc}") from None
        return np.array(out, dtype=dtype)

    vkind = "int" if model.is_discrete else "float"
    k = len(names)
    if body:
        states = np.stack([column(n, vkind) for n in names], axis=1)
        nxt = np.stack([column(f"next_{n}", vkind) for n in names], axis=1)
    else:
        dt = np.int64 if model.is_discrete else np.float64
        states, nxt = np.empty((0, k), dtype=dt), np.empty((0, k), dtype=dt)
    extra = {attr: column(c, kind) if c in col else None for c, attr, kind in OPTIONAL_COLUMNS}
    try:
        return cls(model, states, column(action_col, action_col), nxt, **extra, source=source)
    except DatasetError as exc:
        # arrays report rows; a CSV reader wants the line too
        raise DatasetError(_with_csv_line(str(exc), lines)) from None


def _converters(model) -> dict:
    """Per column kind: ``(parse, dtype, what is expected)`` for :func:`read_csv`."""
    by_name = {a: i for i, a in enumerate(model.actions)}
    action_list = ", ".join(model.actions)

    def action_index(v: str) -> int:
        i = _parse_int(v)
        if not 0 <= i < model.n_actions:
            raise ValueError(v)
        return i

    def action_any(v: str) -> int:
        named = by_name.get(v)
        try:
            indexed = action_index(v)
        except ValueError:
            indexed = None
        if named is not None and indexed is not None and named != indexed:
            raise _Ambiguous(
                f"{v!r} is the name of action {named} and the index of action {indexed} "
                f"({model.actions[indexed]}); name the column action_name (names) or "
                "action_index (indices)"
            )
        if named is None and indexed is None:
            raise ValueError(v)
        return named if named is not None else indexed

    return {
        "int": (_parse_int, np.int64, "an integer (ASCII digits)"),
        "float": (_parse_float, np.float64, "a number"),
        "bool": (_parse_bool, bool, "0/1 or true/false"),
        "action_name": (lambda v: by_name[v], np.int64, f"an action name ({action_list})"),
        "action_index": (
            action_index,
            np.int64,
            f"an action index 0..{model.n_actions - 1} ({action_list})",
        ),
        "action": (action_any, np.int64, f"an action index or name ({action_list})"),
    }
