"""Continuous RECO agents in the one archive format: the writer and the checked reader.

The archive holds the model file, the parameters and thresholds, the training
data, ``pi_D``, every ``phi_T`` and every PPO policy (its ``state_dict`` as
arrays), and for the ensemble distance its members; the L1 and density
measures are refit from the saved data on load, deterministically. Every
field is checked on load; anything wrong inside the archive is a
:class:`~factored_reco.exceptions.PersistenceError`. The reader is given the
agent classes (``ContinuousReco.load`` passes them), so that this module needs
no import of :mod:`factored_reco.continuous.agent`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from factored_reco.continuous._archive import read_archive, write_archive
from factored_reco.continuous.distances import EnsembleDisagreement
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import (
    CapacityError,
    ConfigError,
    FactoredRecoError,
    PersistenceError,
)
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["write_agent", "read_agent", "KIND"]

#: The archive kind of a continuous RECO agent.
KIND = "continuous_reco"
_KIND = KIND


def write_agent(agent, path: str | os.PathLike) -> Path:
    """Write a fitted :class:`~factored_reco.continuous.agent.ContinuousReco` (see its ``save``)."""
    agent._check_fitted("recoveries_")
    path = Path(path)
    if path.is_dir():
        raise PersistenceError(
            f"{path}: is a folder; ContinuousReco.save writes one archive file, e.g. {path / 'agent.npz'}"
        )
    imeta, arrays = agent.imitation_.to_archive("imitation.")
    parts = []
    for i, part in enumerate(agent.recoveries_):
        tmeta, tarr = part["transition"].to_archive(f"transition{i}.")
        rmeta, rarr = part["recovery"].to_archive(f"recovery{i}.")
        arrays.update(tarr)
        arrays.update(rarr)
        pm = {"variables": list(part["variables"]), "transition": tmeta, "recovery": rmeta}
        if agent.distance == "ensemble":
            pm["measure"], marr = _ensemble_to_archive(part["action_measure"], f"measure{i}.")
            arrays.update(marr)
        parts.append(pm)
    if agent.distance == "ensemble":
        dm, darr = _ensemble_to_archive(agent.data_measure_, "data_measure.")
        arrays.update(darr)
    else:
        dm = None
    arrays.update(
        {
            "data.states": agent.data_states_,
            "data.actions": agent.data_actions_,
            "data.episode": agent.data_episodes_,
            "data.next_states": agent.data_next_states_,
        }
    )
    params = agent._params()
    meta = {
        "class": type(agent).__name__,
        "abstractions": [list(v) for v in agent.abstractions_],
        "params": params,
        "thresholds": agent.thresholds_,
        "model_toml": agent.model.to_toml(),
        "imitation": imeta,
        "parts": parts,
        "data_measure": dm,
    }
    return write_archive(path, _KIND, agent.model, meta, arrays)


def read_agent(path: str | os.PathLike, model, classes: dict):
    """Read an agent :func:`write_agent` wrote; ``classes`` maps the class names to the classes.

    Raises
    ------
    PersistenceError
        Anything wrong inside the archive, whatever the rebuilding code
        raises on it (a ``TypeError`` from a metadata field of the wrong type,
        a ``ValueError`` from numpy or torch, ...), naming the file.
    """
    path = Path(path)
    reader, model = _open(path, model)
    try:
        return _rebuild(reader, model, path, classes)
    except PersistenceError:
        raise
    except CapacityError:
        raise
    except Exception as exc:  # a damaged or edited archive: one error naming the file
        reason = str(exc) if isinstance(exc, FactoredRecoError) else f"{type(exc).__name__}: {exc}"
        raise reader.fail(
            f"the archive's metadata or arrays do not rebuild an agent: {reason}"
        ) from None


def _rebuild(reader, model, path: Path, classes: dict):
    """The agent of an opened archive (any error is the caller's to report)."""
    obj = _new_agent(reader, model, classes)
    data = _saved_data(reader, obj, model, path)
    thresholds = reader.get("thresholds", dict)
    zeta_d = reader.get("zeta_d", float, thresholds, "thresholds")
    if not zeta_d > 0:
        raise reader.fail(f"metadata thresholds.zeta_d is {zeta_d}; expected a number > 0")
    for key, expected in (("distance", obj.distance), ("scale", obj.scale)):
        if thresholds.get(key, expected) != expected:
            raise reader.fail(
                f"metadata thresholds.{key} is {thresholds.get(key)!r}; the agent's {key} is "
                f"{expected!r}"
            )
    zeta_mu = reader.get("zeta_mu", dict, thresholds, "thresholds")
    parts = reader.get("parts", list)
    if len(parts) != len(obj.abstractions_):
        raise reader.fail(f"metadata {_KIND}.parts must list one part per abstraction")
    restored = None
    if obj.distance == "ensemble":
        restored = _ensemble_from_archive(
            reader, reader.meta.get("data_measure"), "data_measure.", obj._weights(), "data_measure"
        )
    obj._fit_measures(
        data, stored_zeta_d=zeta_d if obj.distance == "l1" else None, measure=restored
    )
    obj.recoveries_ = [
        _read_part(reader, obj, data, i, vs, pm, zeta_mu)
        for i, (vs, pm) in enumerate(zip(obj.abstractions_, parts))
    ]
    obj._alias_first()
    for key in ("zeta_d_source", "zeta_mu_source"):  # how the saved thresholds were chosen
        if isinstance(thresholds.get(key), (str, dict)):
            obj.thresholds_[key] = thresholds[key]
    return obj


def _open(path: Path, model):
    """The archive's reader and the model (the stored one, or ``model`` checked against it)."""
    import tomllib

    if path.is_dir():
        if (path / "agent.json").is_file():
            raise PersistenceError(
                f"{path}: a ContinuousReco folder of an earlier version (PPO in stable-baselines3's zip "
                "format, which cannot be read without unpickling); refit the agent and save it again"
            )
        raise PersistenceError(
            f"{path}: is a folder; give the archive file ContinuousReco.save wrote"
        )
    reader = read_archive(path, _KIND)
    text = reader.get("model_toml", str)
    try:
        stored = FactoredModel.from_dict(tomllib.loads(text), source=f"{path} (stored model)")
    except (tomllib.TOMLDecodeError, FactoredRecoError) as exc:
        raise reader.fail(f"the stored model file is not valid: {exc}") from None
    reader.ar.check_model(stored)
    if model is not None:
        model = load_model(model)
        reader.ar.check_model(model)
    else:
        model = stored
    return reader, model


def _new_agent(reader, model, classes: dict):
    """An unfitted agent of the saved class with the saved parameters."""
    meta = reader.meta
    klass = classes.get(reader.get("class", str))
    if klass is None:
        raise reader.fail(
            f"metadata {_KIND}.class is {meta.get('class')!r}; expected ContinuousReco or DynamicContinuousReco"
        )
    abstractions = reader.get("abstractions", list)
    params = reader.get("params", dict)
    unknown = sorted(set(params) - set(klass._saved_param_names()))
    missing = sorted(set(klass._saved_param_names()) - set(params))
    if unknown or missing:
        raise reader.fail(
            f"metadata {_KIND}.params: unknown keys {unknown}, missing keys {missing}"
        )
    try:
        if klass is classes["DynamicContinuousReco"]:
            obj = klass(model, abstractions=[list(a) for a in abstractions], warn=False, **params)
        else:
            if len(abstractions) != 1:
                raise ConfigError("a ContinuousReco has exactly one abstraction")
            obj = klass(model, list(abstractions[0]), warn=False, **params)
    except (FactoredRecoError, TypeError) as exc:
        raise reader.fail(f"metadata {_KIND} does not fit model {model.name!r}: {exc}") from None
    return obj


def _saved_data(reader, obj, model, path: Path) -> Dataset:
    """The training data and ``pi_D``, set on ``obj``; returns the data set."""
    k = model.n_variables
    states = reader.floats("data.states", ndim=2)
    n = len(states)
    try:
        data = Dataset(
            model,
            states,
            reader.ints("data.actions", 0, model.n_actions - 1, shape=(n,)),
            reader.floats("data.next_states", shape=(n, k)),
            episode=reader.ints("data.episode", -(2**62), 2**62, shape=(n,)),
            source=f"{path} (saved data)",
        )
    except FactoredRecoError as exc:
        if isinstance(exc, PersistenceError):
            raise
        raise reader.fail(f"the saved data set does not fit model {model.name!r}: {exc}") from None
    if n == 0:
        raise reader.fail("the saved data set is empty")
    obj.data_states_ = np.array(data.states)
    obj.data_actions_ = np.array(data.actions)
    obj.data_episodes_ = np.array(data.episode)
    obj.data_next_states_ = np.array(data.next_states)
    obj.imitation_ = ContinuousImitation.from_archive(
        reader, reader.get("imitation", dict), "imitation."
    )
    if obj.imitation_.n_actions_ != model.n_actions or len(obj.imitation_.lows_) != k:
        raise reader.fail("the imitation network does not fit the model's variables and actions")
    return data


def _read_part(reader, obj, data: Dataset, i: int, vs, pm, zeta_mu: dict) -> dict:
    """The recovery part of abstraction ``vs``: ``phi_T``, its measure and the PPO policy."""
    model = obj.model
    k = model.n_variables
    where = f"parts[{i}]"
    if not isinstance(pm, dict) or list(pm.get("variables", [])) != list(vs):
        raise reader.fail(f"metadata {where}.variables does not match the abstractions")
    phi = AbstractTransition.from_archive(
        reader, pm.get("transition"), f"transition{i}.", f"{where}.transition", n_columns=k
    )
    cols = [model.variable_index(v) for v in vs]
    if (
        tuple(phi.variables_) != tuple(vs)
        or phi.columns_.tolist() != cols
        or phi.n_actions_ != model.n_actions
    ):
        raise reader.fail(f"{where}.transition does not fit abstraction {list(vs)} of the model")
    name = model.abstraction_name(tuple(vs))
    if obj.distance == "ensemble":
        am = _ensemble_from_archive(
            reader,
            pm.get("measure"),
            f"measure{i}.",
            obj._weights()[cols],
            f"{where}.measure",
        )
        part = obj._build_part(data, vs, phi, measure=am)
    else:
        stored = zeta_mu.get(name) if obj.distance == "l1" else None
        if obj.distance == "l1" and not (
            isinstance(stored, (int, float))
            and not isinstance(stored, bool)
            and np.isfinite(stored)
            and stored > 0
        ):
            raise reader.fail(f"metadata thresholds.zeta_mu has no positive value for {name!r}")
        part = obj._build_part(data, vs, phi, stored_zeta_mu=stored)
    rec = PPORecovery.from_archive(reader, pm.get("recovery"), f"recovery{i}.", f"{where}.recovery")
    if len(rec.lows_) != k or rec.n_actions_ != model.n_actions:
        raise reader.fail(f"{where}.recovery does not fit the model's variables and actions")
    part["recovery"] = rec
    return part


def _ensemble_to_archive(measure, prefix: str) -> tuple[dict, dict]:
    meta = {
        "kind": "EnsembleDisagreement",
        "per_action": bool(measure.per_action_),
        "n_members": len(measure.members_),
        "quantile": float(measure.quantile),
        "hidden": int(measure.hidden),
        "columns": [int(c) for c in measure.columns_],
        "n_actions": int(measure.n_actions_),
    }
    arrays = {f"{prefix}thresholds": np.asarray(measure.thresholds_, dtype=np.float64)}
    arrays[f"{prefix}lows"] = np.asarray(measure.lows_, dtype=np.float64)
    arrays[f"{prefix}highs"] = np.asarray(measure.highs_, dtype=np.float64)
    if measure.per_action_:
        arrays[f"{prefix}target_scale"] = np.asarray(measure.target_scale_, dtype=np.float64)
    for m, net in enumerate(measure.members_):
        for k, v in net.items():
            arrays[f"{prefix}member{m}.{k}"] = v
    return meta, arrays


def _ensemble_from_archive(reader, meta, prefix: str, weights, where: str):
    if not isinstance(meta, dict) or meta.get("kind") != "EnsembleDisagreement":
        raise reader.fail(f"metadata {where} is not an EnsembleDisagreement table")
    per_action = reader.get("per_action", bool, meta, where)
    n_members = reader.positive_int("n_members", meta, where)
    h = reader.positive_int("hidden", meta, where)
    a = reader.positive_int("n_actions", meta, where)
    cols = reader.get("columns", list, meta, where)
    d = len(cols)
    obj = EnsembleDisagreement(
        weights, quantile=reader.get("quantile", float, meta, where), n_members=n_members, hidden=h
    )
    if len(np.atleast_1d(weights)) != d:
        raise reader.fail(f"metadata {where}.columns does not fit the abstraction")
    obj.per_action_ = per_action
    obj.columns_ = np.asarray(cols, dtype=np.int64)
    obj.n_actions_ = a
    obj.lows_ = reader.floats(prefix + "lows", shape=(d,)).astype(np.float64)
    obj.highs_ = reader.floats(prefix + "highs", shape=(d,)).astype(np.float64)
    d_in = d + (a if per_action else 0)
    d_out = d if per_action else a
    if per_action:
        obj.target_scale_ = reader.floats(prefix + "target_scale", shape=(d,)).astype(np.float64)
    thr = reader.ar.arrays.get(prefix + "thresholds")
    if (
        thr is None
        or thr.dtype.kind != "f"
        or thr.shape != ((a,) if per_action else (1,))
        or np.any(np.isnan(thr))
    ):
        raise reader.fail(f"array {prefix}thresholds is missing or does not fit the measure")
    obj.thresholds_ = thr.astype(np.float64)
    obj.members_ = [
        reader.mlp_weights(f"{prefix}member{m}.", d_in, h, d_out) for m in range(n_members)
    ]
    obj.parts_ = obj.members_
    obj.n_points_ = 0
    return obj
