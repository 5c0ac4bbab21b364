"""The experiment runner: byte-identical results, resumable after a kill (factored_reco.experiments.runner).

A run killed with SIGKILL mid-way and restarted with the same output folder
must skip the tasks whose parts were written, and end with the same
``results.csv`` as a run that was never interrupted; the same tasks and seeds
give the same bytes whatever ``n_jobs``. The last tests do the same through
``factored-reco experiment taxi`` on a tiny grid.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from factored_reco.exceptions import ConfigError
from factored_reco.experiments.runner import (
    CONFIG_FILE,
    PARTS_DIR,
    check_run_config,
    read_results_csv,
    run_tasks,
    task_key,
    task_seed,
)

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")

TASKS = [{"n": n, "trial": t} for n in (1, 5, 10) for t in range(4)]


def noisy_task(task: dict) -> list[dict]:
    """Rows whose values depend only on the task's own seed (floats that need repr to round-trip)."""
    rng = np.random.default_rng(task_seed(7, task["n"], task["trial"]))
    return [
        {
            "n": task["n"],
            "trial": task["trial"],
            "agent": agent,
            "x": float(rng.normal()),
            "k": int(rng.integers(1000)),
        }
        for agent in ("a", "b")
    ]


SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    import numpy as np
    from factored_reco.experiments.runner import run_tasks, task_seed

    out, calls, delay, n_jobs = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])

    def fn(task):
        # one file per call, so the test can count how often each task ran
        (calls / f"{task['n']}-{task['trial']}-{os.getpid()}-{time.perf_counter_ns()}").touch()
        time.sleep(delay)
        rng = np.random.default_rng(task_seed(7, task["n"], task["trial"]))
        return [{"n": task["n"], "trial": task["trial"], "agent": agent, "x": float(rng.normal()),
                 "k": int(rng.integers(1000))} for agent in ("a", "b")]

    tasks = [{"n": n, "trial": t} for n in (1, 5, 10) for t in range(4)]
    run_tasks(fn, tasks, out_dir=out, n_jobs=n_jobs, progress=False)
    """
)


def _parts(out: Path) -> list[Path]:
    return sorted((out / PARTS_DIR).glob("*.json")) if (out / PARTS_DIR).is_dir() else []


def _calls(calls: Path) -> list[str]:
    return sorted("-".join(p.name.split("-")[:2]) for p in calls.iterdir())


def _start(script: Path, out: Path, calls: Path, delay: float, n_jobs: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(script), str(out), str(calls), str(delay), str(n_jobs)],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _kill_after_parts(
    proc: subprocess.Popen, out: Path, n_parts: int, timeout: float = 60.0
) -> None:
    """SIGKILL the run (and its workers) once ``n_parts`` parts are written."""
    deadline = time.monotonic() + timeout
    while len(_parts(out)) < n_parts:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "the run wrote no parts in time"
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def script(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("runner") / "run.py"
    path.write_text(SCRIPT)
    return path


@pytest.fixture(scope="module")
def uninterrupted(script, tmp_path_factory) -> bytes:
    """results.csv of the script run start to end, no delay."""
    base = tmp_path_factory.mktemp("uninterrupted")
    (base / "calls").mkdir()
    proc = subprocess.run(
        [sys.executable, str(script), str(base / "out"), str(base / "calls"), "0", "1"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert len(_calls(base / "calls")) == len(TASKS)
    return (base / "out" / "results.csv").read_bytes()


# ------------------------------------------------------------------ determinism


def test_same_tasks_same_bytes_across_runs_and_n_jobs(tmp_path, uninterrupted):
    a = run_tasks(noisy_task, TASKS, out_dir=tmp_path / "a", n_jobs=1, progress=False)
    b = run_tasks(noisy_task, TASKS, out_dir=tmp_path / "b", n_jobs=2, progress=False)
    c = run_tasks(noisy_task, TASKS, out_dir=tmp_path / "c", n_jobs=1, progress=False)
    data = [(tmp_path / d / "results.csv").read_bytes() for d in "abc"]
    assert data[0] == data[1] == data[2]
    assert a == b == c
    assert data[0] == uninterrupted  # the script's subprocess run, too
    # rows in task order, floats exactly as computed
    rows = read_results_csv(tmp_path / "a" / "results.csv")
    assert [(r["n"], r["trial"]) for r in rows[::2]] == [(t["n"], t["trial"]) for t in TASKS]
    assert [r["x"] for r in rows] == [r["x"] for r in a]


def test_finished_tasks_are_not_run_again(tmp_path):
    calls = []

    def counted(task):
        calls.append(task_key(task))
        return noisy_task(task)

    run_tasks(counted, TASKS[:5], out_dir=tmp_path, progress=False)
    first = (tmp_path / "results.csv").read_bytes()
    run_tasks(counted, TASKS, out_dir=tmp_path, progress=False)
    assert sorted(calls) == sorted(task_key(t) for t in TASKS)  # every task exactly once
    run_tasks(counted, TASKS[:5], out_dir=tmp_path, progress=False)
    assert len(calls) == len(TASKS)
    assert (tmp_path / "results.csv").read_bytes() == first


def test_corrupt_part_is_recomputed(tmp_path):
    run_tasks(noisy_task, TASKS, out_dir=tmp_path, progress=False)
    expected = (tmp_path / "results.csv").read_bytes()
    part = tmp_path / PARTS_DIR / f"{task_key(TASKS[3])}.json"
    part.write_text('[{"n": 1, "tri')  # not ours: parts are written atomically
    (tmp_path / "results.csv").unlink()
    run_tasks(noisy_task, TASKS, out_dir=tmp_path, progress=False)
    assert (tmp_path / "results.csv").read_bytes() == expected
    assert json.loads(part.read_text())["rows"] == noisy_task(TASKS[3])


def test_identical_tasks_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="two tasks are identical"):
        run_tasks(noisy_task, [TASKS[0], dict(TASKS[0])], out_dir=tmp_path, progress=False)


# ----------------------------------------------------------------- kill/resume


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_killed_run_resumes_to_the_same_results(script, tmp_path, uninterrupted, n_jobs):
    """SIGKILL after some parts; the restart runs only the missing tasks; same results.csv."""
    out, calls = tmp_path / "out", tmp_path / "calls"
    calls.mkdir()
    proc = _start(script, out, calls, delay=0.3, n_jobs=n_jobs)
    _kill_after_parts(proc, out, n_parts=3)
    done = {p.stem for p in _parts(out)}
    assert 3 <= len(done) < len(TASKS), "the run finished before it was killed"
    assert not (out / "results.csv").exists()
    mtimes = {p.name: p.stat().st_mtime_ns for p in _parts(out)}
    before = {p.name for p in calls.iterdir()}

    proc = subprocess.run(
        [sys.executable, str(script), str(out), str(calls), "0", "1"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    second = ["-".join(name.split("-")[:2]) for name in {p.name for p in calls.iterdir()} - before]
    missing = sorted(f"{t['n']}-{t['trial']}" for t in TASKS if task_key(t) not in done)
    assert sorted(second) == missing  # each unfinished task once, no finished task again
    assert {p.name: p.stat().st_mtime_ns for p in _parts(out) if p.name in mtimes} == mtimes
    assert (out / "results.csv").read_bytes() == uninterrupted


# --------------------------------------------------------------- run config


def _settings(out: Path) -> dict:
    """``config.json`` without the inputs it records."""
    return {k: v for k, v in json.loads((out / CONFIG_FILE).read_text()).items() if k != "inputs"}


def test_check_run_config_refuses_another_config(tmp_path):
    config = {"trials": 3, "trajectories": [1, 10], "seed": 0}
    check_run_config(tmp_path, config)
    check_run_config(tmp_path, dict(config))  # the same config: resume
    run_tasks(noisy_task, TASKS[:2], out_dir=tmp_path, progress=False)
    with pytest.raises(
        ConfigError,
        match=rf"{tmp_path}: holds a run with a different configuration \(seed: 0 there, 1 here; .*{CONFIG_FILE}\); use another --out, or delete the folder",
    ):
        check_run_config(tmp_path, {**config, "seed": 1})
    assert _settings(tmp_path) == config  # left as it was
    check_run_config(tmp_path, {**config, "seed": 1}, resume=False)  # starting over is allowed
    assert _settings(tmp_path)["seed"] == 1


def test_check_run_config_without_finished_work_takes_the_new_config(tmp_path):
    check_run_config(tmp_path, {"seed": 0})
    check_run_config(tmp_path, {"seed": 1})  # no parts yet: nothing to protect
    assert _settings(tmp_path) == {"seed": 1}


# ---------------------------------------------------------- through the CLI

TAXI = [
    "experiment",
    "taxi",
    "--trials",
    "3",
    "--trajectories",
    "1,10",
    "--episodes",
    "5",
    "--no-progress",
    "--set",
    "trials_per_task=1",
]


def _taxi(out: Path, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, "-m", "factored_reco", *TAXI, "--out", str(out), *extra],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def taxi_reference(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("taxi") / "ref"
    _taxi(out)
    return (out / "results.csv").read_bytes()


def test_taxi_experiment_is_byte_identical_across_n_jobs(tmp_path, taxi_reference):
    _taxi(tmp_path / "two", "--n-jobs", "2")
    assert (tmp_path / "two" / "results.csv").read_bytes() == taxi_reference
    rows = read_results_csv(tmp_path / "two" / "results.csv")
    assert len(rows) == 2 * 3 * 9  # sizes x trials x agents
    assert {r["agent"] for r in rows} == {
        "expert",
        "imitation",
        "nearest_neighbor",
        "factored_batch_rl",
        "reco_y",
        "reco_xy",
        "reco_xyp",
        "reco_dynamic",
        "reco_safe",
    }


def test_taxi_experiment_resumes_after_a_kill(tmp_path, taxi_reference):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "factored_reco", *TAXI, "--out", str(out)],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    _kill_after_parts(proc, out, n_parts=1, timeout=120)
    done = {p.name: p.stat().st_mtime_ns for p in _parts(out)}
    assert 1 <= len(done) and not (out / "results.csv").exists()
    _taxi(out)
    after = {p.name: p.stat().st_mtime_ns for p in _parts(out)}
    assert len(after) == 6
    assert {k: after[k] for k in done} == done  # finished parts were kept, not recomputed
    assert (out / "results.csv").read_bytes() == taxi_reference
    # a different configuration in the same folder is refused, with a one-line message
    other = _taxi(out, "--seed", "1", check=False)
    assert other.returncode == 2
    assert other.stderr.strip().count("\n") == 0 and "different configuration" in other.stderr
