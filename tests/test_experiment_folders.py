"""Experiment output folders: one run per folder (a lock), stale locks taken over,
invalid parts run again, workers ending with the run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from factored_reco.exceptions import (
    ConfigError,
)
from tests.clitools import ENV, ROOT

SLOW_RUN = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from factored_reco.experiments.runner import run_tasks, check_run_config, folder_lock

    out, tag, delay, n_jobs = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    pids = Path(out).parent / f"pids-{tag}"
    pids.mkdir(exist_ok=True)

    def fn(task):
        (pids / str(os.getpid())).touch()
        time.sleep(delay)
        return [{"tag": tag, "i": task["i"]}]

    with folder_lock(out):
        check_run_config(out, {"tag": tag})
        run_tasks(fn, [{"i": i} for i in range(6)], out_dir=out, n_jobs=n_jobs, progress=False)
    """
)


def _start(script: Path, out: Path, tag: str, delay: float, n_jobs: int = 1) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(script), str(out), tag, str(delay), str(n_jobs)],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _wait_for(cond, timeout=60.0, proc=None):
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None:
            assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_experiment_folders_two_runs_cannot_share_a_folder(tmp_path):
    """two runs with different configurations started together could both exit 0,
    leaving the config.json of one and the results.csv of the other. The second run now fails
    at once naming the holder; after the first ends, the folder is consistent."""
    from factored_reco.experiments._lock import folder_lock

    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    first = _start(script, out, "A", 0.3)
    _wait_for(
        lambda: (
            (out / ".lock").exists()
            and (tmp_path / "pids-A").exists()
            and any((tmp_path / "pids-A").iterdir())
        ),
        proc=first,
    )
    with pytest.raises(
        ConfigError,
        match=rf"out: another run is using this output folder \(process {first.pid} on .*started .*command",
    ):
        with folder_lock(out):
            pass
    second = _start(script, out, "B", 0.0)
    assert (
        second.wait(timeout=60) == 1
        and "another run is using this output folder" in second.stderr.read().decode()
    )
    assert first.wait(timeout=60) == 0
    assert json.loads((out / "config.json").read_text())["tag"] == "A"
    assert (out / "results.csv").read_text().splitlines()[1].startswith("A,")


def test_experiment_folders_stale_lock_of_a_dead_run_is_taken_over(tmp_path):
    """a lock left by a killed run does not block the next one."""
    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    first = _start(script, out, "A", 30.0)
    _wait_for(
        lambda: (tmp_path / "pids-A").exists() and any((tmp_path / "pids-A").iterdir()), proc=first
    )
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(timeout=30)
    assert json.loads((out / ".lock").read_text())["pid"] == first.pid  # left behind
    second = _start(script, out, "A", 0.0)
    assert second.wait(timeout=60) == 0, second.stderr.read().decode()
    assert len((out / "results.csv").read_text().splitlines()) == 7


@pytest.mark.parametrize(
    "content",
    [
        b"[]",
        b"{}",
        b"5",
        b"\xff\xfe not utf-8",
        b'[{"tag": "A"}]',
        b'{"format": "factored_reco.part", "version": 1, "task": {"i": 99}, "rows": []}',
    ],
    ids=["empty-list", "empty-object", "number", "not-utf8", "missing-column", "other-task"],
)
def test_experiment_folders_invalid_parts_are_run_again(tmp_path, content):
    """a part holding ``[]``/``{}`` was trusted and rows were lost; ``5`` or
    non-UTF-8 bytes crashed. Parts are validated against the schema and rerun."""
    from factored_reco.experiments.runner import PARTS_DIR, run_tasks, task_key

    def fn(task):
        return [{"tag": "A", "i": task["i"]}]

    tasks = [{"i": i} for i in range(3)]
    expected = run_tasks(fn, tasks, out_dir=tmp_path / "ref", progress=False, columns=("tag", "i"))
    out = tmp_path / "out"
    (out / PARTS_DIR).mkdir(parents=True)
    (out / PARTS_DIR / f"{task_key(tasks[1])}.json").write_bytes(content)
    rows = run_tasks(fn, tasks, out_dir=out, progress=False, columns=("tag", "i"))
    assert rows == expected
    assert (out / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()


def test_experiment_folders_workers_exit_when_the_run_is_killed(tmp_path):
    """after SIGKILL of the main process (only), loky workers stayed alive for
    90 s or more. They now exit within seconds."""
    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    run = _start(script, out, "W", 60.0, n_jobs=2)
    pids_dir = tmp_path / "pids-W"
    _wait_for(
        lambda: pids_dir.exists() and len(list(pids_dir.iterdir())) >= 2, timeout=120, proc=run
    )
    workers = [int(p.name) for p in pids_dir.iterdir()]
    assert run.pid not in workers
    os.kill(run.pid, signal.SIGKILL)  # the main process only, not its group
    run.wait(timeout=30)

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        status = Path(f"/proc/{pid}/status")
        return not (status.exists() and "zombie" in status.read_text())

    try:
        _wait_for(lambda: not any(alive(p) for p in workers), timeout=20)
    finally:
        try:
            os.killpg(run.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
