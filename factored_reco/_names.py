"""Name rules and escaping for messages.

Names of variables, actions, abstractions and value labels appear in TOML
keys, CSV headers, command-line lists (``--abstraction y,x``,
``--context passenger=R``), file names (``reco_<abstraction>``) and error
messages, so every one of them must survive each of these round trips. The
rules (``docs/robustness.md``, "Names"):

- a name is a non-empty string of printable characters (``str.isprintable``:
  no control characters, no line breaks; spaces and non-ASCII letters are fine);
- no leading or trailing whitespace;
- no ``,`` and no ``=`` (the command line splits lists on them).

Error messages show names with :func:`quote` (``repr``-like escaping), and
:func:`one_line` escapes whatever else a message holds (a path with a line
break, say), so a message is always one line without terminal control codes.

Examples
--------
>>> name_problem("xy"), name_problem(" x"), name_problem("a,b")
(None, 'has leading or trailing whitespace', "contains ','")
>>> quote("red\\x1b[31m")
"'red\\\\x1b[31m'"
>>> one_line("two\\nlines")
'two\\\\nlines'
"""

from __future__ import annotations

__all__ = ["name_problem", "quote", "one_line", "FORBIDDEN_CHARACTERS"]

#: Characters a name may not contain (besides control characters).
FORBIDDEN_CHARACTERS = (",", "=")


def name_problem(name) -> str | None:
    """What is wrong with ``name`` under the name rules, or ``None`` when it is fine."""
    if not isinstance(name, str):
        return f"is a {type(name).__name__}, not a string"
    if not name:
        return "is empty"
    if name != name.strip():
        return "has leading or trailing whitespace"
    if not name.isprintable():
        bad = next(c for c in name if not c.isprintable())
        return f"contains the control or non-printable character {bad!r}"
    for c in FORBIDDEN_CHARACTERS:
        if c in name:
            return f"contains {c!r}"
    return None


def quote(name) -> str:
    """A name for a message: ``repr`` of a string (control characters escaped)."""
    return repr(name) if isinstance(name, str) else repr(str(name))


def one_line(text: str) -> str:
    """``text`` with every non-printable character escaped as ``repr`` would."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
