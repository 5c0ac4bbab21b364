"""The one file format of factored_reco: a pickle-free ``.npz`` archive with JSON metadata.

A saved file is one ``.npz`` archive (read back with ``allow_pickle=False``)
holding numeric arrays and a metadata record: the array ``__meta__``, a
``uint8`` vector of UTF-8 JSON. The metadata carries a format name and
version, the kind of object, the name and
:attr:`~factored_reco.model.factored_model.FactoredModel.content_hash` of the model the object
was fitted for (loading against another is a
:class:`~factored_reco.exceptions.ModelMismatchError`) and a content checksum.
Files are written atomically (a temporary file, then a rename) and byte for
byte the same for the same object. Every fitted object's ``save``/``load``
(recovery solutions, tabular and continuous agents, the continuous learners)
writes and reads this format; the layout is described in ``docs/robustness.md``.

Examples
--------
>>> import tempfile
>>> path = write_archive(tempfile.mkdtemp() + "/x.npz", {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": "demo"}, {"a": np.arange(3)})
>>> ar = Archive(path)
>>> ar.meta["kind"], ar.arrays["a"].tolist()
('demo', [0, 1, 2])
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from factored_reco import __version__
from factored_reco._io import atomic_write, check_input_file, check_output_file, os_reason
from factored_reco.data.npz import read_npz
from factored_reco.exceptions import FactoredRecoError, ParameterError, PersistenceError
from factored_reco.model.factored_model import load_model, require_same_model

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CHECKSUM_ALGORITHM",
    "META_KEY",
    "content_checksum",
    "write_archive",
    "read_metadata",
    "Archive",
]

#: Name recorded in every file written here.
FORMAT = "factored_reco"


#: Version of the layout; files of a newer version are refused. Version 2 added
#: the content checksum; version-1 files (no checksum) are still read, with every
#: invariant checked.
FORMAT_VERSION = 2


#: Algorithm of the content checksum (metadata ``checksum``).
CHECKSUM_ALGORITHM = "sha256"


#: The archive member holding the metadata (UTF-8 JSON as uint8).
META_KEY = "__meta__"


_KINDS = {
    "recovery_solution": "a recovery solution (load it with load_solution)",
    "reco_agent": "a RECO agent (load it with load_agent)",
    "imitation_policy": "an imitation policy (load it with load_agent)",
}


_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


# a fixed time stamp for every archive member, so that saving is reproducible
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _meta_bytes(meta: dict) -> bytes:
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), default=_json_default).encode(
        "utf-8"
    )


def content_checksum(meta: dict, arrays: dict[str, np.ndarray]) -> str:
    """The SHA-256 digest that a saved file's metadata ``checksum`` holds.

    It covers the metadata without its ``checksum`` entry (canonical JSON: sorted
    keys, no spaces) and every array in key order: its name, dtype, shape and
    bytes in C order. :func:`load_solution` and :func:`load_agent` recompute it
    and refuse a file whose content changed after it was saved.

    Examples
    --------
    >>> import numpy as np
    >>> a = content_checksum({"kind": "x"}, {"v": np.arange(3)})
    >>> a == content_checksum({"kind": "x"}, {"v": np.arange(3)}), a == content_checksum({"kind": "x"}, {"v": np.arange(1, 4)})
    (True, False)
    """
    h = hashlib.sha256()
    h.update(_meta_bytes({k: v for k, v in meta.items() if k != "checksum"}))
    for key in sorted(arrays):
        arr = np.ascontiguousarray(arrays[key])
        h.update(b"\0" + key.encode("utf-8") + b"\0" + arr.dtype.str.encode("ascii"))
        h.update(b"\0" + repr(tuple(int(d) for d in arr.shape)).encode("ascii") + b"\0")
        h.update(arr.reshape(-1).view(np.uint8))
    return h.hexdigest()


def _write_archive(path: str | os.PathLike, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    check_output_file(path)
    members = {}
    for key, arr in arrays.items():
        arr = np.ascontiguousarray(arr)
        if arr.dtype.hasobject:  # pragma: no cover - our arrays are numeric
            raise PersistenceError(
                f"{path}: array {key!r} has dtype object; only numeric arrays can be saved"
            )
        members[key] = arr
    meta = json.loads(_meta_bytes(meta))  # plain JSON types, as a reader sees them
    meta["checksum"] = {
        "algorithm": CHECKSUM_ALGORITHM,
        "digest": content_checksum(meta, members),
    }
    members = {META_KEY: np.frombuffer(_meta_bytes(meta), dtype=np.uint8), **members}

    def write(tmp: str) -> None:
        with (
            open(tmp, "wb") as fh,
            zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf,
        ):
            for key, arr in members.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                buf = io.BytesIO()
                np.lib.format.write_array(buf, arr, allow_pickle=False)
                zf.writestr(info, buf.getvalue())

    return atomic_write(path, write)


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return {"__ndarray__": v.tolist(), "dtype": str(v.dtype)}
    raise ParameterError(f"cannot write {type(v).__name__} to JSON")


def _header(kind: str, model) -> dict:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "library_version": __version__,
        "model": {
            "name": model.name,
            "content_hash": model.content_hash,
            "source": str(model.source),
        },
    }


def _dataset_arrays(data, prefix: str) -> tuple[dict, dict[str, np.ndarray]]:
    arrays = {
        "states": data.states,
        "actions": data.actions,
        "next_states": data.next_states,
        "episode": data.episode,
    }
    for key in (
        "rewards",
        "terminated",
        "supervised",
        "explored",
        "failed",
    ):  # the optional columns
        if getattr(data, key, None) is not None:
            arrays[key] = getattr(data, key)
    meta = {"source": str(data.source), "arrays": sorted(arrays)}
    return meta, {prefix + k: np.asarray(v) for k, v in arrays.items()}


def _rng_state(rng: np.random.Generator) -> dict:
    state = rng.bit_generator.state
    if state.get("bit_generator") not in _BIT_GENERATORS:
        raise PersistenceError(
            f"cannot save the state of bit generator {state.get('bit_generator')!r} "
            f"(supported: {', '.join(_BIT_GENERATORS)})"
        )
    return json.loads(json.dumps(state, default=_json_default))


def _seed_meta(seed) -> dict:
    if seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        return {
            "seed": None if seed is None else int(seed),
            "seed_kind": "none" if seed is None else "int",
        }
    return {"seed": None, "seed_kind": type(seed).__name__}


#: Exceptions that a damaged file can raise from numpy, scipy or json while it is
#: rebuilt, after the explicit checks; each becomes one PersistenceError.
_DAMAGE = (
    TypeError,
    ValueError,
    KeyError,
    IndexError,
    AttributeError,
    OverflowError,
    RecursionError,
    ZeroDivisionError,
)


#: The kinds the continuous learners wrote in their own ``.npz`` layout (a ``meta`` JSON member).
_EARLY_CONTINUOUS_KINDS = (
    "ContinuousImitation",
    "AbstractTransition",
    "PPORecovery",
    "ContinuousReco",
)


def _early_continuous_kind(arrays: dict) -> str | None:
    """The kind of a file of the continuous learners' early layout (version 1), or None."""
    raw = arrays.get("meta")
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        return None
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    kind = meta.get("kind") if isinstance(meta, dict) else None
    return kind if kind in _EARLY_CONTINUOUS_KINDS else None


class _Archive:
    """The arrays and metadata of one saved file, with checks that name the file."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        check_input_file(self.path, "file", PersistenceError)
        try:
            with open(self.path, "rb") as fh:
                magic = fh.read(4)
        except OSError as exc:
            raise self.fail(f"cannot read the file: {os_reason(exc)}") from None
        if not magic.startswith(b"PK"):
            raise PersistenceError(
                f"{self.path}: not a file saved by factored_reco (expected an .npz zip archive; "
                f"the file starts with {magic!r})"
            )
        self.arrays = read_npz(self.path, PersistenceError, "file")
        early = _early_continuous_kind(self.arrays)
        if META_KEY not in self.arrays and early is not None:
            raise PersistenceError(
                f"{self.path}: a {early} saved by an early version of factored_reco (its own .npz "
                "layout, before the one archive format); it cannot be read any more: fit it again "
                "and save it with .save(path)"
            )
        if META_KEY not in self.arrays:
            raise PersistenceError(
                f"{self.path}: has no {META_KEY} array, so it was not written by factored_reco "
                f"(arrays: {', '.join(sorted(self.arrays)) or 'none'}); a data set is read with Dataset.load"
            )
        raw = self.arrays.pop(META_KEY)
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise PersistenceError(
                f"{self.path}: {META_KEY} must be a 1-D uint8 array; got {raw.dtype} {raw.shape}"
            )
        try:
            meta = json.loads(raw.tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise PersistenceError(f"{self.path}: {META_KEY} is not UTF-8 JSON ({exc})") from None
        except RecursionError:
            raise PersistenceError(f"{self.path}: {META_KEY} is JSON nested too deep") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise PersistenceError(
                f"{self.path}: metadata format is {found!r}; expected {FORMAT!r}"
            )
        version = meta.get("format_version")
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise PersistenceError(
                f"{self.path}: format_version must be a positive integer; got {version!r}"
            )
        if version > FORMAT_VERSION:
            raise PersistenceError(
                f"{self.path}: written in format version {version}, newer than this factored_reco reads "
                f"(versions 1..{FORMAT_VERSION}); upgrade factored_reco"
            )
        self.meta = meta
        self.version = version

    def fail(self, msg: str) -> PersistenceError:
        return PersistenceError(f"{self.path}: {msg}")

    def verify_checksum(self) -> None:
        """Recompute the content checksum (format version 2 and later)."""
        if self.version < 2:
            return  # version 1 had no checksum; the invariants were checked
        entry = self.meta.get("checksum")
        if (
            not isinstance(entry, dict)
            or entry.get("algorithm") != CHECKSUM_ALGORITHM
            or not isinstance(entry.get("digest"), str)
        ):
            raise self.fail(
                f"metadata has no {CHECKSUM_ALGORITHM} content checksum (format version "
                f"{self.version} requires one); the file is damaged"
            )
        digest = content_checksum(self.meta, self.arrays)
        if digest != entry["digest"]:
            raise self.fail(
                f"content checksum mismatch (stored {entry['digest'][:12]}, content "
                f"{digest[:12]}): the file was changed or damaged after it was saved"
            )

    def field(self, table: dict, key: str, types, where: str):
        if key not in table:
            raise self.fail(f"metadata {where} has no {key!r}")
        v = table[key]
        types = types if isinstance(types, tuple) else (types,)
        if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
            expected = " or ".join(t.__name__ for t in types)
            raise self.fail(
                f"metadata {where}.{key} has type {type(v).__name__}; expected {expected}"
            )
        return v

    def number(self, table: dict, key: str, where: str, low: float, high: float, *, open_=True):
        """A finite number in ``(low, high)`` (``[low, high]`` with ``open_=False``)."""
        v = self.field(table, key, (int, float), where)
        ok = math.isfinite(v) and ((low < v < high) if open_ else (low <= v <= high))
        if not ok:
            span = f"({low}, {high})" if open_ else f"[{low}, {high}]"
            raise self.fail(f"metadata {where}.{key} = {v!r} is not a finite number in {span}")
        return float(v)

    def require_kind(self, kinds: tuple[str, ...], loader: str) -> str:
        kind = self.meta.get("kind")
        if kind not in kinds:
            what = (
                _KINDS.get(kind, f"an object of unknown kind {kind!r}")
                if isinstance(kind, str)
                else f"an object of kind {kind!r}"
            )
            wanted = " or ".join(_KINDS[k].split(" (")[0] for k in kinds)
            raise self.fail(f"holds {what}, not {wanted}; {loader} cannot read it")
        return kind

    def check_model(self, model) -> None:
        saved = self.meta.get("model")
        if not isinstance(saved, dict) or not isinstance(saved.get("content_hash"), str):
            raise self.fail("metadata has no model content_hash")
        require_same_model(
            saved,
            model,
            where=str(self.path),
            what="",
            verb="saved for",
            against="for model ",
            fix="load it with the model it was saved with",
            saved=True,
        )

    def array(self, key: str, kinds: str, ndim: int, shape: tuple | None = None) -> np.ndarray:
        if key not in self.arrays:
            raise self.fail(f"missing array {key!r}")
        arr = self.arrays[key]
        if arr.dtype.kind not in kinds or arr.ndim != ndim:
            raise self.fail(
                f"array {key!r} has dtype {arr.dtype} and {arr.ndim} dimensions; expected "
                f"{ndim} dimension(s) of kind {kinds!r}"
            )
        if shape is not None and arr.shape != shape:
            raise self.fail(f"array {key!r} has shape {arr.shape}; the model needs {shape}")
        return arr

    def ints_in(self, key: str, arr: np.ndarray, low: int, high: int) -> np.ndarray:
        bad = np.flatnonzero((arr.ravel() < low) | (arr.ravel() > high))
        if len(bad):
            raise self.fail(
                f"{key}[{int(bad[0])}] = {arr.ravel()[bad[0]]} is outside {low}..{high}"
            )
        return arr.astype(np.int64)


def read_metadata(path: str | os.PathLike) -> dict:
    """The JSON metadata of a saved file (format, version, kind, model, checksum, ...)."""
    return _Archive(path).meta


def _model(model):
    return load_model(model)


def _guarded(path, fn):
    """Run a loader; a damaged file that slips past the explicit checks is one PersistenceError."""
    try:
        return fn()
    except FactoredRecoError:
        raise
    except MemoryError:
        raise PersistenceError(f"{path}: the saved arrays do not fit in memory") from None
    except _DAMAGE as exc:
        raise PersistenceError(
            f"{path}: damaged file ({type(exc).__name__}: {str(exc)[:200]})"
        ) from None


def _restore_rng(ar: _Archive, state: Any) -> np.random.Generator:
    if not isinstance(state, dict) or state.get("bit_generator") not in _BIT_GENERATORS:
        raise ar.fail(
            f"metadata imitation.rng_state is not the state of one of {', '.join(_BIT_GENERATORS)}"
        )

    def arrays_back(v):
        if isinstance(v, dict):
            if set(v) == {"__ndarray__", "dtype"}:
                return np.array(v["__ndarray__"], dtype=v["dtype"])
            return {k: arrays_back(x) for k, x in v.items()}
        return v

    bitgen = getattr(np.random, state["bit_generator"])()
    try:
        bitgen.state = arrays_back(state)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise ar.fail(f"metadata imitation.rng_state cannot be restored ({exc})") from None
    return np.random.Generator(bitgen)


def _seed(ar: _Archive, table: dict, where: str):
    kind = table.get("seed_kind", "int" if isinstance(table.get("seed"), int) else "none")
    seed = table.get("seed")
    if kind == "int":
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ar.fail(f"metadata {where}.seed must be an integer >= 0; got {seed!r}")
        return seed
    if seed is not None:
        raise ar.fail(
            f"metadata {where}.seed must be null when seed_kind is {kind!r}; got {seed!r}"
        )
    return None


#: The public names of the writer and the reader.
write_archive = _write_archive
Archive = _Archive
