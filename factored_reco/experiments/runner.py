"""Run experiment tasks in parallel, resumably, with results independent of scheduling.

An experiment is a list of *tasks* (small dicts such as ``{"n_trajectories":
10, "trial": 3}``) and a *task function* that turns one task into result rows
(dicts). :func:`run_tasks` runs them through joblib (``loky`` processes, or
Dask's joblib backend on a cluster), writes each finished task's rows at once
and atomically under ``OUT/parts/``, skips tasks already finished when a run
is restarted with the same ``OUT``, and finally writes ``OUT/results.csv`` in
task order, so the file is byte-identical whatever ``n_jobs`` or interruptions.

Task functions must derive all randomness from the task itself (see
:func:`task_seed`), never from the order in which tasks run.

Examples
--------
>>> import tempfile
>>> def square(task):
...     return [{"x": task["x"], "y": task["x"] ** 2}]
>>> out = tempfile.mkdtemp()
>>> rows = run_tasks(square, [{"x": i} for i in range(3)], out_dir=out, progress=False)
>>> [r["y"] for r in rows]
[0, 1, 4]
>>> print(open(f"{out}/results.csv").read().strip())
x,y
0,0
1,1
2,4
"""

from __future__ import annotations

import contextlib
import csv
import functools
import hashlib
import io
import json
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write_text, ensure_output_dir
from factored_reco.exceptions import ConfigError, ParameterError
from factored_reco.experiments._inputs import Inputs, differing_settings, fingerprint
from factored_reco.experiments._lock import folder_lock
from factored_reco.experiments._pool import BACKENDS, resolve_backend, run_forked, watch_parent

__all__ = [
    "run_tasks",
    "task_seed",
    "task_key",
    "rows_to_csv",
    "read_results_csv",
    "check_run_config",
    "read_part",
    "folder_lock",
    "run_in_folder",
    "trial_tasks",
    "delete_parts_of",
    "fingerprint",
    "Inputs",
]

CONFIG_FILE = "config.json"
PARTS_DIR = "parts"
#: The key of ``config.json`` under which the run's inputs are recorded.
INPUTS_KEY = "inputs"
#: The task field holding the content key of what determines the task's rows.
TASK_KEY_FIELD = "config"


def task_key(task: dict) -> str:
    """A stable file-name-safe key of a task (its sorted items)."""
    text = json.dumps(task, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def task_seed(master_seed: int, *parts: int) -> np.random.SeedSequence:
    """A seed sequence for one task, from the master seed and the task's integers.

    The same ``(master_seed, parts)`` always gives the same stream, whatever
    order tasks run in.

    Examples
    --------
    >>> a = np.random.default_rng(task_seed(0, 10, 3)).integers(1 << 30)
    >>> b = np.random.default_rng(task_seed(0, 10, 3)).integers(1 << 30)
    >>> bool(a == b)
    True
    """
    return np.random.SeedSequence(entropy=int(master_seed), spawn_key=tuple(int(p) for p in parts))


def _format(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v.item() if isinstance(v, np.generic) else v)


def rows_to_csv(rows: Sequence[dict], columns: Sequence[str] | None = None) -> str:
    """Rows as CSV text (floats written with ``repr``, so they read back exactly)."""
    if columns is None:
        columns = list(rows[0]) if rows else []
    return _csv_lines([list(columns)], None) + _csv_lines(rows, columns)


def _csv_lines(rows, columns) -> str:
    """The CSV lines of ``rows`` (by ``columns``; None: rows are lists of values already)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow(r if columns is None else [_format(r[c]) for c in columns])
    return buf.getvalue()


def read_results_csv(path: str | os.PathLike) -> list[dict]:
    """Read a results CSV back, converting numeric fields."""

    def conv(v: str):
        for f in (int, float):
            try:
                return f(v)
            except ValueError:
                pass
        return v

    with open(path, newline="") as fh:
        return [{k: conv(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _notify(log, progress: bool = True):
    """The function that prints a run's notes: ``log``, else stderr when ``progress`` is on."""
    if log is not None:
        return log
    if not progress:
        return lambda text: None
    import sys

    return lambda text: print(text, file=sys.stderr, flush=True)


def check_run_config(
    out_dir: str | os.PathLike,
    config: dict,
    *,
    resume: bool = True,
    inputs: Inputs | None = None,
    log: Callable[[str], None] | None = None,
) -> str | None:
    """Record ``config`` and its inputs in ``OUT/config.json``; refuse to resume a run with other settings.

    Call it while holding :func:`folder_lock` (the experiments do), so that no
    other run changes the folder in between. ``config.json`` holds the
    settings and, under ``"inputs"``, what :func:`~factored_reco.experiments._inputs.fingerprint`
    found (the content digests of the files and code they name, the
    packages' versions, and the ``key`` every part of the run carries).

    Returns
    -------
    str or None
        The key of the parts of the same settings computed from *other* inputs
        (an edited model file, another expert source, another package
        version), which can never be reused: the caller deletes them. ``log``
        is told which inputs changed.

    Raises
    ------
    ConfigError
        ``OUT`` holds parts of a run with different settings; the message
        names each setting that differs.
    """

    out = ensure_output_dir(out_dir)
    path = out / CONFIG_FILE
    inputs = inputs if inputs is not None else fingerprint(config)
    record = {**config, INPUTS_KEY: inputs.to_dict()}
    text = json.dumps(record, sort_keys=True, indent=2, default=str) + "\n"
    stale = None
    if path.exists() and resume:
        try:
            old = json.loads(path.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            old = None  # not ours: a run with an unknown configuration
        if not isinstance(old, dict):
            old = None
        old_inputs = Inputs.from_dict(old.get(INPUTS_KEY)) if old is not None else None
        if old is None:
            differ = ["it cannot be read"]
        else:
            before = {k: v for k, v in old.items() if k != INPUTS_KEY}
            differ = differing_settings(before, config, old_inputs, inputs)
        if differ and any((out / PARTS_DIR).glob("*.json")):
            raise ConfigError(
                f"{out}: holds a run with a different configuration ({'; '.join(differ)}; "
                f"{path}); use another --out, or delete the folder to start over"
            )
        if not differ and old_inputs is not None and old_inputs.key != inputs.key:
            stale = old_inputs.key
            _notify(log)(
                f"{out}: the inputs changed since its parts were computed "
                f"({'; '.join(inputs.changes(old_inputs))}): computing them again"
            )
    atomic_write_text(path, text)
    return stale


def delete_parts_of(out_dir: str | os.PathLike, key: str) -> int:
    """Delete the parts in ``OUT/parts`` whose task carries the content key ``key``; returns how many."""
    gone = 0
    for p in sorted((Path(out_dir) / PARTS_DIR).glob("*.json")):
        try:
            doc = json.loads(p.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            continue
        task = doc.get("task") if isinstance(doc, dict) else None
        if isinstance(task, dict) and task.get(TASK_KEY_FIELD) == key:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            gone += 1
    return gone


#: Version of the part files' layout (``{"format", "version", "task", "rows_sha256", "rows"}``).
PART_VERSION = 2
_PART_FORMAT = "factored_reco.part"
_SCALARS = (str, int, float, bool, type(None))


def _rows_sha256(rows) -> str:
    return hashlib.sha256(
        json.dumps(rows, sort_keys=True, default=_json_default).encode()
    ).hexdigest()


def _part_text(task: dict, rows: list[dict]) -> str:
    return json.dumps(
        {
            "format": _PART_FORMAT,
            "version": PART_VERSION,
            "task": task,
            "rows_sha256": _rows_sha256(rows),
            "rows": rows,
        },
        default=_json_default,
    )


def _canonical(task) -> str:
    return json.dumps(task, sort_keys=True, default=str)


def _row_of_task(row: dict, task: dict) -> bool:
    """Whether ``row`` can be a row of ``task``: the fields they share agree, its trial is in range."""
    for k, v in task.items():
        if k in row and row[k] != v:
            return False
    if "trial" in row and "trial_start" in task and "trial_stop" in task:
        trial = row["trial"]
        if not isinstance(trial, int) or not task["trial_start"] <= trial < task["trial_stop"]:
            return False
    return True


def read_part(path: str | os.PathLike, task: dict, columns: Sequence[str] | None = None):
    """The rows of a finished task's part file, or ``None`` when the file is not a valid part of ``task``.

    A valid part is UTF-8 JSON ``{"format": "factored_reco.part", "version": 2,
    "task": TASK, "rows_sha256": HEX, "rows": [ROW, ...]}`` whose task is
    ``task`` (its content key included), whose rows hash to ``rows_sha256``
    (SHA-256 of their sorted JSON), are objects of scalars holding every
    column of ``columns``, and agree with the task (the fields they share are
    equal; a row's ``trial`` lies in ``[trial_start, trial_stop)``). Anything
    else (an edited row, another task's rows, a part of an earlier layout)
    is not reused.
    """
    try:
        doc = json.loads(Path(path).read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if (
        not isinstance(doc, dict)
        or doc.get("format") != _PART_FORMAT
        or doc.get("version") != PART_VERSION
        or _canonical(doc.get("task")) != _canonical(task)
    ):
        return None
    rows = doc.get("rows")
    if not isinstance(rows, list):
        return None
    need = set(columns or ())
    for row in rows:
        if not isinstance(row, dict) or not need <= set(row):
            return None
        if not all(isinstance(k, str) and isinstance(v, _SCALARS) for k, v in row.items()):
            return None
        if not _row_of_task(row, task):
            return None
    try:
        if doc.get("rows_sha256") != _rows_sha256(rows):
            return None
    except (ParameterError, ValueError, RecursionError):
        return None
    return rows


def _run_one(fn: Callable, task: dict, part_path: str) -> list[dict]:
    rows = fn(task)
    atomic_write_text(part_path, _part_text(task, rows))
    return rows


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    raise ParameterError(f"cannot serialize {type(v).__name__} to JSON")


def run_tasks(
    fn: Callable[[dict], list[dict]],
    tasks: Sequence[dict],
    *,
    out_dir: str | os.PathLike | None = None,
    n_jobs: int = 1,
    backend: str = "auto",
    scheduler: str | None = None,
    progress: bool = True,
    description: str = "trials",
    columns: Sequence[str] | None = None,
    log: Callable[[str], None] | None = None,
    meanwhile: Callable[[], object] | None = None,
    before_fork: Callable[[], object] | None = None,
    before_serial: Callable[[], object] | None = None,
) -> list[dict]:
    """Run ``fn`` on every task; returns all rows in task order.

    A task whose valid part (:func:`read_part`) is in ``OUT/parts`` is not run
    again; the run then says ``reused K of N parts from OUT`` (through ``log``).

    Parameters
    ----------
    fn : callable
        ``fn(task) -> list of row dicts``; must be picklable (a module-level function).
    tasks : sequence of dict
        JSON-serializable task descriptions; each must be distinct.
    out_dir : path, optional
        Where parts and ``results.csv`` go. Without it nothing is written and
        nothing is resumed.
    n_jobs : int
        joblib workers (1: run in this process; -1: all cores).
    backend : {"auto", "fork", "loky", "threading", "dask"}
        Where the workers run (:mod:`factored_reco.experiments._pool`):
        ``"fork"`` forks them from this process (they start with what it
        has imported and computed), ``"loky"`` starts fresh interpreters
        (joblib), ``"auto"`` forks where that is safe and uses loky
        elsewhere; ``"dask"`` connects to ``scheduler`` (a
        ``dask.distributed`` address) or starts a local cluster.
    progress : bool
        Show a tqdm bar over tasks.
    columns : sequence of str, optional
        Column order of ``results.csv`` (default: the first row's keys).
    log : callable, optional
        Called with each note of the run (the parts it reused); default:
        printed to stderr when ``progress`` is on.
    meanwhile : callable, optional
        Called once in a thread of this process while forked workers run
        (its result and errors ignored): work this process would otherwise
        do after them, such as importing what writing the outputs needs.
    before_fork : callable, optional
        Called in this process right before workers are forked from it: what
        every worker would otherwise load on its own (compiled kernels), loaded
        once.
    before_serial : callable, optional
        Called before the tasks when they run in this process (``n_jobs=1``).
    """
    if not isinstance(n_jobs, int) or n_jobs == 0 or n_jobs < -1:
        raise ConfigError(f"n_jobs must be -1 (all cores) or a positive integer; got {n_jobs!r}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    keys = [task_key(t) for t in tasks]
    if len(set(keys)) != len(keys):
        raise ConfigError("run_tasks: two tasks are identical; every task must be distinct")
    note = _notify(log, progress)
    args = (n_jobs, backend, scheduler, progress, description, columns, note)
    hooks = (meanwhile, before_fork, before_serial)
    if out_dir is None:
        return _run_tasks(fn, tasks, keys, None, *args, *hooks)
    with folder_lock(out_dir):
        return _run_tasks(fn, tasks, keys, Path(out_dir), *args, *hooks)


def trial_tasks(
    trajectories: Sequence[int], trials: int, per_task: int | None = None, tag: str | None = None
) -> list[dict]:
    """The tasks of a sweep over data sizes and trials, in (size, trial) order.

    Without ``per_task``, one task a trial: ``{"n_trajectories": n, "trial": t}``.
    With it, trials in batches of ``per_task``, each task tagged with ``tag``
    (the configuration's hash, so parts of two configurations never mix):
    ``{"config": tag, "n_trajectories": n, "trial_start": lo, "trial_stop": hi}``.

    Examples
    --------
    >>> trial_tasks((5,), 2)
    [{'n_trajectories': 5, 'trial': 0}, {'n_trajectories': 5, 'trial': 1}]
    >>> [(t["trial_start"], t["trial_stop"]) for t in trial_tasks((5,), 5, per_task=2, tag="ab")]
    [(0, 2), (2, 4), (4, 5)]
    """
    if per_task is None:
        return [{"n_trajectories": n, "trial": t} for n in trajectories for t in range(trials)]
    return [
        {
            "config": tag,
            "n_trajectories": n,
            "trial_start": lo,
            "trial_stop": min(lo + per_task, trials),
        }
        for n in trajectories
        for lo in range(0, trials, per_task)
    ]


def run_in_folder(
    fn: Callable[[dict], list[dict]],
    tasks: Sequence[dict],
    config: dict,
    out_dir: str | os.PathLike | None = None,
    *,
    resume: bool = True,
    write: Callable[[list[dict]], object] | None = None,
    inputs: Inputs | None = None,
    log: Callable[[str], None] | None = None,
    **options,
) -> list[dict]:
    """An experiment's run: :func:`run_tasks` in ``out_dir``, one run at a time, its parts keyed by content.

    With ``out_dir``, every task carries the content key of ``config``
    (``inputs``, default :func:`~factored_reco.experiments._inputs.fingerprint`
    of ``config``: its settings, the content of the files and code they name,
    the packages' versions) in its ``"config"`` field, so a part is reused
    only for the same inputs. :func:`folder_lock` is held from
    :func:`check_run_config` (``config``, ``resume``) to the end of
    ``write(rows)`` (the experiment's other outputs); the parts of the same
    settings computed from other inputs are deleted. Without ``out_dir``,
    nothing is written. ``log`` gets the run's notes (what was reused, which
    inputs changed); ``options`` go to :func:`run_tasks`.

    Examples
    --------
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> rows = run_in_folder(lambda t: [dict(t)], trial_tasks((3,), 2), {"seed": 0}, out,
    ...                      progress=False)
    >>> len(rows), (Path(out) / "config.json").exists(), (Path(out) / "results.csv").exists()
    (2, True, True)
    >>> again = run_in_folder(lambda t: [dict(t)], trial_tasks((3,), 2), {"seed": 0}, out,
    ...                       log=print)
    reused 2 of 2 parts from ...
    """
    if out_dir is None:
        return run_tasks(fn, tasks, log=log, **options)
    inputs = inputs if inputs is not None else fingerprint(config)
    keyed = [{**t, TASK_KEY_FIELD: inputs.key} for t in tasks]
    note = _notify(log, options.get("progress", True))
    with folder_lock(out_dir):
        stale = check_run_config(out_dir, config, resume=resume, inputs=inputs, log=note)
        try:
            rows = run_tasks(fn, keyed, out_dir=out_dir, log=note, **options)
            if write is not None:
                write(rows)
        finally:
            if stale is not None:  # never read (their tasks carry the old key): deleted after
                delete_parts_of(out_dir, stale)
    return rows


def _run_tasks(
    fn,
    tasks,
    keys,
    out,
    n_jobs,
    backend,
    scheduler,
    progress,
    description,
    columns,
    note,
    meanwhile=None,
    before_fork=None,
    before_serial=None,
):
    parts: Path | None = None
    done: dict[str, list[dict]] = {}
    if out is not None:
        parts = ensure_output_dir(out / PARTS_DIR)
        had_parts = any(parts.glob("*.json"))
        for k, t in zip(keys, tasks):
            p = parts / f"{k}.json"
            if p.exists():
                rows = read_part(p, t, columns)
                if rows is None:
                    # not a valid part of this task (parts are written atomically): run it again
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                else:
                    done[k] = rows
        if had_parts:
            note(f"reused {len(done)} of {len(tasks)} parts from {out}")
    todo = [(k, t) for k, t in zip(keys, tasks) if k not in done]

    bar = None

    def start_bar():
        nonlocal bar
        if progress and todo:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=len(tasks), initial=len(tasks) - len(todo), desc=description, unit="task"
            )

    def part_path(k: str) -> str:
        return str(parts / f"{k}.json") if parts is not None else os.devnull

    how = resolve_backend(backend, n_jobs) if todo else "serial"
    lines: dict[str, str] = {}  # CSV lines of the parts, where made ahead
    if how == "serial":
        if before_serial is not None:
            before_serial()
        start_bar()
        for k, t in todo:
            done[k] = _run_one(fn, t, part_path(k)) if parts is not None else fn(t)
            if bar is not None:
                bar.update(1)
    elif how == "fork":
        if before_fork is not None:
            before_fork()
        # the workers are forked here, before the bar's thread starts
        results = run_forked(
            functools.partial(_run_keyed, fn), [(k, t, part_path(k)) for k, t in todo], n_jobs
        )
        if meanwhile is not None:  # the workers are forked: this process has a core to spare
            threading.Thread(target=_quietly, args=(meanwhile,), daemon=True).start()
        try:
            start_bar()
            for k, rows in results:
                done[k] = rows
                if columns is not None and out is not None:  # while the workers compute
                    lines[k] = _csv_lines(rows, columns)
                if bar is not None:
                    bar.update(1)
        finally:
            results.close()
    else:
        start_bar()
        _run_joblib([(k, t, part_path(k)) for k, t in todo], fn, done, how, n_jobs, scheduler, bar)
    if bar is not None:
        bar.close()
    rows = [r for k in keys for r in done[k]]
    if out is not None:
        if columns is not None and len(lines) == len(done):  # formatted as they came: rows_to_csv
            text = _csv_lines([list(columns)], None) + "".join(lines[k] for k in keys)
        else:
            text = rows_to_csv(rows, columns)
        atomic_write_text(out / "results.csv", text)
    return rows


def _quietly(fn) -> None:
    with contextlib.suppress(Exception):
        fn()


def _run_joblib(todo, fn, done, backend, n_jobs, scheduler, bar) -> None:
    """The tasks ``todo`` (``(key, task, part path)``) through joblib: loky, threads or Dask."""
    import joblib

    client = None
    if backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError:
            raise ConfigError(
                "backend 'dask' needs dask[distributed]; pip install 'dask[distributed]'"
            ) from None
        client = (
            Client(scheduler)
            if scheduler
            else Client(processes=True, n_workers=max(n_jobs, 1), threads_per_worker=1)
        )
    if backend == "dask":
        context = joblib.parallel_backend("dask")
    elif backend == "loky":
        # workers exit when this process dies (SIGKILL included)
        context = joblib.parallel_config(
            backend="loky", initializer=watch_parent, initargs=(os.getpid(),)
        )
    else:
        context = _nullcontext()
    try:
        with context:
            par = joblib.Parallel(
                n_jobs=n_jobs if backend != "dask" else -1,
                backend="threading" if backend == "threading" else None,
                return_as="generator_unordered",
            )
            jobs = (joblib.delayed(_run_keyed)(fn, k, t, path) for k, t, path in todo)
            for k, rows in par(jobs):
                done[k] = rows
                if bar is not None:
                    bar.update(1)
    finally:
        if client is not None:
            client.close()


def _run_keyed(fn, k, task, part_path):
    return k, (_run_one(fn, task, part_path) if part_path != os.devnull else fn(task))


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
