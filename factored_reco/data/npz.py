"""Read ``.npz`` archives without trusting them: headers first, then the data.

:func:`read_npz` opens the zip itself, reads every ``.npy`` member's header,
and checks, before one array byte is read, that the member's dtype needs no
pickle, that its declared shape matches the bytes the archive holds for it,
that it has at most :data:`MAX_ROWS` rows, and that all arrays together,
twice over (:data:`CHECK_FACTOR`: reading, then checking), fit in the memory
available. A file claiming 10^10 rows with 64 bytes of data, or a zip bomb,
fails with one message instead of allocating what it claims; a damaged zip or
deflate stream is the same one-line error.

Examples
--------
>>> import os, tempfile, numpy as np
>>> path = os.path.join(tempfile.mkdtemp(), "a.npz")
>>> np.savez(path, x=np.arange(3))
>>> read_npz(path, ValueError, "archive")["x"]
array([0, 1, 2])
"""

from __future__ import annotations

import math
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from factored_reco._io import check_input_file, os_reason
from factored_reco._memory import available_memory, format_bytes

__all__ = ["read_npz", "MAX_ROWS", "CHECK_FACTOR"]

#: Most rows (first dimension) an array in a file may declare.
MAX_ROWS = 2**31
#: Reading and checking arrays takes about this many times their size (the arrays,
#: then the temporaries of the checks and conversions); the memory check asks for it.
CHECK_FACTOR = 2


def _member_key(info: zipfile.ZipInfo) -> str:
    return info.filename[:-4] if info.filename.endswith(".npy") else info.filename


def read_npz(
    path: str | Path,
    error: type[Exception],
    what: str,
    check_keys: Callable[[list[str]], None] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive, each checked before it is read.

    Parameters
    ----------
    path : path-like
    error : type
        The exception to raise (a :class:`~factored_reco.exceptions.FactoredRecoError`
        subclass); every message starts with the path.
    what : str
        What the file is, for messages (``"data set file"``).
    check_keys : callable, optional
        Called with the member names (without ``.npy``) before any member is
        read; raises ``error`` for unknown or missing ones.

    Raises
    ------
    error
        The file is missing, not a regular file, unreadable, not a zip archive,
        damaged, holds object arrays, declares shapes its data does not hold,
        or needs more memory than is available.
    """

    path = check_input_file(path, what, error)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {os_reason(exc)}") from None
    if not magic.startswith(b"PK"):
        if not magic:
            found = "the file is empty"
        elif magic == b"\x93NUMPY":
            found = "it holds a single .npy array"
        else:
            found = f"it starts with {magic!r}"
        raise error(
            f"{path}: not an .npz file (a zip archive of .npy arrays, as numpy.savez writes); {found}"
        )
    try:
        with zipfile.ZipFile(path) as zf:
            members = {}
            for info in zf.infolist():
                key = _member_key(info)
                if key in members:
                    raise error(
                        f"{path}: the archive holds array {key!r} twice; the file is damaged"
                    )
                members[key] = info
            if check_keys is not None:
                check_keys(list(members))
            total = sum(_check_member(path, zf, k, i, error) for k, i in members.items())
            room = available_memory()
            if room is not None and CHECK_FACTOR * total > room:
                raise error(
                    f"{path}: the arrays need {format_bytes(total)}, and checking them about as "
                    f"much again, more than the {format_bytes(room)} of memory available"
                )
            arrays = {}
            for key, info in members.items():
                with zf.open(info) as fh:
                    arrays[key] = np.lib.format.read_array(fh, allow_pickle=False)
            return arrays
    except error:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError) as exc:
        raise error(f"{path}: not a readable .npz file (damaged zip archive: {exc})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {os_reason(exc)}") from None


def _check_member(path, zf: zipfile.ZipFile, key: str, info: zipfile.ZipInfo, error) -> int:
    """Bytes of one ``.npy`` member's data, after checking its header against the archive."""
    fmt = np.lib.format
    with zf.open(info) as fh:
        try:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(fh)
            else:
                shape, _, dtype = fmt._read_array_header(fh, version)
        except (ValueError, SyntaxError, TypeError, KeyError, EOFError, RecursionError) as exc:
            raise error(f"{path}: array {key!r} has no valid .npy header ({exc})") from None
        header_len = fh.tell()
    if dtype.hasobject:
        raise error(
            f"{path}: holds object arrays, which would need pickle to load; save numeric arrays only"
        )
    if any(d < 0 for d in shape):
        raise error(f"{path}: array {key!r} declares the invalid shape {shape}")
    rows = shape[0] if shape else 1
    if rows > MAX_ROWS:
        raise error(f"{path}: array {key!r} declares {rows} rows; at most {MAX_ROWS}")
    nbytes = math.prod(shape) * dtype.itemsize
    held = info.file_size - header_len
    if nbytes != held:
        raise error(
            f"{path}: array {key!r} declares shape {shape} of {dtype} ({nbytes} bytes) but the "
            f"archive holds {held} bytes of data; the file is damaged"
        )
    return nbytes
