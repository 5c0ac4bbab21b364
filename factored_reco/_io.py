"""File access with one-line errors: atomic writes and the output-path rules.

Every file the toolkit writes goes through :func:`atomic_write`: the data is
written to a temporary file in the target's directory, then renamed onto the
target. The rename happens only onto a regular file or a new name; anything
else at the target (a directory, a symbolic link, a FIFO, a device such as
``/dev/null``) is refused before any work is done, with a
:class:`~factored_reco.exceptions.PathError` naming the path and the reason.
Every ``OSError`` on the way (a parent that is a file, a read-only folder, a
name too long, a full disk) becomes the same one-line error. The rules are
stated in ``docs/robustness.md`` ("Output paths").

Examples
--------
>>> import os, tempfile
>>> folder = tempfile.mkdtemp()
>>> _ = atomic_write_text(os.path.join(folder, "a.txt"), "hello")
>>> open(os.path.join(folder, "a.txt")).read()
'hello'
>>> atomic_write_text(folder, "x")
Traceback (most recent call last):
...
factored_reco.exceptions.PathError: ...: is a directory, not a regular file; refusing to replace it (give a file name)
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

from factored_reco.exceptions import FactoredRecoError, PathError

__all__ = [
    "STDOUT",
    "atomic_write",
    "atomic_write_text",
    "atomic_write_bytes",
    "check_output_file",
    "check_output_dir",
    "ensure_output_dir",
    "check_input_file",
    "read_input_bytes",
    "os_reason",
    "case_insensitive",
    "same_file",
    "check_distinct",
]

#: The output name that means "write to standard output" on the command line.
STDOUT = "-"


def os_reason(exc: OSError) -> str:
    """The reason of an ``OSError`` in words (``'Permission denied'``), without the path."""
    if exc.strerror:
        return exc.strerror
    if exc.errno:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


def _kind(mode: int) -> str:
    if stat.S_ISREG(mode):
        return "a regular file"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _os_error(path, action: str, exc: OSError) -> PathError:
    # name the other path only when it is not the target or our temporary file beside it
    other = exc.filename and Path(str(exc.filename)).parent != Path(path).parent
    where = f" ({exc.filename})" if other and str(exc.filename) != str(path) else ""
    return PathError(f"{path}: cannot {action}: {os_reason(exc)}{where}")


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _check_creatable(path: Path, what: str) -> None:
    """The nearest existing ancestor is a writable directory, and every new name fits."""
    to_create = [path.name]
    ancestor = path.parent
    while True:
        try:
            st = os.stat(ancestor)
            break
        except FileNotFoundError:
            to_create.append(ancestor.name)
            if ancestor.parent == ancestor:
                raise PathError(f"{path}: cannot write: no existing folder above it") from None
            ancestor = ancestor.parent
        except NotADirectoryError:
            # a component of the ancestor is a regular file
            to_create.append(ancestor.name)
            ancestor = ancestor.parent
        except OSError as exc:
            raise _os_error(path, f"write the {what}", exc) from None
    if not stat.S_ISDIR(st.st_mode):
        raise PathError(
            f"{path}: cannot write the {what}: {ancestor} is {_kind(st.st_mode)}, not a folder"
        )
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PathError(f"{path}: cannot write the {what}: permission denied on folder {ancestor}")
    limit = _name_max(ancestor)
    for name in to_create:
        n = len(os.fsencode(name))
        if n > limit:
            raise PathError(
                f"{path}: cannot write the {what}: file name too long ({n} bytes; at most {limit})"
            )


def check_output_file(
    path: str | os.PathLike, *, what: str = "file", stdout_ok: bool = False
) -> Path:
    """Check that ``path`` can be written before any work is done; returns it as a Path.

    Parameters
    ----------
    path : path-like
        The output file.
    what : str
        What is written, for the message (``"report"``, ``"data set"``).
    stdout_ok : bool
        Mention ``-`` (standard output) in the message of a refused target.

    Raises
    ------
    PathError
        The target exists and is not a regular file (a directory, a symbolic
        link, a FIFO, a device), an ancestor is not a folder, the folder is not
        writable, or a name is too long.

    Examples
    --------
    >>> check_output_file("/dev/null")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.PathError: /dev/null: is a character device, not a regular file; refusing to replace it (give a file name)
    """
    if str(path) == "":
        raise PathError(f"an empty path is not a {what} name")
    path = Path(path)
    try:
        # the target as the rename will see it: ``new/../link`` is ``link`` once ``new`` exists
        st = os.lstat(path)
    except FileNotFoundError:
        try:
            st = os.lstat(Path(os.path.realpath(path.parent)) / path.name)
        except OSError:
            st = None
    except NotADirectoryError:
        st = None  # a parent is a file: reported below with its name
    except OSError as exc:
        if exc.errno == errno.ENAMETOOLONG:
            st = None  # reported below with the limit
        else:
            raise _os_error(path, f"write the {what}", exc) from None
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            hint = "give a file name, or - for standard output" if stdout_ok else "give a file name"
            raise PathError(
                f"{path}: is {_kind(st.st_mode)}, not a regular file; refusing to replace it ({hint})"
            )
        # the folder the rename lands in (``new/..`` is that folder once ``new`` is made)
        folder = Path(os.path.realpath(path.parent))
        if not os.access(folder, os.W_OK | os.X_OK):
            raise PathError(
                f"{path}: cannot write the {what}: permission denied on folder {path.parent}"
            )
        return path
    _check_creatable(path, what)
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], suffix: str = "") -> Path:
    """Call ``write(tmp_path)`` and rename the result onto ``path``.

    A reader never sees a half-written file, and a failed write leaves the old
    file as it was. Missing parent folders are created. ``suffix`` keeps the
    extension some writers insist on (``np.savez`` appends ``.npz`` to names
    without it).

    Raises
    ------
    PathError
        ``path`` is not a regular file or a new name (see
        :func:`check_output_file`), or any ``OSError`` while writing.
    """
    path = check_output_file(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # a short prefix: the temporary name must fit where the target's name fits
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name[:40]}.", suffix=".tmp" + suffix, dir=path.parent
        )
        os.close(fd)
    except OSError as exc:
        raise _os_error(path, "write", exc) from None
    try:
        write(tmp)
        # mkstemp creates the file 0600; give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        # the target may have become something else while we wrote
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            st = None
        if st is not None and not stat.S_ISREG(st.st_mode):
            raise PathError(
                f"{path}: is {_kind(st.st_mode)}, not a regular file; refusing to replace it"
            )
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, FactoredRecoError):
            raise _os_error(path, "write", exc) from None
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def check_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> Path:
    """Check that ``path`` is a folder, or can be created as one; returns it as a Path.

    A symbolic link to a folder is accepted (the files go into the folder it
    names).

    Raises
    ------
    PathError
        ``path`` exists and is not a folder, or it cannot be created or written.
    """
    if str(path) == "":
        raise PathError(f"an empty path is not an {what} name")
    path = Path(path)
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        st = None
    except OSError as exc:
        if exc.errno != errno.ENAMETOOLONG:
            raise _os_error(path, f"use the {what}", exc) from None
        st = None
    if st is None:
        if os.path.islink(path):  # a link to nothing: the folder cannot be created there
            raise PathError(
                f"{path}: is a symbolic link to {os.readlink(path)}, which does not exist; "
                f"give a folder name for the {what} (or create the folder it names)"
            )
        _check_creatable(path, what)
        return path
    if not stat.S_ISDIR(st.st_mode):
        raise PathError(
            f"{path}: is {_kind(st.st_mode)}, not a folder; give a folder name for the {what} "
            "(it is created if missing)"
        )
    if not os.access(path, os.W_OK | os.X_OK):
        raise PathError(f"{path}: cannot write into the {what}: permission denied")
    return path


def ensure_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> Path:
    """:func:`check_output_dir`, then create the folder (and its parents)."""
    path = check_output_dir(path, what=what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _os_error(path, f"create the {what}", exc) from None
    return path


def check_input_file(path: str | os.PathLike, what: str, error=PathError) -> Path:
    """Check that ``path`` is a readable regular file (symbolic links followed).

    Parameters
    ----------
    path : path-like
    what : str
        What the file should be, for the message (``"data set file"``).
    error : type
        The :class:`~factored_reco.exceptions.FactoredRecoError` subclass to raise.

    Examples
    --------
    >>> check_input_file("/no/such/file.npz", "data set file")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.PathError: /no/such/file.npz: no such data set file
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {os_reason(exc)}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
    if not os.access(path, os.R_OK):
        raise error(f"{path}: cannot read the {what}: Permission denied")
    return path


def read_input_bytes(path: str | os.PathLike, what: str, error=PathError) -> bytes:
    """The bytes of a regular input file; every ``OSError`` becomes ``error`` naming the path."""
    path = check_input_file(path, what, error)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {os_reason(exc)}") from None


# ------------------------------------------------------- inputs are never outputs

_CASE_INSENSITIVE: dict[tuple[int, int], bool] = {}


def _existing_ancestor(path: Path) -> Path:
    """The nearest ancestor of ``path`` that exists (``path`` itself if it does)."""
    p = path
    while not os.path.isdir(p) and p.parent != p:
        p = p.parent
    return p


def case_insensitive(folder: str | os.PathLike) -> bool:
    """Whether the file system of ``folder`` (or of its nearest existing ancestor) ignores case.

    Probed once per folder: a temporary file with a lower-case name is created
    and looked up in upper case. A folder that cannot be written is probed
    through its own name when that has letters, else taken as case-sensitive.

    Examples
    --------
    >>> import tempfile
    >>> case_insensitive(tempfile.mkdtemp()) in (True, False)
    True
    """
    folder = _existing_ancestor(Path(os.path.abspath(folder)))
    try:
        st = os.stat(folder)
    except OSError:
        return False
    key = (st.st_dev, st.st_ino)
    if key in _CASE_INSENSITIVE:
        return _CASE_INSENSITIVE[key]
    answer = False
    try:
        fd, probe = tempfile.mkstemp(prefix=".fr-case-probe-", dir=folder)
        os.close(fd)
        try:
            twin = os.path.join(folder, os.path.basename(probe).upper())
            answer = os.path.exists(twin) and os.path.samefile(twin, probe)
        finally:
            os.unlink(probe)
    except OSError:
        name = folder.name
        if name.swapcase() != name:
            twin = folder.with_name(name.swapcase())
            try:
                answer = os.path.samefile(twin, folder)
            except OSError:
                answer = False
    _CASE_INSENSITIVE[key] = answer
    return answer


def _canonical(path: str | os.PathLike) -> str:
    """``path`` with links followed and, where its file system ignores case, case-folded."""
    real = os.path.realpath(path)
    parent = os.path.dirname(real)
    return os.path.normcase(real).casefold() if case_insensitive(parent) else real


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether the paths ``a`` and ``b`` name one file.

    Two existing paths are one file when they are the same inode (symbolic
    links followed, hard links, ``..``, and a case-insensitive file system's
    other spellings included). Otherwise, when they resolve to the same name
    (``new/../a`` is ``a`` once ``new`` is created); a name that exists and
    another that does not are two files. Two new names are one file when they resolve to the same name,
    case-folded where the file system ignores case (probed in the nearest
    existing folder, which the caller is about to write into).

    Examples
    --------
    >>> import os, tempfile
    >>> d = tempfile.mkdtemp()
    >>> same_file(os.path.join(d, "a.npz"), os.path.join(d, "x", "..", "a.npz"))
    True
    >>> same_file(os.path.join(d, "a.npz"), os.path.join(d, "b.npz"))
    False
    """
    try:
        # realpath first: ``new/../a`` is ``a`` once ``new`` is created
        ra, rb = os.path.realpath(a), os.path.realpath(b)
        exists = os.path.exists(ra), os.path.exists(rb)
        if all(exists):
            return os.path.samefile(ra, rb)
        if ra == rb:
            return True
        if any(exists):  # a file that exists and a name that does not: two files
            return False
        return _canonical(ra) == _canonical(rb)
    except (OSError, ValueError):
        return False


def _inside(path: str | os.PathLike, folder: str | os.PathLike, names) -> str | None:
    """The name of ``names`` (a trailing ``/``: anything under that subfolder) that ``path`` is in ``folder``."""
    for name in names:
        target = os.path.join(folder, name.rstrip("/"))
        if same_file(path, target):
            return name
        if name.endswith("/"):
            try:
                real, sub = _canonical(path), _canonical(target)
            except (OSError, ValueError):
                continue
            if real.startswith(sub.rstrip(os.sep) + os.sep):
                return name
    return None


def check_distinct(inputs, outputs) -> None:
    """Refuse, before any work, an output that is an input or another output.

    Parameters
    ----------
    inputs : sequence of (label, path)
        The files a command reads (``label`` such as ``"--data"``).
    outputs : sequence of (label, path, names)
        The files and folders it writes; ``names`` is None for a file, and
        for a folder the names written into it (``"parts/"``: a subfolder
        and everything in it).

    Raises
    ------
    PathError
        Naming both paths and which is which.

    Examples
    --------
    >>> check_distinct([("--data", "d.npz")], [("-o", "./d.npz", None)])
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.PathError: ./d.npz: -o names the input --data d.npz; writing it would replace the input (give another file name)
    """
    outs = [(label, path, names) for label, path, names in outputs if str(path) != STDOUT]
    for i, (label, path, names) in enumerate(outs):
        for in_label, in_path in inputs:
            if names is None:
                if same_file(path, in_path):
                    raise PathError(
                        f"{path}: {label} names the input {in_label} {in_path}; writing it "
                        "would replace the input (give another file name)"
                    )
            else:
                name = _inside(in_path, path, names)
                if name is not None:
                    raise PathError(
                        f"{path}: {label} would write {name} over the input {in_label} {in_path} "
                        "(give another folder, or move the input)"
                    )
        for other_label, other, other_names in outs[:i]:
            _refuse_clash((label, path, names), (other_label, other, other_names))


def _refuse_clash(one, two) -> None:
    """Two outputs: the same file, or a file the other output writes into its folder."""
    for (label, path, names), (other_label, other, other_names) in ((one, two), (two, one)):
        if names is None and other_names is not None:
            name = _inside(path, other, other_names)
            if name is not None:
                raise PathError(
                    f"{path}: {label} names {name}, which {other_label} writes into {other}; "
                    "each output needs a name of its own"
                )
    label, path, _ = one
    other_label, other, _ = two
    if same_file(path, other):
        raise PathError(
            f"{path}: {label} and {other_label} ({other}) name the same file; each output "
            "needs a name of its own"
        )
