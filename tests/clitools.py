"""Helpers of the command-line tests: a real subprocess, the command in process, and the
one-line error contract."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from factored_reco.cli import main

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")


def cli(*args: str, cwd=None, user=None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m factored_reco ARGS`` as a real subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "factored_reco", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd or ROOT,
        env=ENV,
        user=user,
    )


def one_error_line(stderr: str, command: str) -> str:
    """The contract for bad input: exactly one line, no traceback, printable."""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"factored-reco {command}: error: "), stderr
    assert "Traceback" not in stderr and lines[0].isprintable(), stderr
    return lines[0]


def in_process(capsys, *args: str) -> tuple[int, str, str]:
    """Run ``factored-reco ARGS`` in this process: (exit code, stdout, stderr)."""
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err
