"""Save and load recovery solutions and fitted tabular agents, without pickle.

A saved file is one ``.npz`` archive (read back with ``allow_pickle=False``)
holding numeric arrays and a metadata record: the array ``__meta__``, a
``uint8`` vector of UTF-8 JSON. The metadata carries a format name and
version, the kind of object, and the name and
:attr:`~factored_reco.model.FactoredModel.content_hash` of the model the object
was fitted for; loading against a model with another hash is refused with a
:class:`~factored_reco.exceptions.PersistenceError`. Files are written
atomically (a temporary file, then a rename) and byte for byte the same for
the same object. The layout is described in ``docs/robustness.md``.

Examples
--------
>>> import tempfile, numpy as np
>>> from factored_reco import load_model, Dataset, RecoveryMDP, RecoAgent
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1], [0, 1, 2, 1]], actions=[2, 0],
...                next_states=[[0, 1, 0, 1], [1, 1, 2, 1]])
>>> sol = RecoveryMDP.build(model, data, "xy").solve(0.95)
>>> path = tempfile.mkdtemp() + "/xy.npz"
>>> _ = save_solution(sol, path)
>>> again = load_solution(path, model)
>>> bool(np.array_equal(again.values, sol.values)), again.policy([[0, 0, 2, 1]])
(True, array([2]))
>>> read_metadata(path)["kind"], read_metadata(path)["format_version"]
('recovery_solution', 2)
>>> agent = RecoAgent(model, data, abstractions=["y", "xy"], seed=0)
>>> _ = save_agent(agent, path)
>>> load_agent(path, model).act([0, 0, 2, 1])
2
>>> load_agent(path, "taxi_rainy")
Traceback (most recent call last):
...
factored_reco.exceptions.ModelMismatchError: ...xy.npz: saved for model 'taxi' (content hash ...), not for model 'taxi_rainy' (...); load it with the model it was saved with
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
from factored_reco._npz import read_npz
from factored_reco.dataset import OPTIONAL_KEYS, AbstractData, Dataset
from factored_reco.exceptions import FactoredRecoError, ParameterError, PersistenceError
from factored_reco.model import load_model, require_same_model
from factored_reco.space import AbstractionIndex, FactoredSpace

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "META_KEY",
    "content_checksum",
    "save_solution",
    "load_solution",
    "save_agent",
    "load_agent",
    "read_metadata",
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
_AGENT_CLASSES = ("RecoAgent", "DynamicReco")
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
# a fixed time stamp for every archive member, so that saving is reproducible
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# --------------------------------------------------------------------- writing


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


def _solution_arrays(solution, prefix: str) -> tuple[dict, dict[str, np.ndarray]]:
    mdp = solution.mdp
    ab = mdp.abstract
    rows, cols, probs, acts = [], [], [], []
    for a, P in enumerate(mdp.transitions):
        coo = P.tocoo()
        rows.append(coo.row.astype(np.int64))
        cols.append(coo.col.astype(np.int64))
        probs.append(coo.data.astype(np.float64))
        acts.append(np.full(coo.nnz, a, dtype=np.int64))
    meta = {
        "variables": list(mdp.variables),
        "gamma": float(solution.gamma),
        "method": solution.method,
        "iterations": int(solution.iterations),
        "residual": float(solution.residual),
        "converged": bool(getattr(solution, "converged", True)),
        "deterministic": bool(mdp.deterministic),
    }
    arrays = {
        "values": np.asarray(solution.values, dtype=np.float64),
        "distance": np.asarray(solution.distance),  # int16 or int32, as the solver stored it
        "policy_table": np.asarray(solution.policy_table),
        "goal": np.asarray(mdp.goal, dtype=bool),
        "abstract_states": np.asarray(ab.states, dtype=np.int64),
        "abstract_actions": np.asarray(ab.actions, dtype=np.int64),
        "abstract_next_states": np.asarray(ab.next_states, dtype=np.int64),
        "abstract_contexts": np.asarray(ab.contexts, dtype=np.int64),
        "transition_action": np.concatenate(acts),
        "transition_row": np.concatenate(rows),
        "transition_col": np.concatenate(cols),
        "transition_prob": np.concatenate(probs),
    }
    return meta, {prefix + k: v for k, v in arrays.items()}


def _dataset_arrays(data, prefix: str) -> tuple[dict, dict[str, np.ndarray]]:
    arrays = {
        "states": data.states,
        "actions": data.actions,
        "next_states": data.next_states,
        "episode": data.episode,
    }
    if data.rewards is not None:
        arrays["rewards"] = data.rewards
    if data.terminated is not None:
        arrays["terminated"] = data.terminated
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


def save_solution(solution, path: str | os.PathLike) -> Path:
    """Save a :class:`~factored_reco.recovery.RecoverySolution` as ``.npz`` + JSON metadata.

    The file holds the values, exact distances, recovery policy and goal set
    over all ground states, the abstract data and the abstract transition
    matrices, so that :func:`load_solution` rebuilds the same solution and its
    :class:`~factored_reco.recovery.RecoveryMDP`.

    Parameters
    ----------
    solution : RecoverySolution
    path : path-like
        Where to write (atomically); conventionally ending in ``.npz``.

    Returns
    -------
    Path
    """
    from factored_reco.recovery import RecoverySolution

    if not isinstance(solution, RecoverySolution):
        raise PersistenceError(
            f"save_solution needs a RecoverySolution; got {type(solution).__name__}"
        )
    meta = _header("recovery_solution", solution.mdp.model)
    meta["solution"], arrays = _solution_arrays(solution, "")
    return _write_archive(path, meta, arrays)


def save_agent(agent, path: str | os.PathLike) -> Path:
    """Save a fitted :class:`~factored_reco.policies.RecoAgent` (or ``DynamicReco``) or ``ImitationPolicy``.

    The file holds the expert data, the imitation counts ``N(s, a)``, every
    recovery solution (as :func:`save_solution` does) and the state of the
    imitation policy's random generator, so that the loaded agent acts
    exactly as the original would from the moment it was saved.

    Raises
    ------
    NotFittedError
        The agent was not fitted.
    PersistenceError
        Not a tabular agent of a supported class.
    """
    from factored_reco.policies import ImitationPolicy, RecoAgent

    if isinstance(agent, RecoAgent):
        agent._check_fitted("solutions_")
        meta = _header("reco_agent", agent.model)
        meta["agent"] = {
            "class": type(agent).__name__
            if type(agent).__name__ in _AGENT_CLASSES
            else "RecoAgent",
            # the abstractions in use (abstractions="safe" keeps only some, or the full state)
            "abstractions": [list(a) for a in getattr(agent, "abstractions_", agent._candidates)],
            "gamma": float(agent.gamma),
            "greedy": bool(agent.greedy),
            "method": agent.method,
            **_seed_meta(agent.seed),
            "n_solutions": len(agent.solutions_),
        }
        imitation = agent.imitation_
        arrays: dict[str, np.ndarray] = {}
        sols = []
        for i, sol in enumerate(agent.solutions_):
            m, a = _solution_arrays(sol, f"solution{i}.")
            sols.append(m)
            arrays.update(a)
        meta["solutions"] = sols
    elif isinstance(agent, ImitationPolicy):
        agent._check_fitted("data_")
        imitation = agent
        meta = _header("imitation_policy", agent.data_.model)
        arrays = {}
    else:
        raise PersistenceError(
            f"save_agent can save RecoAgent, DynamicReco and ImitationPolicy; got {type(agent).__name__}"
        )
    meta["imitation"] = {
        "greedy": bool(imitation.greedy),
        **_seed_meta(imitation.seed),
        "rng_state": _rng_state(imitation.rng_),
    }
    meta["data"], data_arrays = _dataset_arrays(imitation.data_, "data.")
    arrays.update(data_arrays)
    arrays["imitation.action_counts"] = np.asarray(imitation.data_.action_counts, dtype=np.int64)
    return _write_archive(path, meta, arrays)


# --------------------------------------------------------------------- reading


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
                f"{self.path}: not a file saved by factored_reco.persistence (expected an .npz zip archive; "
                f"the file starts with {magic!r})"
            )
        self.arrays = read_npz(self.path, PersistenceError, "file")
        if META_KEY not in self.arrays:
            raise PersistenceError(
                f"{self.path}: has no {META_KEY} array, so it was not written by factored_reco.persistence "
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


def _first(mask: np.ndarray) -> tuple[int, int]:
    r, c = np.argwhere(mask)[0]
    return int(r), int(c)


def _check_solution(ar: _Archive, prefix: str, mdp, values, distance, policy, gamma, method):
    """Every invariant of a recovery solution, against its own MDP (Definition 1 of the paper).

    Values in [0, 1], 1 exactly on the goal, 0 where S_D is out of reach and at
    most ``gamma ** d`` elsewhere (``= gamma ** d`` for BFS solutions); distances
    are exactly the reverse-BFS distances over the transitions of positive
    probability; the policy is REQUEST exactly outside S_P and, in S_P, an
    action that moves one step closer (BFS) or that reaches S_D (VI).
    """
    goal = mdp.goal
    n, m = goal.shape
    if (
        not np.all(np.isfinite(values))
        or values.min(initial=0.0) < 0
        or values.max(initial=0.0) > 1
    ):
        bad = ~np.isfinite(values) | (values < 0) | (values > 1)
        r, c = _first(bad)
        raise ar.fail(
            f"{prefix}values[{r}, {c}] = {float(values[r, c])!r} is not a value in [0, 1]"
        )
    D = distance.astype(np.int64)
    for mask, what in (
        ((D == 0) != goal, "distance is 0 exactly on S_D (the goal)"),
        (goal & (values != 1.0), "values are 1 on S_D"),
        ((D < 0) & (values != 0.0), "values are 0 where S_D is out of reach (distance -1)"),
        ((D > 0) != (policy >= 0), "the policy acts exactly on S_P (distance > 0)"),
    ):
        if mask.any():
            r, c = _first(mask)
            raise ar.fail(
                f"{prefix}: entry [{r}, {c}] breaks the invariant that {what} "
                f"(goal {bool(goal[r, c])}, distance {int(D[r, c])}, value {float(values[r, c])!r}, "
                f"policy {int(policy[r, c])}); the file is damaged"
            )
    bound = np.zeros((n, m))
    reach = D >= 0
    bound[reach] = np.power(gamma, D[reach].astype(np.float64))
    if method == "bfs":
        bad = reach & ~np.isclose(values, bound, rtol=1e-12, atol=0.0)
        what = "values are gamma ** distance (a BFS solution)"
    else:
        bad = reach & (values > bound * (1 + 1e-12))
        what = "values are at most gamma ** distance"
    if bad.any():
        r, c = _first(bad)
        raise ar.fail(
            f"{prefix}: entry [{r}, {c}] breaks the invariant that {what} "
            f"(value {float(values[r, c])!r}, distance {int(D[r, c])}, gamma {gamma}); the file is damaged"
        )
    del bound
    # distances: d(s) <= d(s') + 1 on every positive-probability move from a non-goal pair, and
    # some move reaches d(s) - 1 (together: exactly the reverse-BFS distances); the policy's
    # action moves one step closer (BFS) or reaches S_D with positive probability (VI)
    witness = goal | (D < 0)
    big = np.iinfo(np.int64).max // 4
    Dn = np.where(D >= 0, D, big)
    for a, P in enumerate(mdp.transitions):
        P = P.tocsr()
        degree = np.diff(P.indptr)
        rows = np.repeat(np.arange(n), degree)
        cols = P.indices.astype(np.int64)
        has = np.flatnonzero(degree)  # rows with at least one move, in order
        starts = P.indptr[has]
        step = max(1, (1 << 22) // max(len(rows), 1))
        for c0 in range(0, m, step):
            sl = slice(c0, min(m, c0 + step))
            okrow = np.zeros((n, sl.stop - sl.start), dtype=bool)
            if len(rows):
                dr, dc = Dn[rows, sl], Dn[cols, sl]
                bad = ~goal[rows, sl] & (dc < big) & (dr > dc + 1)
                if bad.any():
                    e, c = _first(bad)
                    raise ar.fail(
                        f"{prefix}distance[{int(rows[e])}, {c0 + c}] = {int(D[rows[e], c0 + c])}, "
                        f"but action {a} moves to abstract state {int(cols[e])} at distance "
                        f"{int(D[cols[e], c0 + c])}; the distances are not the BFS distances "
                        "(the file is damaged)"
                    )
                hit = (dr < big) & (dc == dr - 1)
                witness[has, sl] |= np.logical_or.reduceat(hit, starts, axis=0)
                ok = hit if method == "bfs" else dc < big
                okrow[has] = np.logical_or.reduceat(ok, starts, axis=0)
            badp = (policy[:, sl] == a) & ~okrow
            if badp.any():
                r, c = _first(badp)
                need = "one step closer to" if method == "bfs" else "towards"
                raise ar.fail(
                    f"{prefix}policy_table[{r}, {c0 + c}] = {a} does not move {need} S_D "
                    "(the file is damaged)"
                )
    if not witness.all():
        r, c = _first(~witness)
        raise ar.fail(
            f"{prefix}distance[{r}, {c}] = {int(D[r, c])}, but no move reaches distance "
            f"{int(D[r, c]) - 1}; the distances are not the BFS distances (the file is damaged)"
        )


def _bellman_check(ar: _Archive, prefix: str, mdp, values, distance, gamma, residual) -> None:
    """A converged value-iteration solution satisfies ``V = gamma max_a P_a V`` off the goal."""
    rec = distance > 0
    if not rec.any():
        return
    best = np.zeros_like(values)
    for P in mdp.transitions:
        np.maximum(best, gamma * (P.tocsr() @ values), out=best)
    err = np.abs(np.where(rec, best - values, 0.0))
    tol = max(10.0 * residual, 1e-9)
    if err.max() > tol:
        r, c = _first(err > tol)
        raise ar.fail(
            f"{prefix}values[{r}, {c}] = {float(values[r, c])!r} is not the value-iteration fixed point "
            f"(Bellman error {err[r, c]:.3g} > {tol:.3g}); the file is damaged"
        )


def _load_solution_part(ar: _Archive, model, meta: Any, prefix: str, where: str, data=None):
    import scipy.sparse as sp

    from factored_reco.recovery import RecoveryMDP, RecoverySolution

    if not isinstance(meta, dict):
        raise ar.fail(f"metadata {where} must be a table; got {type(meta).__name__}")
    variables = ar.field(meta, "variables", list, where)
    try:
        names = model.abstraction(list(variables))
    except FactoredRecoError as exc:
        raise ar.fail(f"metadata {where}.variables: {exc}") from None
    if list(names) != list(variables):
        raise ar.fail(f"metadata {where}.variables {variables} are not in model order")
    gamma = ar.number(meta, "gamma", where, 0.0, 1.0)
    method = ar.field(meta, "method", str, where)
    if method not in ("bfs", "vi"):
        raise ar.fail(f"metadata {where}.method is {method!r}; expected 'bfs' or 'vi'")
    deterministic = bool(ar.field(meta, "deterministic", bool, where))
    iterations = ar.field(meta, "iterations", int, where)
    if iterations < 0:
        raise ar.fail(f"metadata {where}.iterations = {iterations} is negative")
    residual = ar.number(meta, "residual", where, 0.0, math.inf, open_=False)
    converged = meta.get("converged", True)
    if not isinstance(converged, bool):
        raise ar.fail(f"metadata {where}.converged must be true or false; got {converged!r}")
    index = AbstractionIndex(FactoredSpace(model.sizes), [model.variable_index(n) for n in names])
    n, m, A = index.n_abstract, index.n_context, model.n_actions
    shape = (n, m)
    values = ar.array(prefix + "values", "f", 2, shape).astype(np.float64)
    distance = ar.array(prefix + "distance", "iu", 2, shape)
    ar.ints_in(prefix + "distance", distance, -1, n * m)
    policy = ar.array(prefix + "policy_table", "iu", 2, shape)
    ar.ints_in(prefix + "policy_table", policy, -1, A - 1)
    goal = ar.array(prefix + "goal", "b", 2, shape)
    ab = {}
    for key, high in (
        ("states", n - 1),
        ("actions", A - 1),
        ("next_states", n - 1),
        ("contexts", m - 1),
    ):
        arr = ar.array(prefix + "abstract_" + key, "iu", 1)
        ab[key] = ar.ints_in(prefix + "abstract_" + key, arr, 0, high)
    if len({len(v) for v in ab.values()}) != 1:
        raise ar.fail(f"arrays {prefix}abstract_* have different lengths")
    t_act = ar.ints_in(
        prefix + "transition_action", ar.array(prefix + "transition_action", "iu", 1), 0, A - 1
    )
    t_row = ar.ints_in(
        prefix + "transition_row", ar.array(prefix + "transition_row", "iu", 1), 0, n - 1
    )
    t_col = ar.ints_in(
        prefix + "transition_col", ar.array(prefix + "transition_col", "iu", 1), 0, n - 1
    )
    t_prob = ar.array(prefix + "transition_prob", "f", 1)
    if not (len(t_act) == len(t_row) == len(t_col) == len(t_prob)):
        raise ar.fail(f"arrays {prefix}transition_* have different lengths")
    if not np.all((t_prob > 0) & (t_prob <= 1)):
        raise ar.fail(f"array {prefix}transition_prob holds values outside (0, 1]")
    if data is not None:
        # an agent's solutions belong to its data set: the same abstract data
        own = data.abstract(names)
        for key in ("states", "actions", "next_states", "contexts"):
            if not np.array_equal(ab[key], getattr(own, key)):
                raise ar.fail(
                    f"array {prefix}abstract_{key} does not match the saved data set "
                    f"abstracted to {', '.join(names)} (the file is damaged)"
                )
    abstract = AbstractData(variables=names, index=index, n_actions=A, **ab)
    # the transitions are the maximum-likelihood estimates of the abstract data (Definition 1)
    rebuilt = _abstract_transitions(abstract, n, A)
    order = np.lexsort((t_col, t_row, t_act))
    stored = (t_act[order], t_row[order], t_col[order])
    if (
        len(order) != len(rebuilt[0])
        or not all(np.array_equal(x, y) for x, y in zip(stored, rebuilt[:3]))
        or not np.allclose(t_prob[order], rebuilt[3], rtol=1e-12, atol=0)
    ):
        raise ar.fail(
            f"arrays {prefix}transition_* are not the maximum-likelihood transitions of "
            f"{prefix}abstract_* (the file is damaged)"
        )
    sa = rebuilt[0] * n + rebuilt[1]
    if deterministic != bool(np.all(np.bincount(sa, minlength=1) <= 1)):
        raise ar.fail(
            f"metadata {where}.deterministic = {deterministic} does not match the transitions"
        )
    if method == "bfs" and not deterministic:
        raise ar.fail(f"metadata {where}.method is 'bfs' but the transitions are stochastic")
    expected_goal = np.zeros(shape, dtype=bool)
    expected_goal[ab["states"], ab["contexts"]] = True
    if not np.array_equal(goal, expected_goal):
        r, c = _first(goal != expected_goal)
        raise ar.fail(
            f"array {prefix}goal[{r}, {c}] = {bool(goal[r, c])} does not match the abstract data "
            "(S_D is where the data has transitions)"
        )
    transitions = [
        sp.csr_matrix((t_prob[t_act == a], (t_row[t_act == a], t_col[t_act == a])), shape=(n, n))
        for a in range(A)
    ]
    mdp = RecoveryMDP(model, abstract, goal.astype(bool), transitions, deterministic)
    _check_solution(ar, prefix, mdp, values, distance, policy, gamma, method)
    if method == "vi" and converged:
        _bellman_check(ar, prefix, mdp, values, distance, gamma, residual)
    sol = RecoverySolution(
        mdp=mdp,
        gamma=gamma,
        values=values,
        distance=distance if distance.dtype in (np.int16, np.int32) else distance.astype(np.int32),
        policy_table=policy,
        method=method,
        iterations=iterations,
        residual=residual,
        converged=converged,
    )
    return sol


def _abstract_transitions(abstract, n: int, A: int):
    """``(action, row, col, prob)`` of the MLE transitions, sorted, as RecoveryMDP.build makes them."""
    s, a, s2, cnt = abstract.transition_counts()
    sa = a * n + s
    tot = np.bincount(sa, weights=cnt, minlength=n * A)
    prob = cnt / tot[sa]
    order = np.lexsort((s2, s, a))
    return a[order], s[order], s2[order], prob[order]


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


def load_solution(path: str | os.PathLike, model) -> Any:
    """Load a file written by :func:`save_solution`.

    Every array is checked against the model (dtype, shape, range), the
    solution against its own recovery MDP (values in [0, 1], exact distances,
    a policy that moves towards the data, transitions that are the
    maximum-likelihood estimates of the stored abstract data), and the whole
    content against its checksum.

    Parameters
    ----------
    path : path-like
    model : FactoredModel or str
        The model the solution was computed for (a path or bundled name is loaded).

    Returns
    -------
    RecoverySolution

    Raises
    ------
    PersistenceError
        Not such a file, a newer format version, another kind of object, a
        different model (content hash), arrays that do not fit the model, a
        broken invariant, or a checksum that does not match.
    """
    model = _model(model)

    def load():
        ar = _Archive(path)
        ar.require_kind(("recovery_solution",), "load_solution")
        ar.check_model(model)
        sol = _load_solution_part(ar, model, ar.meta.get("solution"), "", "solution")
        ar.verify_checksum()
        return sol

    return _guarded(path, load)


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


def _load_imitation(ar: _Archive, model):
    from factored_reco.policies import ImitationPolicy

    dmeta = ar.meta.get("data")
    imeta = ar.meta.get("imitation")
    if not isinstance(dmeta, dict) or not isinstance(imeta, dict):
        raise ar.fail("metadata has no data/imitation tables")
    kwargs = {}
    for key in ("states", "actions", "next_states", "episode") + OPTIONAL_KEYS:
        if "data." + key in ar.arrays:
            kwargs[key] = ar.arrays["data." + key]
        elif key in ("states", "actions", "next_states"):
            raise ar.fail(f"missing array 'data.{key}'")
    try:
        data = Dataset(model, **kwargs, source=str(dmeta.get("source", ar.path)))
    except FactoredRecoError as exc:
        raise ar.fail(f"the saved data set does not fit model {model.name!r}: {exc}") from None
    greedy = bool(ar.field(imeta, "greedy", bool, "imitation"))
    seed = _seed(ar, imeta, "imitation")
    imitation = ImitationPolicy(greedy=greedy, seed=seed).fit(data)
    counts = ar.array("imitation.action_counts", "iu", 2, imitation.data_.action_counts.shape)
    if not np.array_equal(counts, data.action_counts):
        raise ar.fail(
            "imitation.action_counts does not match the saved data set (the file is corrupt)"
        )
    imitation.rng_ = _restore_rng(ar, imeta.get("rng_state"))
    return data, imitation


def load_agent(path: str | os.PathLike, model) -> Any:
    """Load a file written by :func:`save_agent`.

    The checks of :func:`load_solution` apply to every solution; besides, each
    solution must belong to the saved data set, the abstractions must be the
    solutions' (in the order the agent uses them), the imitation counts must
    match the data, and the checksum must match the content.

    Parameters
    ----------
    path : path-like
    model : FactoredModel or str
        The model the agent was fitted for.

    Returns
    -------
    RecoAgent, DynamicReco or ImitationPolicy
        Fitted, with the random state it had when it was saved.

    Raises
    ------
    PersistenceError
        As :func:`load_solution`.
    """
    model = _model(model)
    return _guarded(path, lambda: _load_agent(path, model))


def _load_agent(path, model):
    from factored_reco import policies

    ar = _Archive(path)
    kind = ar.require_kind(("reco_agent", "imitation_policy"), "load_agent")
    ar.check_model(model)
    data, imitation = _load_imitation(ar, model)
    if kind == "imitation_policy":
        ar.verify_checksum()
        return imitation
    ameta = ar.meta.get("agent")
    if not isinstance(ameta, dict):
        raise ar.fail("metadata has no agent table")
    cls_name = ar.field(ameta, "class", str, "agent")
    if cls_name not in _AGENT_CLASSES:
        raise ar.fail(
            f"metadata agent.class is {cls_name!r}; expected one of {', '.join(_AGENT_CLASSES)}"
        )
    abstractions = ar.field(ameta, "abstractions", list, "agent")
    if not abstractions or not all(isinstance(a, list) for a in abstractions):
        raise ar.fail("metadata agent.abstractions must be a non-empty list of variable lists")
    sol_meta = ar.meta.get("solutions")
    if not isinstance(sol_meta, list) or len(sol_meta) != len(abstractions):
        raise ar.fail("metadata solutions must list one solution per abstraction")
    n_solutions = ameta.get("n_solutions", len(sol_meta))
    if n_solutions != len(sol_meta):
        raise ar.fail(
            f"metadata agent.n_solutions = {n_solutions!r} but {len(sol_meta)} solutions are listed"
        )
    method = ar.field(ameta, "method", str, "agent")
    gamma = ar.number(ameta, "gamma", "agent", 0.0, 1.0)
    greedy = bool(ar.field(ameta, "greedy", bool, "agent"))
    if greedy != imitation.greedy:
        raise ar.fail("metadata agent.greedy does not match imitation.greedy")
    try:
        agent = getattr(policies, cls_name)(
            model,
            None,
            abstractions=[list(a) for a in abstractions],
            gamma=gamma,
            greedy=greedy,
            seed=_seed(ar, ameta, "agent"),
            method=method,
        )
    except FactoredRecoError as exc:
        raise ar.fail(f"metadata agent does not fit model {model.name!r}: {exc}") from None
    solutions = [
        _load_solution_part(ar, model, m, f"solution{i}.", f"solutions[{i}]", data=data)
        for i, m in enumerate(sol_meta)
    ]
    # the solutions are the agent's abstractions, coarsest first (ties: the order given)
    sizes = [model.abstract_size(list(a)) for a in agent._candidates]
    order = sorted(range(len(sizes)), key=lambda i: -sizes[i])
    expected = [agent._candidates[i] for i in order]
    found = [s.mdp.variables for s in solutions]
    if found != expected:
        raise ar.fail(
            f"the solutions are for {[list(v) for v in found]}, but the agent's abstractions "
            f"are {[list(v) for v in expected]} (coarsest first); the file is damaged"
        )
    for i, sol in enumerate(solutions):
        if sol.gamma != gamma:
            raise ar.fail(f"solutions[{i}].gamma = {sol.gamma} differs from agent.gamma = {gamma}")
        want = {"bfs": "bfs", "vi": "vi"}.get(method, "bfs" if sol.mdp.deterministic else "vi")
        if sol.method != want:
            raise ar.fail(
                f"solutions[{i}].method = {sol.method!r}, but agent.method {method!r} gives {want!r}"
            )
    ar.verify_checksum()
    agent.solutions_ = solutions
    agent.abstractions_ = [tuple(s.mdp.variables) for s in solutions]
    agent.imitation_ = imitation
    agent.data_ = data
    return agent
