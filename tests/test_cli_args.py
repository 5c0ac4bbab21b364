"""Command-line arguments are validated up front: exit 2, one line naming the allowed values, no traceback."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from factored_reco.cli import main

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data" / "datasets" / "ok_taxi.npz"
# a tiny grid, so that a check that is missing cannot start a long run
TINY = ["--trials", "1", "--trajectories", "1", "--episodes", "1", "--no-progress"]


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as exc:  # argparse exits; main() returns
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# (arguments, what the one line must say)
CASES = {
    "bad-subcommand": (
        ["bogus"],
        r"argument COMMAND: invalid choice: 'bogus' \(choose from 'check', 'collect', 'solve', 'experiment', 'learn-dbn', 'play', 'grid-taxi', 'demo'\)",
    ),
    "no-subcommand": ([], r"the following arguments are required: COMMAND"),
    "play-no-data": (["play", "taxi"], r"the following arguments are required: --data"),
    "play-bad-learn": (
        ["play", "taxi", "--data", str(DATA), "--learn", "always"],
        r"argument --learn: invalid choice: 'always' \(choose from 'answer', 'episode', 'none'\)",
    ),
    "play-episodes-zero": (
        ["play", "taxi", "--data", str(DATA), "--episodes", "0"],
        r"argument --episodes: expected an integer in 1\.\.10000000; got 0",
    ),
    "bad-format": (
        ["check", "taxi", "--data", str(DATA), "--format", "xml"],
        r"argument --format: invalid choice: 'xml' \(choose from 'md', 'json'\)",
    ),
    "bad-experiment": (
        ["experiment", "taxi-sunny"],
        r"experiment: error: 'taxi-sunny' is not one of the paper's experiments \(taxi, "
        r"taxi-rainy, navigation\), a model file, or a bundled model \(bundled: .*taxi.*\)",
    ),
    "negative-trials": (
        ["experiment", "taxi", "--trials", "-3"],
        r"argument --trials: expected an integer in 1\.\.1000000; got -3",
    ),
    "zero-trials": (
        ["experiment", "taxi", "--trials", "0"],
        r"argument --trials: expected an integer in 1\.\.1000000; got 0",
    ),
    "text-trials": (
        ["experiment", "taxi", "--trials", "many"],
        r"argument --trials: expected an integer in 1\.\.1000000; got 'many'",
    ),
    "trajectories-not-numbers": (
        ["experiment", "taxi", "--trajectories", "1,x,10"],
        r"argument --trajectories: expected comma-separated values, each an integer in 1\.\.10000000, such as 1,5,10; got '1,x,10'",
    ),
    "trajectories-zero": (
        ["experiment", "taxi", "--trajectories", "0,5"],
        r"argument --trajectories: expected comma-separated values, each an integer in 1\.\.10000000, such as 1,5,10; got '0,5'",
    ),
    "trajectories-empty": (
        ["experiment", "taxi", "--trajectories", ","],
        r"argument --trajectories: expected comma-separated values, each an integer in 1\.\.10000000, such as 1,5,10; got ','",
    ),
    "trajectories-twice": (
        [
            "experiment",
            "taxi",
            "--trajectories",
            "5,5",
            "--trials",
            "1",
            "--episodes",
            "1",
            "--no-progress",
        ],
        r"trajectories lists a size twice: \[5, 5\]",
    ),
    "gamma-above-one": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "1.5",
        ],
        r"argument --gamma: expected a number in \(0, 1\); got 1\.5",
    ),
    "gamma-one": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "1",
        ],
        r"argument --gamma: expected a number in \(0, 1\); got 1(\.0)?",
    ),
    "gamma-zero": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "0",
        ],
        r"argument --gamma: expected a number in \(0, 1\); got 0(\.0)?",
    ),
    "gamma-nan": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "nan",
        ],
        r"argument --gamma: expected a number in \(0, 1\); got 'nan'",
    ),
    "gamma-text": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "high",
        ],
        r"argument --gamma: expected a number in \(0, 1\); got 'high'",
    ),
    "bad-method": (
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--method",
            "fast",
        ],
        r"argument --method: invalid choice: 'fast' \(choose from 'auto', 'bfs', 'vi'\)",
    ),
    "unknown-abstraction": (
        ["solve", "taxi", "--data", str(DATA), "--abstraction", "xz", "-o", "r.npz"],
        r"unknown abstraction 'xz' \(declared: y, xy, xyp; or give a list of variables\)",
    ),
    "solve-missing-arguments": (
        ["solve", "taxi"],
        r"the following arguments are required: --data, --abstraction, -o/--output",
    ),
    "bad-backend": (
        ["experiment", "taxi", "--backend", "spark"],
        r"argument --backend: invalid choice: 'spark' \(choose from 'auto', 'fork', 'loky', 'threading', 'dask'\)",
    ),
    "n-jobs-zero": (
        ["experiment", "taxi", "--n-jobs", "0", *TINY],
        r"argument --n-jobs: expected an integer in -1\.\.4096 except 0 \(-1: all cores\); got 0",
    ),
    "n-jobs-text": (
        ["experiment", "taxi", "--n-jobs", "all", *TINY],
        r"argument --n-jobs: expected an integer in -1\.\.4096 except 0 \(-1: all cores\); got 'all'",
    ),
    "set-unknown-field": (
        ["experiment", "taxi", "--set", "trails=3", *TINY],
        r"--set 'trails=3': expected FIELD=VALUE with FIELD one of: trajectories, trials, episodes, gamma_o, seed, ",
    ),
    "set-bad-value": (
        ["experiment", "taxi", "--set", "trials=abc", *TINY],
        r"--set trials=abc: expected an integer in 1\.\.1000000; got 'abc'",
    ),
    "set-gamma-out-of-range": (
        ["experiment", "taxi", "--set", "gamma_o=2", *TINY],
        r"--set gamma_o=2: expected a number in \(0, 1\); got 2",
    ),
    "negative-seed": (
        ["collect", "taxi", "--trajectories", "3", "--seed", "-1", "-o", "x.npz"],
        r"argument --seed: expected an integer in 0\.\.4294967295; got -1",
    ),
    "collect-zero-trajectories": (
        ["collect", "taxi", "--trajectories", "0", "-o", "x.npz"],
        r"argument --trajectories: expected an integer in 1\.\.10000000; got 0",
    ),
    "bad-start": (
        ["collect", "taxi", "--trajectories", "3", "--start", "random", "-o", "x.npz"],
        r"argument --start: invalid choice: 'random' \(choose from 'reset', 'uniform'\)",
    ),
    "unknown-model": (
        ["solve", "taksi", "--data", str(DATA), "--abstraction", "xy", "-o", "r.npz"],
        r"taksi: no such model file, and no bundled model of that name \(bundled: .*taxi",
    ),
}


@pytest.mark.parametrize("name", list(CASES), ids=list(CASES))
def test_bad_arguments(name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written, but if it were, it lands here
    args, message = CASES[name]
    if args[:2] == ["experiment", "taxi"]:
        args = [*args, "--out", str(tmp_path / "out")]
    code, out, err = run_cli(args, capsys)
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and out == ""
    assert lines[0].startswith("factored-reco")
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "out" / "results.csv").exists()
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    "args",
    [
        ["bogus"],
        [
            "solve",
            "taxi",
            "--data",
            str(DATA),
            "--abstraction",
            "xy",
            "-o",
            "r.npz",
            "--gamma",
            "2",
        ],
    ],
    ids=["bad-subcommand", "gamma"],
)
def test_bad_arguments_subprocess(args, tmp_path):
    """The installed entry point behaves the same (no usage dump, no traceback)."""
    proc = subprocess.run(
        [sys.executable, "-m", "factored_reco", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr
    assert "(see factored-reco" in proc.stderr and proc.stdout == ""


def test_help_exits_zero(capsys):
    code, out, _ = run_cli(["solve", "--help"], capsys)
    assert code == 0 and "--abstraction" in out
