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
('recovery_solution', 1)
>>> agent = RecoAgent(model, data, abstractions=["y", "xy"], seed=0)
>>> _ = save_agent(agent, path)
>>> load_agent(path, model).act([0, 0, 2, 1])
2
>>> load_agent(path, "taxi_rainy")
Traceback (most recent call last):
...
factored_reco.exceptions.PersistenceError: ...xy.npz: saved for model 'taxi' (content hash ...), not for model 'taxi_rainy' (...); load it with the model it was saved with
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from factored_reco.exceptions import FactoredRecoError, PersistenceError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "META_KEY",
    "save_solution",
    "load_solution",
    "save_agent",
    "load_agent",
    "read_metadata",
]

#: Name recorded in every file written here.
FORMAT = "factored_reco"
#: Version of the layout; files of a newer version are refused.
FORMAT_VERSION = 1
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


def _write_archive(path: str | os.PathLike, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    from factored_reco._io import atomic_write

    meta_bytes = json.dumps(
        meta, sort_keys=True, separators=(",", ":"), default=_json_default
    ).encode("utf-8")
    members = {META_KEY: np.frombuffer(meta_bytes, dtype=np.uint8)}
    for key, arr in arrays.items():
        arr = np.ascontiguousarray(arr)
        if arr.dtype.hasobject:  # pragma: no cover - our arrays are numeric
            raise PersistenceError(
                f"{path}: array {key!r} has dtype object; only numeric arrays can be saved"
            )
        members[key] = arr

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
    raise TypeError(f"cannot write {type(v).__name__} to JSON")


def _header(kind: str, model) -> dict:
    from factored_reco import __version__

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
            "abstractions": [list(a) for a in getattr(agent, "abstractions_", agent.abstractions)],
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


class _Archive:
    """The arrays and metadata of one saved file, with checks that name the file."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise PersistenceError(f"{self.path}: no such file")
        with open(self.path, "rb") as fh:
            magic = fh.read(4)
        if not magic.startswith(b"PK"):
            raise PersistenceError(
                f"{self.path}: not a file saved by factored_reco.persistence (expected an .npz zip archive; "
                f"the file starts with {magic!r})"
            )
        try:
            with np.load(self.path, allow_pickle=False) as npz:
                self.arrays = {k: npz[k] for k in npz.files}
        except ValueError as exc:
            raise PersistenceError(
                f"{self.path}: holds arrays that would need pickle to load ({exc})"
            ) from None
        except (OSError, EOFError, zipfile.BadZipFile) as exc:
            raise PersistenceError(f"{self.path}: not a readable .npz archive ({exc})") from None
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

    def fail(self, msg: str) -> PersistenceError:
        return PersistenceError(f"{self.path}: {msg}")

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

    def require_kind(self, kinds: tuple[str, ...], loader: str) -> str:
        kind = self.meta.get("kind")
        if kind not in kinds:
            what = _KINDS.get(kind, f"an object of unknown kind {kind!r}")
            wanted = " or ".join(_KINDS[k].split(" (")[0] for k in kinds)
            raise self.fail(f"holds {what}, not {wanted}; {loader} cannot read it")
        return kind

    def check_model(self, model) -> None:
        saved = self.meta.get("model")
        if not isinstance(saved, dict) or not isinstance(saved.get("content_hash"), str):
            raise self.fail("metadata has no model content_hash")
        if saved["content_hash"] != model.content_hash:
            raise self.fail(
                f"saved for model {saved.get('name')!r} (content hash {saved['content_hash'][:12]}, "
                f"{saved.get('source')}), not for model {model.name!r} (content hash "
                f"{model.content_hash[:12]}, {model.source}); load it with the model it was saved with"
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
    """The JSON metadata of a saved file (format, version, kind, model, ...)."""
    return _Archive(path).meta


def _model(model):
    from factored_reco.model import load_model

    return load_model(model)


def _load_solution_part(ar: _Archive, model, meta: Any, prefix: str, where: str):
    import scipy.sparse as sp

    from factored_reco.dataset import AbstractData
    from factored_reco.recovery import RecoveryMDP, RecoverySolution
    from factored_reco.space import AbstractionIndex, FactoredSpace

    if not isinstance(meta, dict):
        raise ar.fail(f"metadata {where} must be a table; got {type(meta).__name__}")
    variables = ar.field(meta, "variables", list, where)
    try:
        names = model.abstraction(list(variables))
    except FactoredRecoError as exc:
        raise ar.fail(f"metadata {where}.variables: {exc}") from None
    gamma = float(ar.field(meta, "gamma", (int, float), where))
    method = ar.field(meta, "method", str, where)
    if method not in ("bfs", "vi"):
        raise ar.fail(f"metadata {where}.method is {method!r}; expected 'bfs' or 'vi'")
    deterministic = bool(ar.field(meta, "deterministic", bool, where))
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
    abstract = AbstractData(variables=names, index=index, n_actions=A, **ab)
    transitions = [
        sp.csr_matrix((t_prob[t_act == a], (t_row[t_act == a], t_col[t_act == a])), shape=(n, n))
        for a in range(A)
    ]
    mdp = RecoveryMDP(model, abstract, goal.astype(bool), transitions, deterministic)
    return RecoverySolution(
        mdp=mdp,
        gamma=gamma,
        values=values,
        distance=distance if distance.dtype in (np.int16, np.int32) else distance.astype(np.int32),
        policy_table=policy,
        method=method,
        iterations=int(ar.field(meta, "iterations", int, where)),
        residual=float(ar.field(meta, "residual", (int, float), where)),
    )


def load_solution(path: str | os.PathLike, model) -> Any:
    """Load a file written by :func:`save_solution`.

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
        different model (content hash), or arrays that do not fit the model.
    """
    model = _model(model)
    ar = _Archive(path)
    ar.require_kind(("recovery_solution",), "load_solution")
    ar.check_model(model)
    return _load_solution_part(ar, model, ar.meta.get("solution"), "", "solution")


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
    except (TypeError, ValueError, KeyError) as exc:
        raise ar.fail(f"metadata imitation.rng_state cannot be restored ({exc})") from None
    return np.random.Generator(bitgen)


def _load_imitation(ar: _Archive, model):
    from factored_reco.dataset import OPTIONAL_KEYS, Dataset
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
    seed = imeta.get("seed") if imeta.get("seed_kind") == "int" else None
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
    from factored_reco import policies

    model = _model(model)
    ar = _Archive(path)
    kind = ar.require_kind(("reco_agent", "imitation_policy"), "load_agent")
    ar.check_model(model)
    data, imitation = _load_imitation(ar, model)
    if kind == "imitation_policy":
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
    sol_meta = ar.meta.get("solutions")
    if not isinstance(sol_meta, list) or len(sol_meta) != len(abstractions):
        raise ar.fail("metadata solutions must list one solution per abstraction")
    try:
        agent = getattr(policies, cls_name)(
            model,
            None,
            abstractions=[list(a) for a in abstractions],
            gamma=float(ar.field(ameta, "gamma", (int, float), "agent")),
            greedy=bool(ar.field(ameta, "greedy", bool, "agent")),
            seed=ameta.get("seed") if ameta.get("seed_kind") == "int" else None,
            method=ar.field(ameta, "method", str, "agent"),
        )
    except FactoredRecoError as exc:
        raise ar.fail(f"metadata agent does not fit model {model.name!r}: {exc}") from None
    agent.solutions_ = [
        _load_solution_part(ar, model, m, f"solution{i}.", f"solutions[{i}]")
        for i, m in enumerate(sol_meta)
    ]
    agent.imitation_ = imitation
    agent.data_ = data
    return agent
