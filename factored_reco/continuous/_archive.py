"""Typed access to the one archive format (:mod:`factored_reco.data.archive`) for the continuous learners.

Every continuous artefact (the imitation network, the transition model, the
PPO recovery policy, a whole continuous agent) is one archive of
:mod:`factored_reco.data.archive`: numeric ``.npy`` members plus a JSON
metadata record, read with ``allow_pickle=False``. PPO's policy is stored as
its ``state_dict`` tensors (float32 arrays) and the hyperparameters needed
to rebuild it; nothing is unpickled on load (stable-baselines3's own
``PPO.load`` and ``ActorCriticPolicy.load`` unpickle, so they are never used).

Readers check every array against the metadata (dtype, shape, finiteness) and
turn any inconsistency into one :class:`~factored_reco.exceptions.PersistenceError`
naming the file and what is wrong.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from factored_reco import __version__
from factored_reco.data.archive import FORMAT, FORMAT_VERSION, _Archive, _header, _write_archive
from factored_reco.exceptions import PersistenceError

__all__ = ["write_archive", "read_archive", "ArchiveReader", "ArchivedPart"]


def write_archive(path, kind: str, model, meta: dict, arrays: dict) -> Path:
    """Write one archive of ``kind`` for ``model`` (``model`` may be None for model-free parts)."""

    if model is not None:
        head = _header(kind, model)
    else:
        head = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "library_version": __version__,
        }
    head[kind] = meta
    return _write_archive(Path(path), head, arrays)


class ArchiveReader:
    """Checked access to the members of one archive (wraps ``factored_reco.data.archive.Archive``)."""

    def __init__(self, path: str | os.PathLike, kind: str):
        try:
            self.ar = _Archive(path)
        except PersistenceError:
            raise
        except Exception as exc:  # a damaged zip stream (zlib.error, BadZipFile, ...)
            raise PersistenceError(
                f"{path}: not a readable archive ({type(exc).__name__}: {exc}); the file is damaged"
            ) from None
        self.path = self.ar.path
        found = self.ar.meta.get("kind")
        if found != kind:
            raise self.fail(f"holds a {found!r}, not a {kind!r}")
        meta = self.ar.meta.get(kind)
        if not isinstance(meta, dict):
            raise self.fail(f"metadata has no {kind!r} table")
        self.meta = meta

    def fail(self, msg: str) -> PersistenceError:
        return PersistenceError(f"{self.path}: {msg}")

    # ---------------------------------------------------------------- metadata
    def get(self, key: str, types, table: dict | None = None, where: str | None = None):
        table = self.meta if table is None else table
        where = where or self.ar.meta.get("kind")
        if not isinstance(table, dict) or key not in table:
            raise self.fail(f"metadata {where} has no {key!r}")
        v = table[key]
        types = types if isinstance(types, tuple) else (types,)
        if isinstance(v, bool) and bool not in types:
            ok = False
        elif float in types and isinstance(v, int) and not isinstance(v, bool):
            ok = True
        else:
            ok = isinstance(v, types)
        if not ok:
            expected = " or ".join(t.__name__ for t in types)
            raise self.fail(f"metadata {where}.{key} is {v!r}; expected {expected}")
        if isinstance(v, float) and not np.isfinite(v):
            raise self.fail(f"metadata {where}.{key} is {v}; expected a finite number")
        return v

    def positive_int(self, key: str, table: dict | None = None, where: str | None = None) -> int:
        v = self.get(key, int, table, where)
        if v < 1:
            raise self.fail(
                f"metadata {where or self.ar.meta.get('kind')}.{key} is {v}; expected >= 1"
            )
        return v

    # ------------------------------------------------------------------ arrays
    def floats(self, key: str, shape: tuple | None = None, ndim: int | None = None) -> np.ndarray:
        arr = self._member(key)
        if arr.dtype.kind != "f":
            raise self.fail(f"array {key!r} has dtype {arr.dtype}; expected floats")
        self._shape(key, arr, shape, ndim)
        if not np.all(np.isfinite(arr)):
            raise self.fail(f"array {key!r} holds NaN or infinite values")
        return arr

    def ints(
        self, key: str, low: int, high: int, shape: tuple | None = None, ndim: int | None = None
    ):
        arr = self._member(key)
        if arr.dtype.kind not in "iu":
            raise self.fail(f"array {key!r} has dtype {arr.dtype}; expected integers")
        self._shape(key, arr, shape, ndim)
        bad = np.flatnonzero((arr.ravel() < low) | (arr.ravel() > high))
        if len(bad):
            raise self.fail(
                f"{key}[{int(bad[0])}] = {arr.ravel()[bad[0]]} is outside {low}..{high}"
            )
        return arr.astype(np.int64)

    def bounds(self, prefix: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` variables' ``{prefix}lows`` and ``{prefix}highs``, every low below its high."""
        lows = self.floats(prefix + "lows", shape=(k,)).astype(np.float64)
        highs = self.floats(prefix + "highs", shape=(k,)).astype(np.float64)
        if not np.all(lows < highs):
            raise self.fail(f"arrays {prefix}lows/{prefix}highs: every low must be < its high")
        return lows, highs

    def mlp_weights(self, prefix: str, d_in: int, hidden: int, d_out: int) -> dict:
        """The float64 weights ``w1, b1, w2, b2`` of a one-hidden-layer network (:mod:`._mlp`)."""
        shapes = {"w1": (d_in, hidden), "b1": (hidden,), "w2": (hidden, d_out), "b2": (d_out,)}
        return {n: self.floats(prefix + n, shape=sh).astype(np.float64) for n, sh in shapes.items()}

    def has(self, key: str) -> bool:
        return key in self.ar.arrays

    def _member(self, key: str) -> np.ndarray:
        if key not in self.ar.arrays:
            raise self.fail(f"missing array {key!r}")
        return self.ar.arrays[key]

    def _shape(self, key, arr, shape, ndim) -> None:
        if shape is not None and tuple(arr.shape) != tuple(shape):
            raise self.fail(f"array {key!r} has shape {arr.shape}; expected {tuple(shape)}")
        if ndim is not None and arr.ndim != ndim:
            raise self.fail(f"array {key!r} has {arr.ndim} dimensions; expected {ndim}")


def read_archive(path, kind: str) -> ArchiveReader:
    """Open an archive and check that it holds ``kind``."""
    return ArchiveReader(path, kind)


class ArchivedPart:
    """``save``/``load`` of a model-free part (one archive of kind ``ARCHIVE_KIND``).

    The class writes :meth:`to_archive` and reads ``from_archive(reader, meta)``;
    a whole agent stores its parts in its own archive through the same two methods.
    """

    #: The archive's ``kind`` (set by each class).
    ARCHIVE_KIND: str = ""

    def save(self, path: str | os.PathLike) -> Path:
        """Write the fitted part to one archive (``.npz``, no pickle)."""
        meta, arrays = self.to_archive()
        return write_archive(path, self.ARCHIVE_KIND, None, meta, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike):
        """Read a part written by :meth:`save`."""
        reader = read_archive(path, cls.ARCHIVE_KIND)
        return cls.from_archive(reader, reader.meta)
