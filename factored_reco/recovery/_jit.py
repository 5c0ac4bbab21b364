"""The compiled kernels' loader: numba on demand, a cache keyed by content, and the thread count.

numba is optional (the ``jit`` extra; pomegranate pulls it in too). Nothing
here imports it until a kernel is asked for, so ``import factored_reco``
stays light; where numba is missing, or ``FACTORED_RECO_NO_JIT=1`` is set,
:func:`enabled` is False and the callers take their numpy/scipy path.

The compiled code is cached on disk (numba's ``cache=True``) in the first
writable directory of: ``FACTORED_RECO_CACHE_DIR``, ``NUMBA_CACHE_DIR``,
``$XDG_CACHE_HOME/factored_reco`` (``~/.cache/factored_reco``), the system's
temporary directory. With none writable the kernels compile in memory, once
per process. Entries are keyed by the content of the kernel modules (a
SHA-256 of their source) and numba's version, never by where the package
lies: two checkouts of the same code share one cache, and an edited kernel
never loads a stale one. ``python -m factored_reco.recovery._jit`` compiles every
kernel once (``make venv`` runs it after installing), so that no user's
first solve pays the compilation.

Examples
--------
>>> import os
>>> enabled() == (os.environ.get("FACTORED_RECO_NO_JIT", "") in ("", "0") and available())
True
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib
import importlib.util
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

#: Set to 1 (or any value but 0) to force the numpy/scipy paths.
ENV_DISABLE = "FACTORED_RECO_NO_JIT"
#: Where the compiled kernels are cached (first choice).
ENV_CACHE = "FACTORED_RECO_CACHE_DIR"
#: The modules that hold compiled kernels; their content keys the cache.
KERNEL_MODULES = (
    "recovery._jit",
    "recovery._lanes",
    "recovery._kernel",
    "recovery._bfs_kernel",
    "experiments._rollout_kernel",
    "baselines._fbrl_kernel",
)

_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # factored_reco/
_KERNEL_PATHS = {_PACKAGE_DIR / name.replace(".", "/") for name in KERNEL_MODULES}
#: One compiled call at a time: numba's default thread pool is not re-entrant.
LOCK = threading.RLock()


@functools.lru_cache(maxsize=1)
def available() -> bool:
    """Whether numba can be imported (looked up, not imported)."""
    return importlib.util.find_spec("numba") is not None


def enabled() -> bool:
    """Whether the compiled kernels are to be used: numba present and not disabled by the environment."""
    return os.environ.get(ENV_DISABLE, "") in ("", "0") and available()


def worth(work: float, min_work: float) -> bool:
    """Whether to run a compiled kernel on ``work`` units: enabled, and numba already loaded or ``work >= min_work``.

    Loading numba and a cached kernel takes most of a second once per
    process; a small problem is not worth it, unless this process paid it
    already.
    """
    return loaded() or (enabled() and work >= min_work)


def loaded() -> bool:
    """Whether the kernels are enabled and this process has loaded numba already (a kernel is then nearly free)."""
    return enabled() and "numba" in sys.modules


@functools.lru_cache(maxsize=1)
def source_key() -> str:
    """SHA-256 over the kernel modules' source and numba's version: the cache's key."""
    import numba

    h = hashlib.sha256(numba.__version__.encode())
    for name in KERNEL_MODULES:
        path = _PACKAGE_DIR / f"{name.replace('.', '/')}.py"
        h.update(name.encode())
        h.update(path.read_bytes() if path.exists() else b"")
    return h.hexdigest()


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def cache_bases() -> list[str]:
    """The candidate cache directories, first choice first (see the module's docstring)."""
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    uid = os.getuid() if hasattr(os, "getuid") else 0
    bases = [
        os.environ.get(ENV_CACHE),
        os.environ.get("NUMBA_CACHE_DIR"),
        os.path.join(xdg, "factored_reco"),
        os.path.join(tempfile.gettempdir(), f"factored_reco-{uid}"),
    ]
    return [b for b in bases if b]


def first_writable(bases, key: str) -> Path | None:
    """``base / "kernels" / key`` for the first base where that directory can be made and written.

    >>> import tempfile
    >>> with tempfile.NamedTemporaryFile() as f:   # a file: nothing can be made under it
    ...     first_writable([f.name, tempfile.gettempdir()], "abc").name
    'abc'
    """
    for base in bases:
        path = Path(base) / "kernels" / key
        if _writable(path):
            return path
    return None


@functools.lru_cache(maxsize=1)
def cache_dir() -> Path | None:
    """Where the kernels are cached: the first writable of :func:`cache_bases`, or None."""
    return first_writable(cache_bases(), source_key()[:20])


@functools.lru_cache(maxsize=1)
def _install_locator() -> bool:
    """Register the content-keyed cache locator with numba; False when no directory is writable."""
    where = cache_dir()
    if where is None:
        return False
    from numba.core import caching

    class ContentLocator(caching._CacheLocator):
        """numba cache locator for this package's kernel modules: one directory per source key."""

        def __init__(self, py_func, py_file):
            self._lineno = py_func.__code__.co_firstlineno

        def ensure_cache_path(self):
            where.mkdir(parents=True, exist_ok=True)

        def get_cache_path(self):
            return str(where)

        def get_source_stamp(self):
            return source_key()

        def get_disambiguator(self):
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func, py_file):
            path = Path(py_file).resolve()
            if path.with_suffix("") not in _KERNEL_PATHS:
                return None
            return cls(py_func, py_file)

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    if impl is None:  # a numba whose caching machinery moved: compile in memory
        return False
    classes = impl._locator_classes
    if not any(getattr(c, "__name__", "") == "ContentLocator" for c in classes):
        classes.insert(0, ContentLocator)
    return True


def njit(fn=None, *, parallel: bool = False):
    """numba's ``njit`` with this package's settings: cached when a directory is writable, nogil.

    Imports numba: only the kernel modules call it, and only
    :func:`kernel` imports those.
    """
    import numba

    def wrap(f):
        return numba.njit(cache=_install_locator(), nogil=True, parallel=parallel)(f)

    return wrap if fn is None else wrap(fn)


@contextlib.contextmanager
def compiling():
    """Compile with LLVM's SLP vectorizer on (numba leaves it off), under :data:`LOCK`.

    The unrolled lanes of :mod:`factored_reco.recovery._lanes` become SIMD
    code only with it. numba reads the setting whenever it builds its pass
    pipeline, so it matters only while a kernel compiles; a cached kernel
    is loaded as it was compiled.
    """
    from numba.core import config

    with LOCK:
        old = getattr(config, "SLP_VECTORIZE", None)
        config.SLP_VECTORIZE = 1
        try:
            yield
        finally:
            if old is not None:
                config.SLP_VECTORIZE = old


def kernel(name: str):
    """The kernel module ``factored_reco.<name>``, imported (with numba) on first use, its calls guarded.

    Unless ``NUMBA_THREADING_LAYER`` says otherwise, numba is asked for a
    fork-safe thread pool (here its ``workqueue`` layer): with GNU OpenMP, a
    process forked after a parallel kernel ran is terminated as soon as it
    runs one itself (multiprocessing's default start method on Linux). The
    workqueue pool is not re-entrant; :data:`LOCK` serializes the calls.

    The module comes wrapped (:class:`GuardedKernels`): the import and every
    call of a function reached through it hold Ctrl-C and ``SIGTERM``
    (:func:`signals_deferred`), since any call may make numba load or
    compile a specialization it has not seen in this process.
    """
    guarded = _GUARDED.get(name)
    if guarded is not None:
        return guarded
    module = sys.modules.get(f"factored_reco.{name}")
    if module is None:
        with signals_deferred():
            _fork_safe_threads()
            module = importlib.import_module(f"factored_reco.{name}")
    return _GUARDED.setdefault(name, GuardedKernels(module))


class GuardedKernels:
    """A kernel module whose functions run with Ctrl-C and ``SIGTERM`` held until they return.

    A call of a compiled function can make numba load a specialization from
    its cache, or compile one, through callbacks from C in which a signal's
    exception is dropped or turned into a ``SystemError``; and compiled
    code never sees a signal until it returns anyway. So every function
    reached through this wrapper runs inside :func:`signals_deferred`, and a
    Ctrl-C during it is delivered, as an ordinary ``KeyboardInterrupt``, the
    moment it returns. Other attributes (constants, arrays) read and write
    through to the module.

    Examples
    --------
    >>> import types
    >>> mod = types.ModuleType("demo")
    >>> mod.double = lambda x: 2 * x
    >>> mod.SIZE = 3
    >>> g = GuardedKernels(mod)
    >>> g.double(g.SIZE), g.double.__wrapped__ is mod.double
    (6, True)
    >>> g.SIZE = 4
    >>> mod.SIZE
    4
    """

    __slots__ = ("_module", "_calls")

    def __init__(self, module) -> None:
        object.__setattr__(self, "_module", module)
        object.__setattr__(self, "_calls", {})

    def __getattr__(self, name: str):
        value = getattr(self._module, name)
        if not callable(value) or isinstance(value, type):
            return value
        call = self._calls.get(name)
        if call is None or call.__wrapped__ is not value:
            call = self._calls[name] = _held(value)
        return call

    def __setattr__(self, name: str, value) -> None:
        setattr(self._module, name, value)

    def __delattr__(self, name: str) -> None:
        delattr(self._module, name)

    def __repr__(self) -> str:
        return f"<guarded kernels of {self._module.__name__}>"


def _held(fn):
    """``fn`` run inside :func:`signals_deferred`."""

    @functools.wraps(fn, updated=())  # not a Dispatcher's __dict__
    def call(*args, **kwargs):
        with signals_deferred():
            return fn(*args, **kwargs)

    return call


#: kernel name -> its :class:`GuardedKernels`
_GUARDED: dict = {}


@contextlib.contextmanager
def signals_deferred():
    """Hold ``SIGINT`` and ``SIGTERM`` while numba loads or compiles; deliver them after.

    numba loads a kernel through callbacks that llvmlite calls from C
    (ctypes): an exception raised there by a signal handler (Ctrl-C's
    ``KeyboardInterrupt``, the command line's ``SIGTERM``) is printed and
    dropped, and the interrupted command would run on to its end. Inside
    this block the signals are only noted; on exit the handlers are put
    back and each noted signal is raised again, in ordinary code. Outside
    the main thread (where handlers cannot be set) it does nothing.

    Examples
    --------
    >>> import signal
    >>> caught = []
    >>> old = signal.signal(signal.SIGTERM, lambda s, f: caught.append("now"))
    >>> with signals_deferred():
    ...     signal.raise_signal(signal.SIGTERM)
    ...     caught.append("inside")
    >>> caught
    ['inside', 'now']
    >>> _ = signal.signal(signal.SIGTERM, old)
    """
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    old = {sig: signal.signal(sig, lambda s, f: noted.append(s)) for sig in held}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(noted):
            signal.raise_signal(sig)


@functools.lru_cache(maxsize=1)
def _fork_safe_threads() -> None:
    import numba

    if not os.environ.get("NUMBA_THREADING_LAYER"):
        numba.config.THREADING_LAYER = "forksafe"


def threads(tasks: int, work: float, min_work: float = 2e5) -> int:
    """Threads for a parallel kernel: numba's count, at most one per task, one per ``min_work`` units."""
    import numba

    return int(max(1, min(numba.config.NUMBA_NUM_THREADS, tasks, work // min_work)))


def warm(verbose: bool = True) -> dict:
    """Compile (or load from the cache) every kernel on tiny inputs; returns seconds per kernel."""
    out = {}
    t0 = time.perf_counter()
    out["import numba"] = _timed(lambda: importlib.import_module("numba"))
    for name in KERNEL_MODULES[2:]:
        out[name] = _timed(kernel(name).warm)
    out["total"] = time.perf_counter() - t0
    if verbose:
        where = cache_dir()
        print(
            "factored_reco kernels ready in "
            + ", ".join(f"{k} {v:.2f} s" for k, v in out.items())
            + f"; cache: {where if where else 'none writable (compiled in memory)'}"
        )
    return out


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":  # python -m factored_reco.recovery._jit
    if not available():
        print("numba is not installed: the numpy/scipy solvers are used")
        sys.exit(0)
    warm()
