"""Export and import of data sets as Minari datasets (offline, local storage only).

:func:`to_minari` writes a :class:`~factored_reco.data.dataset.Dataset` as a local
Minari dataset (HDF5 storage); :func:`from_minari` reads one back, or any
local Minari dataset whose observations are a model's value vectors (or
its mixed-radix state ids, as gymnasium's toy-text environments give).
Nothing is downloaded.

- Observations are the factored value vectors: ``MultiDiscrete(sizes)`` for
  a tabular model, ``Box(lows, highs, float64)`` otherwise; actions are
  ``Discrete(n_actions)``.
- Each episode of the data (by ``episode`` id, in order of first appearance)
  becomes one Minari episode of ``T + 1`` observations; an episode whose
  transitions do not chain (``next_states[t] != states[t + 1]``), or that goes
  on after a ``terminated`` step, is split there. An episode that does not end
  in ``terminated`` ends in ``truncated``.
- A data set's ``failed`` flags travel in the episodes' ``infos["failed"]``
  (one entry per observation, Minari's layout: entry ``t + 1`` is step ``t``'s,
  the reset's entry is false); a Minari dataset of another tool that has
  ``infos["failed"]`` is read the same way.
- The dataset's metadata records the model's name and content hash, and
  whether the data had rewards and terminal flags, so that the round trip
  gives the same arrays (episode ids renumbered ``0, 1, ...``) and a dataset
  saved for another model is refused.

Minari is imported only when called; without it (or without its HDF5
backend, h5py) a :class:`~factored_reco.exceptions.ConfigError` gives the
``pip`` command.

Examples
--------
>>> import tempfile
>>> from factored_reco.data.collection import collect
>>> data = collect("taxi", n_trajectories=3, seed=0)
>>> with tempfile.TemporaryDirectory() as root:
...     path = to_minari(data, "factored-reco/taxi-expert-v0", root=root)
...     back = from_minari("factored-reco/taxi-expert-v0", "taxi", root=root)
>>> bool((back.states == data.states).all()), back.n_episodes
(True, 3)
"""

from __future__ import annotations

import contextlib
import os
import warnings
from pathlib import Path

import numpy as np

from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError, ParameterError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model
from factored_reco.model.space import FactoredSpace

__all__ = ["to_minari", "check_minari_target", "from_minari", "minari_spaces", "PIP_COMMAND"]

#: How to install what this module needs.
PIP_COMMAND = "pip install 'minari[hdf5]>=0.5'"

_META = "factored_reco"  # key of our entry in the dataset's metadata


def _import_minari():
    try:
        import minari
        import minari.dataset.minari_dataset as minari_dataset
        import minari.storage.datasets_root_dir as roots
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise ConfigError(
            f"Minari import/export needs the minari package ({exc}); install it with: {PIP_COMMAND}"
        ) from None
    try:
        import h5py  # noqa: F401  (Minari's default storage)
    except ImportError:
        raise ConfigError(
            f"Minari's HDF5 storage needs h5py; install it with: {PIP_COMMAND}"
        ) from None
    return minari, minari_dataset, roots, EpisodeBuffer


@contextlib.contextmanager
def _datasets_root(root):
    """Point Minari at ``root`` (``MINARI_DATASETS_PATH``) for the duration of the block."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def minari_spaces(model: FactoredModel | str):
    """The ``(observation_space, action_space)`` a model's data is stored with.

    Examples
    --------
    >>> minari_spaces("taxi")
    (MultiDiscrete([5 5 5 4]), Discrete(6))
    """
    import gymnasium as gym

    model = load_model(model)
    if model.is_discrete:
        obs = gym.spaces.MultiDiscrete(model.sizes)
    else:
        obs = gym.spaces.Box(model.lows, model.highs, dtype=np.float64)
    return obs, gym.spaces.Discrete(model.n_actions)


def _episode_chunks(data: Dataset) -> list[np.ndarray]:
    """Row indices of each Minari episode: data episodes, split where they do not chain."""
    T = len(data)
    if T == 0:
        return []
    first = {}
    for e in data.episode_ids().tolist():
        first[e] = len(first)
    rank = np.vectorize(first.__getitem__, otypes=[np.int64])(data.episode)
    order = np.argsort(rank, kind="stable")
    s, s2 = data.states[order], data.next_states[order]
    breaks = np.zeros(T, dtype=bool)
    breaks[0] = True
    breaks[1:] = (rank[order][1:] != rank[order][:-1]) | np.any(s[1:] != s2[:-1], axis=1)
    if data.terminated is not None:
        breaks[1:] |= data.terminated[order][:-1]
    starts = np.flatnonzero(breaks)
    return np.split(order, starts[1:])


def check_minari_target(dataset_id: str, *, root=None) -> Path:
    """Check, before any work, that :func:`to_minari` can create ``dataset_id``; returns its folder.

    Raises
    ------
    ConfigError
        Minari is not installed, the id is malformed, or a dataset of that id
        already exists.
    """
    _, minari_dataset, roots, _ = _import_minari()
    try:
        minari_dataset.parse_dataset_id(dataset_id)
    except (ValueError, TypeError, AttributeError):
        raise ConfigError(
            f"Minari dataset id {dataset_id!r} is malformed; use (namespace/)name(-vN), e.g. 'taxi/expert-v0'"
        ) from None
    with _datasets_root(root):
        path = roots.get_dataset_path(dataset_id)
    if path.exists():
        raise ConfigError(
            f"{path}: a Minari dataset {dataset_id!r} already exists; choose another id (or version) "
            "or delete it with minari.delete_dataset"
        )
    return path


def to_minari(data: Dataset, dataset_id: str, *, root=None) -> Path:
    """Write ``data`` as a local Minari dataset; returns its folder.

    Parameters
    ----------
    data : Dataset
    dataset_id : str
        Minari's id syntax, ``(namespace/)name(-vN)``, e.g. ``"taxi/expert-v0"``.
    root : path-like, optional
        Folder of the local Minari datasets (default: ``MINARI_DATASETS_PATH``,
        else ``~/.minari/datasets``).

    Returns
    -------
    pathlib.Path
        The dataset's folder (``root/dataset_id``).

    Raises
    ------
    ConfigError
        Minari is not installed, the id is malformed, or a dataset of that id
        already exists.
    """
    minari, minari_dataset, roots, EpisodeBuffer = _import_minari()
    model = data.model
    check_minari_target(dataset_id, root=root)
    obs_space, act_space = minari_spaces(model)
    dtype = np.int64 if model.is_discrete else np.float64
    buffers = []
    for rows in _episode_chunks(data):
        obs = np.concatenate([data.states[rows], data.next_states[rows[-1:]]]).astype(dtype)
        term = (
            np.zeros(len(rows), dtype=bool)
            if data.terminated is None
            else data.terminated[rows].copy()
        )
        trunc = np.zeros(len(rows), dtype=bool)
        trunc[-1] = not term[-1]
        infos = None
        if data.failed is not None:  # per observation: the reset's entry, then each step's
            infos = {"failed": np.concatenate([[False], data.failed[rows]]).astype(bool)}
        buffers.append(
            EpisodeBuffer(
                observations=obs,
                actions=data.actions[rows].astype(np.int64),
                rewards=(
                    np.zeros(len(rows)) if data.rewards is None else data.rewards[rows]
                ).astype(np.float64),
                terminations=term,
                truncations=trunc,
                infos=infos,
            )
        )
    with _datasets_root(root):
        path = roots.get_dataset_path(dataset_id)
        if path.exists():
            raise ConfigError(
                f"{path}: a Minari dataset {dataset_id!r} already exists; choose another id (or version) "
                "or delete it with minari.delete_dataset"
            )
        with warnings.catch_warnings():
            # Minari's nags about authors and permalinks
            warnings.simplefilter("ignore", UserWarning)
            ds = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                algorithm_name=f"factored_reco ({data.source})",
                description=f"Transitions of the factored model {model.name!r}, exported by factored_reco.",
                observation_space=obs_space,
                action_space=act_space,
                jpeg_encoding=False,
            )
        ds.storage.update_metadata(
            {
                _META: {
                    "model": model.name,
                    "content_hash": model.content_hash,
                    "variables": list(model.variable_names),
                    "actions": list(model.actions),
                    "has_rewards": data.rewards is not None,
                    "has_terminated": data.terminated is not None,
                    "has_failed": data.failed is not None,
                }
            }
        )
    return Path(path)


def _open(minari, minari_dataset, dataset_id_or_path):
    p = Path(dataset_id_or_path)
    if p.is_dir():
        data_dir = p / "data" if (p / "data").is_dir() else p
        try:
            return minari_dataset.MinariDataset(data_dir), str(p)
        except Exception as exc:  # Minari raises several kinds on a foreign folder
            raise DatasetError(
                f"{p}: not a readable Minari dataset ({type(exc).__name__}: {exc})"
            ) from None
    try:
        return minari.load_dataset(
            str(dataset_id_or_path), download=False
        ), f"minari:{dataset_id_or_path}"
    except FileNotFoundError:
        local = ", ".join(sorted(minari.list_local_datasets())) or "none"
        raise DatasetError(
            f"{dataset_id_or_path}: no local Minari dataset of that id or path (local datasets: {local}); "
            "nothing is downloaded"
        ) from None
    except ValueError as exc:
        raise DatasetError(
            f"{dataset_id_or_path}: cannot read the Minari dataset ({exc})"
        ) from None


def from_minari(dataset_id_or_path, model: FactoredModel | str, *, root=None) -> Dataset:
    """Read a local Minari dataset as a :class:`~factored_reco.data.dataset.Dataset` of ``model``.

    Parameters
    ----------
    dataset_id_or_path : str or path-like
        A local dataset id, or the dataset's folder (or its ``data`` folder).
    model : FactoredModel or str
    root : path-like, optional
        Folder of the local Minari datasets, as in :func:`to_minari`.

    Returns
    -------
    Dataset
        Episode ids ``0, 1, ...`` in the dataset's order. Rewards and terminal
        flags are kept unless the dataset was exported from data without them.
        Observations may be value vectors ``(T + 1, k)`` or, for a tabular
        model, mixed-radix state ids ``(T + 1,)`` (decoded).

    Raises
    ------
    ConfigError
        Minari is not installed.
    DatasetError
        No such local dataset, or its arrays do not fit the model.
    PersistenceError
        The dataset was exported for another model (its content hash differs).
    """
    minari, minari_dataset, _roots, _ = _import_minari()
    model = load_model(model)
    with _datasets_root(root):
        ds, source = _open(minari, minari_dataset, dataset_id_or_path)
        meta = ds.storage.metadata.get(_META)
        if meta is not None:
            require_same_model(
                {"name": meta.get("model"), "content_hash": meta.get("content_hash")},
                model,
                where=str(source),
                what="",
                verb="exported for",
                against="for ",
                fix="load it with the model it was saved for",
                saved=True,
            )
        parts = {k: [] for k in ("s", "a", "s2", "r", "t", "e", "f")}
        for i, ep in enumerate(ds.iterate_episodes()):
            obs = np.asarray(ep.observations)
            n = len(ep.rewards)
            if obs.ndim == 1:
                if not model.is_discrete:
                    raise DatasetError(
                        f"{source}: episode {ep.id}: scalar observations, but model {model.name!r} has continuous variables"
                    )
                try:
                    obs = FactoredSpace(model.sizes).decode(obs)
                except ParameterError as exc:
                    raise DatasetError(
                        f"{source}: episode {ep.id}: observation {exc}; model {model.name!r} has "
                        f"{FactoredSpace(model.sizes).n} states"
                    ) from None
            if obs.ndim != 2 or len(obs) != n + 1:
                raise DatasetError(
                    f"{source}: episode {ep.id}: observations have shape {obs.shape}; expected ({n + 1}, {model.n_variables})"
                )
            parts["s"].append(obs[:-1])
            parts["s2"].append(obs[1:])
            parts["a"].append(np.asarray(ep.actions).reshape(n))
            parts["r"].append(np.asarray(ep.rewards, dtype=np.float64))
            parts["t"].append(np.asarray(ep.terminations, dtype=bool))
            parts["e"].append(np.full(n, i, dtype=np.int64))
            failed = (ep.infos or {}).get("failed")
            if failed is not None:
                failed = np.asarray(failed).reshape(-1)
                if failed.dtype.kind not in "biu" or len(failed) != n + 1:
                    raise DatasetError(
                        f"{source}: episode {ep.id}: infos['failed'] has shape {failed.shape} and "
                        f"dtype {failed.dtype}; expected {n + 1} booleans (one per observation)"
                    )
                parts["f"].append(failed[1:].astype(bool))
    if parts["f"] and len(parts["f"]) != len(parts["e"]):
        raise DatasetError(
            f"{source}: only {len(parts['f'])} of {len(parts['e'])} episodes have infos['failed']; "
            "give it for every episode or none"
        )
    k = model.n_variables
    cat = {key: np.concatenate(v) if v else None for key, v in parts.items()}
    if cat["s"] is None:
        cat["s"] = cat["s2"] = np.zeros((0, k), dtype=np.int64 if model.is_discrete else np.float64)
        cat["a"] = cat["e"] = np.zeros(0, dtype=np.int64)
        cat["r"], cat["t"] = np.zeros(0), np.zeros(0, dtype=bool)
    if model.is_discrete:
        for key in ("s", "s2"):
            if cat[key].dtype.kind == "f" and np.all(cat[key] == np.round(cat[key])):
                cat[key] = cat[key].astype(np.int64)
    has_r = True if meta is None else bool(meta.get("has_rewards", True))
    has_t = True if meta is None else bool(meta.get("has_terminated", True))
    return Dataset(
        model,
        cat["s"],
        cat["a"].astype(np.int64),
        cat["s2"],
        cat["r"] if has_r else None,
        cat["t"] if has_t else None,
        cat["e"],
        failed=cat["f"],
        source=source,
    )
