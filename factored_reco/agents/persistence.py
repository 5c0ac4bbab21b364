"""Save and load recovery solutions and fitted tabular agents, without pickle: thin wrappers.

Every fitted object saves and loads itself in the one file format of
:mod:`factored_reco.data.archive` (``RecoverySolution.save/load``,
``RecoAgent.save/load``, ``ImitationPolicy.save/load``,
``ContinuousReco.save/load``, ...); the functions here are those methods
under the names of the first releases, and re-export the format's constants.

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

import os
from pathlib import Path
from typing import Any

from factored_reco.data.archive import (
    CHECKSUM_ALGORITHM,
    FORMAT,
    FORMAT_VERSION,
    META_KEY,
    content_checksum,
    read_metadata,
)
from factored_reco.exceptions import PersistenceError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CHECKSUM_ALGORITHM",
    "META_KEY",
    "content_checksum",
    "save_solution",
    "load_solution",
    "save_agent",
    "load_agent",
    "read_metadata",
]


def save_solution(solution, path: str | os.PathLike) -> Path:
    """Save a :class:`~factored_reco.recovery.mdp.RecoverySolution` (:meth:`RecoverySolution.save`).

    The file holds the values, exact distances, recovery policy and goal set
    over all ground states, the abstract data and the abstract transition
    matrices, so that :func:`load_solution` rebuilds the same solution and its
    :class:`~factored_reco.recovery.mdp.RecoveryMDP`.

    Parameters
    ----------
    solution : RecoverySolution
    path : path-like
        Where to write (atomically); conventionally ending in ``.npz``.

    Returns
    -------
    Path
    """
    from factored_reco.recovery.mdp import RecoverySolution

    if not isinstance(solution, RecoverySolution):
        raise PersistenceError(
            f"save_solution needs a RecoverySolution; got {type(solution).__name__}"
        )
    return solution.save(path)


def save_agent(agent, path: str | os.PathLike) -> Path:
    """Save a fitted :class:`~factored_reco.agents.reco.RecoAgent` (or ``DynamicReco``) or ``ImitationPolicy``.

    The agent's own ``save``: the file holds the expert data, the imitation
    counts ``N(s, a)``, every recovery solution (as :func:`save_solution`
    does) and the state of the imitation policy's random generator, so that
    the loaded agent acts exactly as the original would from the moment it
    was saved.

    Raises
    ------
    NotFittedError
        The agent was not fitted.
    PersistenceError
        Not a tabular agent of a supported class.
    """
    from factored_reco.agents.imitation import ImitationPolicy
    from factored_reco.agents.reco import RecoAgent

    if not isinstance(agent, (RecoAgent, ImitationPolicy)):
        raise PersistenceError(
            f"save_agent can save RecoAgent, DynamicReco and ImitationPolicy; got {type(agent).__name__}"
        )
    return agent.save(path)


def load_solution(path: str | os.PathLike, model) -> Any:
    """Load a file written by :func:`save_solution` (:meth:`RecoverySolution.load`).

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
    from factored_reco.recovery.mdp import RecoverySolution

    return RecoverySolution.load(path, model, _loader="load_solution")


def load_agent(path: str | os.PathLike, model) -> Any:
    """Load a file written by :func:`save_agent` (a RECO agent or an imitation policy).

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
    from factored_reco.agents.archive import AGENT_KINDS, read_agent
    from factored_reco.agents.reco import AGENT_CLASSES

    return read_agent(path, model, AGENT_CLASSES, AGENT_KINDS, "load_agent")
