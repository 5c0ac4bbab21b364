"""What the fuzzers share: the outcome of a case, a tally per surface, and hostile values.

Every fuzz case ends in one of :data:`OUTCOMES`. A fuzzer records each case in a
:class:`Tally` and asserts at the end that none was a traceback, a wrong answer,
a hang or lost data (with the seed, case and mutation of the first few, so that
``FR_FUZZ_SEED`` replays them). With ``FR_FUZZ_TALLY=FILE`` each tally is also
appended to ``FILE`` as one JSON line (surface, seed, counts), the numbers a
robustness report quotes.
"""

from __future__ import annotations

import json
import os
import signal
import stat
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from factored_reco._names import one_line

#: How a fuzz case ends.
OUTCOMES = ("clean error", "right answer", "traceback", "wrong answer", "hang", "data loss")
#: The outcomes a fuzzer fails on.
BAD = ("traceback", "wrong answer", "hang", "data loss")

SEED = int(os.environ.get("FR_FUZZ_SEED", "0"))


class Tally:
    """The outcomes of one fuzzer's cases.

    Examples
    --------
    >>> t = Tally("demo")
    >>> t.add("clean error", "case 0"); t.add("right answer", "case 1")
    >>> t.counts["clean error"], t.bad
    (1, [])
    """

    def __init__(self, surface: str, seed: int = SEED):
        self.surface, self.seed = surface, seed
        self.counts: Counter = Counter()
        self.bad: list[tuple[str, str, str]] = []

    def add(self, outcome: str, case: str, detail: str = "") -> None:
        if outcome not in OUTCOMES:
            raise ValueError(f"unknown outcome {outcome!r}")
        self.counts[outcome] += 1
        if outcome in BAD:
            self.bad.append((outcome, case, detail))

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def report(self) -> dict:
        return {
            "surface": self.surface,
            "seed": self.seed,
            "cases": self.total,
            **{o: self.counts[o] for o in OUTCOMES},
        }

    def check(self, *, at_least: dict | None = None) -> None:
        """Write the tally (``FR_FUZZ_TALLY``) and fail on any bad outcome.

        ``at_least``: outcomes each generator must reach (so a fuzzer that
        stopped reaching one is noticed).
        """
        path = os.environ.get("FR_FUZZ_TALLY")
        if path:
            with open(path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(self.report()) + "\n")
        lines = [f"{o}: {c} [{d}]" for o, c, d in self.bad[:8]]
        assert not self.bad, (
            f"{self.surface} (seed {self.seed}): {len(self.bad)} bad of {self.total}: "
            + " | ".join(lines)
        )
        for outcome, n in (at_least or {}).items():
            assert self.counts[outcome] >= n, (self.surface, dict(self.counts))


def snapshot(folder: Path) -> dict[str, tuple]:
    """Every entry under ``folder``: (type, size, mtime) by relative path (links not followed)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            out[str(p.relative_to(folder))] = (
                stat.S_IFMT(st.st_mode),
                st.st_size,
                st.st_mtime_ns if not stat.S_ISDIR(st.st_mode) else 0,
            )
    return out


def contents(paths) -> dict[str, bytes]:
    """The bytes of each existing regular file of ``paths``."""
    return {str(p): Path(p).read_bytes() for p in paths if Path(p).is_file()}


def one_line_error(err: str, command: str) -> bool:
    """``err`` is the contract's one printable line ``factored-reco COMMAND: error: ...``."""
    lines = err.splitlines()
    return (
        len(lines) == 1
        and lines[0].startswith(f"factored-reco {command}: error: ")
        and lines[0].isprintable()
        and "Traceback" not in err
    )


def names(err: str, what) -> bool:
    """Whether the error line names ``what`` (as the messages quote it)."""
    return one_line(str(what)) in err


class Hang(Exception):
    """A case ran past its time limit."""


@contextmanager
def time_limit(seconds: float):
    """Raise :class:`Hang` in this (main) thread after ``seconds`` (SIGALRM)."""

    def expire(signum, frame):
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


#: Text a hostile or careless user types where a number belongs.
HOSTILE_NUMBERS = [
    "0", "-1", "1", "+3", "007", "1_0", "10.0", "1e3", "2.5", "-0", " 5", "5 ", "", "nan",
    "inf", "-inf", "1e400", "1e-320", "5e-324", "99999999999999999999", "9" * 5000,
    "\u0663", "\uff13", "\u00b2", "0x10", "1,000", "--2", "+-1", "1\x00", "true", "one",
    "1e", ".5", "5.", "-1e-3", "0.5", "0.999999999", "1.0000001", "4294967295", "4294967296",
    "10000000", "10000001", "1000000", "1000001", "-2",
]  # fmt: skip


def hostile_numbers(rng: np.random.Generator, n: int) -> list[str]:
    """``n`` texts: every :data:`HOSTILE_NUMBERS` entry once, then random draws and numbers."""
    out = list(HOSTILE_NUMBERS)
    while len(out) < n:
        kind = int(rng.integers(3))
        if kind == 0:
            out.append(HOSTILE_NUMBERS[int(rng.integers(len(HOSTILE_NUMBERS)))])
        elif kind == 1:
            out.append(str(int(rng.integers(-10, 10 ** int(rng.integers(1, 18))))))
        else:
            out.append(repr(float(rng.normal(0, 10 ** float(rng.uniform(-6, 6))))))
    return out[:n]
