"""How much memory a process may still allocate, and a check before big allocations.

:func:`available_memory` is the smaller of the system's available memory
(``MemAvailable`` in ``/proc/meminfo``) and what the address-space limit
(``ulimit -v``, ``RLIMIT_AS``) leaves above the memory already mapped. Code
that is about to allocate an amount that depends on the input (a model's
state count, a data set's declared shape) compares it with this first, so a
file that asks for terabytes fails with a message instead of a
``MemoryError`` (or the kernel's OOM killer).

Examples
--------
>>> format_bytes(455 * 2**40), format_bytes(1536)
('455 TiB', '1.5 KiB')
>>> available_memory() is None or available_memory() > 0
True
"""

from __future__ import annotations

__all__ = ["available_memory", "format_bytes"]


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _status(key: str) -> int:
    """A size from ``/proc/self/status`` (``VmSize``, ``VmData``) in bytes; 0 when unknown."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def available_memory() -> int | None:
    """Bytes this process can still allocate (an estimate), or ``None`` when unknown."""
    best = _meminfo_available()
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Unix
        return best
    for limit, used in (("RLIMIT_AS", "VmSize"), ("RLIMIT_DATA", "VmData")):
        if not hasattr(resource, limit):
            continue
        soft, _ = resource.getrlimit(getattr(resource, limit))
        if soft != resource.RLIM_INFINITY and soft > 0:
            room = max(soft - _status(used), 0)
            best = room if best is None else min(best, room)
    return best


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units (``'1.5 KiB'``, ``'455 TiB'``)."""
    units = ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    value, unit = float(n), 0
    while value >= 1024 and unit < len(units) - 1:
        value /= 1024
        unit += 1
    if unit == 0:
        return f"{int(value)} bytes"
    return f"{value:.3g} {units[unit]}"
