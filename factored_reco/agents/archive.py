"""Tabular agents (imitation, RECO, Dynamic RECO) in the one file format: writer and checked reader.

The file holds the expert data, the imitation counts ``N(s, a)``, every
recovery solution (:mod:`factored_reco.recovery.solution_io`) and the state of the
imitation policy's random generator, so that a loaded agent acts exactly as
the original would from the moment it was saved. The reader is given the
agent classes (``ImitationPolicy.load`` and ``RecoAgent.load`` pass them), so
that this module needs no import of :mod:`factored_reco.agents.reco`.
"""

from __future__ import annotations

import numpy as np

from factored_reco.data.archive import (
    _Archive,
    _dataset_arrays,
    _guarded,
    _header,
    _model,
    _restore_rng,
    _rng_state,
    _seed,
    _seed_meta,
    _write_archive,
)
from factored_reco.data.dataset import OPTIONAL_KEYS, Dataset
from factored_reco.exceptions import FactoredRecoError
from factored_reco.recovery.solution_io import _load_solution_part, _solution_arrays

__all__ = ["write_agent", "read_agent", "AGENT_KINDS"]

#: The kinds of agent file: a RECO agent (RecoAgent, DynamicReco) and an imitation policy.
AGENT_KINDS = ("reco_agent", "imitation_policy")

_AGENT_CLASSES = ("RecoAgent", "DynamicReco")


def write_agent(agent, path, kind: str):
    """Write a fitted agent of ``kind`` (``"reco_agent"`` or ``"imitation_policy"``); returns the path."""
    if kind == "reco_agent":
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
    else:
        imitation = agent
        meta = _header("imitation_policy", agent.data_.model)
        arrays = {}
    meta["imitation"] = {
        "greedy": bool(imitation.greedy),
        **_seed_meta(imitation.seed),
        "rng_state": _rng_state(imitation.rng_),
    }
    meta["data"], data_arrays = _dataset_arrays(imitation.data_, "data.")
    arrays.update(data_arrays)
    arrays["imitation.action_counts"] = np.asarray(imitation.data_.action_counts, dtype=np.int64)
    return _write_archive(path, meta, arrays)


def read_agent(path, model, classes: dict, kinds=AGENT_KINDS, loader: str = "load_agent"):
    """The agent a file of :func:`write_agent` holds, every part checked.

    ``classes`` maps ``"ImitationPolicy"``, ``"RecoAgent"``, ``"DynamicReco"``,
    ``"RecoveryMDP"`` and ``"RecoverySolution"`` to the classes to build.
    """
    model = _model(model)
    return _guarded(path, lambda: _load_agent(path, model, classes, kinds, loader))


def _load_imitation(ar: _Archive, model, ImitationPolicy):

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


def _load_agent(path, model, classes: dict, kinds, loader: str):
    ar = _Archive(path)
    kind = ar.require_kind(tuple(kinds), loader)
    ar.check_model(model)
    data, imitation = _load_imitation(ar, model, classes["ImitationPolicy"])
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
        agent = classes[cls_name](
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
        _load_solution_part(
            ar,
            model,
            m,
            f"solution{i}.",
            f"solutions[{i}]",
            data=data,
            classes=(classes["RecoveryMDP"], classes["RecoverySolution"]),
        )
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
