"""An exclusive lock on an experiment's output folder, held for the whole run.

Two runs started together on the same ``--out`` would otherwise both pass the
configuration check and interleave their files (the ``config.json`` of one,
the ``results.csv`` of the other). :func:`folder_lock` takes an exclusive
``flock`` on ``OUT/.lock`` for as long as the run lasts and writes who holds
it (process id, host, start time, command) into the file; a second run fails
at once with a :class:`~factored_reco.exceptions.ConfigError` naming the
holder. The lock file is removed when the run ends, normally, on an error
or on Ctrl-C (the command line turns ``SIGTERM`` into the same clean exit):
no lock file outlives its run. The kernel releases an ``flock`` when its
process dies, so the file a killed run (``SIGKILL``) leaves behind is never
stale: the next run takes it, and removes it when it ends. Where ``flock``
is not available (some network file systems, Windows) the lock is the file's
creation (``O_EXCL``) and a lock whose process no longer runs on this host is
taken over.

Removing a locked file is safe because a run that takes the lock checks,
once it holds the ``flock``, that the file it locked is still the one at
``OUT/.lock`` (the same inode); if the previous holder removed it in
between, it tries again on the new file.

The lock is re-entrant within a process (an experiment's ``run`` and the
``run_tasks`` it calls both take it).

Examples
--------
>>> import tempfile
>>> out = tempfile.mkdtemp()
>>> with folder_lock(out):
...     with folder_lock(out):      # the same process: re-entrant
...         holder(out)["pid"] == os.getpid()
True
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import time
from pathlib import Path

from factored_reco._io import ensure_output_dir, os_reason
from factored_reco.exceptions import ConfigError, PathError

__all__ = ["LOCK_FILE", "folder_lock", "holder"]

#: The lock file inside an output folder.
LOCK_FILE = ".lock"

# realpath of the folder -> [fd, depth, mode] for the locks this process holds
_HELD: dict[str, list] = {}


def _forget_in_child() -> None:
    """In a forked child: the parent's locks are the parent's (closing the copies keeps them)."""
    for fd, _, _ in _HELD.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)


def _info() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join(sys.argv) or sys.executable,
    }


def holder(out_dir) -> dict | None:
    """Who holds (or last held) the lock of ``out_dir``: the JSON in ``OUT/.lock``, or None."""
    try:
        data = json.loads((Path(out_dir) / LOCK_FILE).read_bytes().decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def _busy(out: Path) -> ConfigError:
    who = holder(out)
    if who:
        desc = (
            f"process {who.get('pid')} on {who.get('host')}, started {who.get('started')}, "
            f"command {who.get('command')!r}"
        )
    else:
        desc = f"see {out / LOCK_FILE}"
    return ConfigError(
        f"{out}: another run is using this output folder ({desc}); wait for it to finish, "
        "or use another --out"
    )


def _alive(info: dict | None) -> bool:
    if not info or info.get("host") != socket.gethostname():
        return info is not None  # another host: cannot tell, so assume it runs
    pid = info.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _write_info(fd: int) -> None:
    data = (json.dumps(_info(), sort_keys=True) + "\n").encode("utf-8")
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, data)
    os.fsync(fd)


def _same_file(fd: int, path: Path) -> bool:
    """Whether the open file ``fd`` is the file at ``path`` now."""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _acquire(out: Path):
    """Take the lock; returns ``(fd, mode)``."""
    path = out / LOCK_FILE
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        fcntl = None
    for _ in range(8 if fcntl is not None else 0):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _busy(out) from None
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                raise
            break  # no flock here: the file's creation is the lock
        if not _same_file(fd, path):
            os.close(fd)  # the holder removed the file as we opened it: lock the new one
            continue
        _write_info(fd)
        return fd, "flock"
    # fallback: the lock is the file's creation
    for _ in range(2):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            if _alive(holder(out)):
                raise _busy(out) from None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)  # a stale lock of a process that is gone
            continue
        _write_info(fd)
        return fd, "excl"
    raise _busy(out)


@contextlib.contextmanager
def folder_lock(out_dir):
    """Hold the exclusive lock of the output folder ``out_dir`` (created if missing).

    Raises
    ------
    ConfigError
        Another run holds the lock; the message names it.
    PathError
        The folder cannot be created or written.
    """

    out = ensure_output_dir(out_dir)
    key = os.path.realpath(out)
    held = _HELD.get(key)
    if held is not None:
        held[1] += 1
        try:
            yield out
        finally:
            held[1] -= 1
        return
    try:
        fd, mode = _acquire(out)
    except OSError as exc:
        raise PathError(
            f"{out / LOCK_FILE}: cannot take the folder's lock: {os_reason(exc)}"
        ) from None
    _HELD[key] = [fd, 1, mode]
    try:
        yield out
    finally:
        del _HELD[key]
        # removed while still held (a run waiting on it then sees a new file): none outlives its run
        if mode == "excl" or _same_file(fd, out / LOCK_FILE):
            with contextlib.suppress(OSError):
                os.unlink(out / LOCK_FILE)
        os.close(fd)  # releases the flock
