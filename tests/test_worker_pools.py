"""Where an experiment's tasks run (factored_reco.experiments._pool): forked or fresh workers.

The results never depend on the backend; ``auto`` forks only where a fork is
safe (no other thread, no OpenMP runtime), forked workers start with what the
run computed before, a task's error reaches the run, and the workers stop
with it.
"""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
import textwrap
import threading

import pytest

from factored_reco.exceptions import ConfigError
from factored_reco.experiments import taxi as T
from factored_reco.experiments._pool import fork_safe, resolve_backend, run_forked
from factored_reco.experiments.runner import run_tasks
from tests.clitools import ENV, ROOT
from tests.test_runner import TASKS, noisy_task

_SEEN_BY_WORKERS = {"before the fork": True}


def _pid_and_flag(i: int):
    return os.getpid(), i, _SEEN_BY_WORKERS.get("before the fork", False)


def test_results_are_the_same_bytes_forked_fresh_threaded_and_serial(tmp_path):
    csv = {}
    for backend, n_jobs in (("serial", 1), ("fork", 2), ("loky", 2), ("threading", 2)):
        run_tasks(
            noisy_task,
            TASKS,
            out_dir=tmp_path / backend,
            n_jobs=n_jobs,
            backend="auto" if backend == "serial" else backend,
            progress=False,
        )
        csv[backend] = (tmp_path / backend / "results.csv").read_bytes()
    assert len(set(csv.values())) == 1, {k: len(v) for k, v in csv.items()}


def test_taxi_grid_forked_equals_fresh_workers(tmp_path):
    cfg = T.TaxiConfig(trajectories=(1, 10), trials=2, episodes=5, trials_per_task=1)
    T.run(cfg, tmp_path / "fork", n_jobs=2, backend="fork", progress=False)
    T.run(cfg, tmp_path / "loky", n_jobs=2, backend="loky", progress=False)
    assert (tmp_path / "fork" / "results.csv").read_bytes() == (
        tmp_path / "loky" / "results.csv"
    ).read_bytes()


def test_forked_workers_inherit_the_process_and_are_other_processes():
    out = list(run_forked(_pid_and_flag, [(i,) for i in range(6)], n_jobs=2))
    assert sorted(i for _, i, _ in out) == list(range(6))
    assert all(flag for _, _, flag in out)  # state set before the fork, not pickled
    pids = {pid for pid, _, _ in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_a_task_error_in_a_forked_worker_reaches_the_run():
    def fails(i):
        if i == 3:
            raise ConfigError(f"task {i} is bad")
        return i

    with pytest.raises(ConfigError, match="task 3 is bad"):
        list(run_forked(fails, [(i,) for i in range(8)], n_jobs=2))


def test_auto_does_not_fork_while_another_thread_runs():
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, name="someone-else", daemon=True)
    worker.start()
    try:
        ok, why = fork_safe()
        assert not ok and "someone-else" in why
        assert resolve_backend("auto", 2) == "loky"
    finally:
        stop.set()
        worker.join()
    assert resolve_backend("auto", 1) == "serial"
    assert resolve_backend("dask", 1) == "dask"
    with pytest.raises(ConfigError, match="backend must be one of auto, fork, loky"):
        resolve_backend("spark", 2)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is chosen on Linux only")
def test_auto_does_not_fork_once_an_openmp_runtime_is_loaded():
    """GNU OpenMP's pool does not survive a fork: a process that loaded it gets fresh workers."""
    lib = ctypes.util.find_library("gomp")
    if lib is None:
        pytest.skip("no libgomp on this system")
    script = textwrap.dedent(
        f"""
        import ctypes
        from factored_reco.experiments._pool import fork_safe, resolve_backend
        before = fork_safe()
        ctypes.CDLL({lib!r})
        after = fork_safe()
        print(before[0], after[0], resolve_backend("auto", 2), after[1])
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=ENV, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    before, after, chosen, why = out.stdout.split(maxsplit=3)
    assert (before, after, chosen) == ("True", "False", "loky")
    assert "OpenMP runtime" in why and "gomp" in why


def _frozen(_):
    import gc

    return gc.get_freeze_count()


def test_forked_workers_leave_the_inherited_heap_to_the_collector_and_the_parent_keeps_its_own():
    import gc

    assert gc.get_freeze_count() == 0
    counts = list(run_forked(_frozen, [(i,) for i in range(2)], n_jobs=2))
    assert min(counts) > 1000  # the modules and tables the workers were forked with
    assert gc.get_freeze_count() == 0  # the parent's heap is collected as before
