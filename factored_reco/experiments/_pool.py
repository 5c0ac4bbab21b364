"""Where an experiment's tasks run: the worker pools of ``run_tasks`` and the default one.

Backends (``--backend``, ``run(..., backend=...)``):

- ``fork``: worker processes forked from the running one
  (:class:`concurrent.futures.ProcessPoolExecutor` with the ``fork`` start
  method). A worker starts with everything the run has already imported and
  computed (the model, the environment's tables, the expert's actions), in a
  few milliseconds; nothing is pickled but the tasks and their rows. POSIX
  only;
- ``loky``: joblib's fresh interpreters (each imports the toolkit and
  rebuilds what it needs: about a second per worker). Safe whatever the
  process did before;
- ``threading``, ``dask``: joblib's threads, or a Dask cluster;
- ``auto`` (the default): ``fork`` where it is safe, else ``loky``
  (:func:`fork_safe`).

Forking a process is safe when no other thread can hold a lock the child
would need: this process runs its main thread alone, and no OpenMP runtime
is loaded (GNU OpenMP's thread pool does not survive a fork; torch and
scikit-learn bring one). numpy's OpenBLAS threads are fork-safe (their
library resets them in the child), and so is the pool the compiled recovery
solvers use (:mod:`factored_reco.recovery._jit`). The results do not depend
on the backend: every task draws its randomness from itself.

A forked worker ignores ``SIGINT`` (the run's own process handles Ctrl-C and
stops the workers), exits when the process that started it is gone
(``SIGKILL`` included), and runs BLAS on ``cpu_count // n_jobs`` threads
when threadpoolctl is installed (what joblib does for its workers). The
workers are forked with the heap frozen (``gc.freeze()``, Python's advice
for forking servers): their garbage collections never walk the objects they
inherited (the modules, the model, the tables), which would cost time and
copy the parent's memory pages; the parent unfreezes its own heap at once.

Examples
--------
>>> resolve_backend("auto", 1), resolve_backend("threading", 2)
('serial', 'threading')
>>> def square(x):
...     return x * x
>>> sorted(run_forked(square, [(i,) for i in range(4)], n_jobs=2))
[0, 1, 4, 9]
"""

from __future__ import annotations

import gc
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence

from factored_reco.exceptions import ConfigError

__all__ = ["BACKENDS", "resolve_backend", "fork_safe", "run_forked", "watch_parent", "worker_count"]

#: Allowed ``backend`` values.
BACKENDS = ("auto", "fork", "loky", "threading", "dask")

#: Shared libraries of an OpenMP runtime (GNU, LLVM, Intel): a fork after it ran is unsafe.
_OPENMP = re.compile(r"/lib(?:g|i|)omp[0-9]*(?:\.so|\.dylib)|/libiomp5")


def worker_count(n_jobs: int) -> int:
    """Workers for ``n_jobs`` (-1: the cores this process may run on)."""
    if n_jobs > 0:
        return n_jobs
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def fork_safe() -> tuple[bool, str]:
    """Whether this process may fork workers now, and why not.

    Examples
    --------
    >>> ok, why = fork_safe()
    >>> isinstance(ok, bool) and isinstance(why, str)
    True
    """
    import multiprocessing

    if not sys.platform.startswith("linux"):
        return False, f"forking is not safe on {sys.platform} (system libraries run threads)"
    if "fork" not in multiprocessing.get_all_start_methods():  # pragma: no cover
        return False, "this Python cannot fork"
    if threading.active_count() > 1:
        names = ", ".join(t.name for t in threading.enumerate() if t is not threading.main_thread())
        return False, f"this process runs other threads ({names})"
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            found = _OPENMP.search(fh.read())
    except OSError:
        return False, "cannot read /proc/self/maps to see which libraries are loaded"
    if found:
        return False, f"an OpenMP runtime is loaded ({found.group(0).strip('/')})"
    return True, ""


def resolve_backend(backend: str, n_jobs: int) -> str:
    """The backend that runs the tasks: ``serial`` (one job, not Dask), or one of :data:`BACKENDS` but ``auto``.

    Raises
    ------
    ConfigError
        An unknown backend, or ``fork`` where this process cannot fork.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "dask":
        return backend
    if n_jobs == 1:
        return "serial"
    if backend == "auto":
        return "fork" if fork_safe()[0] else "loky"
    if backend == "fork":
        import multiprocessing

        if "fork" not in multiprocessing.get_all_start_methods():
            raise ConfigError(
                f"backend 'fork' needs a POSIX system; this is {sys.platform} (use --backend loky)"
            )
    return backend


def watch_parent(parent_pid: int, interval: float = 0.5) -> None:
    """In a worker: exit as soon as the process that started the run is gone.

    Workers otherwise outlive a killed run (loky's wait for work for
    minutes); a worker whose parent died is re-parented, which this notices.
    """

    def watch():
        while True:
            time.sleep(interval)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="factored_reco-watch-parent", daemon=True).start()


# the task function of this forked worker (inherited from the parent, never pickled)
_TASK_FN: Callable | None = None


def _forked_worker(fn: Callable, parent_pid: int, blas_threads: int) -> None:
    global _TASK_FN
    _TASK_FN = fn
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run's process handles Ctrl-C
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    watch_parent(parent_pid)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=blas_threads, user_api="blas")


def _call(*args):
    return _TASK_FN(*args)


def run_forked(fn: Callable, jobs: Sequence[tuple], n_jobs: int) -> Iterator:
    """``fn(*job)`` for every job in forked workers; yields the results as they finish.

    The workers are forked before this returns; ``fn`` reaches them by the
    fork itself (it need not be picklable); the jobs and the results are
    pickled. On an exception (a task's, or Ctrl-C in this process) and when
    the iterator is closed early, the workers are stopped (the exception is
    raised here).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    n = min(worker_count(n_jobs), max(len(jobs), 1))
    blas = max(worker_count(-1) // n, 1)
    pool = ProcessPoolExecutor(
        max_workers=n,
        mp_context=multiprocessing.get_context("fork"),
        initializer=_forked_worker,
        initargs=(fn, os.getpid(), blas),
    )
    gc.collect()
    gc.freeze()  # the workers inherit the objects alive now as frozen: see below
    try:
        pending = {pool.submit(_call, *job) for job in jobs}  # forks the workers
    except BaseException:
        _stop(pool)
        raise
    finally:
        gc.unfreeze()  # in this process only
    return _Results(pool, pending)


class _Results:
    """The results of :func:`run_forked` as they finish; closing it early stops the workers."""

    def __init__(self, pool, pending):
        self._pool, self._pending, self._ready = pool, pending, []

    def __iter__(self):
        return self

    def __next__(self):
        from concurrent.futures import FIRST_COMPLETED, wait

        try:
            while not self._ready:
                if not self._pending:
                    self._pool.shutdown(wait=True)
                    raise StopIteration
                finished, self._pending = wait(self._pending, return_when=FIRST_COMPLETED)
                self._ready.extend(finished)
            return self._ready.pop().result()
        except StopIteration:
            raise
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._pending or self._ready:
            self._pending, self._ready = set(), []
            _stop(self._pool)


def _stop(pool) -> None:
    """Cancel what has not started and end the workers now (not after their current task)."""
    pool.shutdown(wait=False, cancel_futures=True)
    kill = getattr(pool, "kill_workers", None)  # Python 3.14
    if kill is not None:
        kill()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            proc.kill()
        except (OSError, AttributeError):  # pragma: no cover - already gone
            pass
