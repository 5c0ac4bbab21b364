"""factored_reco: behavior cloning that recovers (RECO, ICAPS 2021).

Names are imported lazily, so that ``import factored_reco`` stays fast; the
heavy dependencies (scipy, pgmpy, pomegranate, torch) load only when a feature
needs them. ``_CORE`` lists what the base install provides (numpy, scipy,
gymnasium, pgmpy, pomegranate); ``_EXTRAS`` what needs an optional extra
(``pip install 'factored_reco[continuous]'``, ``[minari]``). The layout of the
package and its data flow: docs/api.md, "Architecture".

Examples
--------
>>> import factored_reco as fr
>>> fr.load_model("taxi").name
'taxi'
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: Public names of the base install -> the module defining each.
_CORE = {
    # models and data
    "FactoredModel": "factored_reco.model.factored_model",
    "Variable": "factored_reco.model.factored_model",
    "load_model": "factored_reco.model.factored_model",
    "bundled_models": "factored_reco.model.factored_model",
    "DBN": "factored_reco.model.dbn",
    "FactoredSpace": "factored_reco.model.space",
    "AbstractionIndex": "factored_reco.model.space",
    "Dataset": "factored_reco.data.dataset",
    "AbstractData": "factored_reco.data.abstract",
    "FailureRule": "factored_reco.model.failure",
    "failure_steps": "factored_reco.data.failures",
    # recovery
    "RecoveryMDP": "factored_reco.recovery.mdp",
    "RecoverySolution": "factored_reco.recovery.mdp",
    "value_iteration": "factored_reco.solvers",
    "shortest_path_lengths": "factored_reco.solvers",
    # agents
    "REQUEST": "factored_reco.base",
    "Policy": "factored_reco.base",
    "ImitationPolicy": "factored_reco.agents.imitation",
    "RecoAgent": "factored_reco.agents.reco",
    "DynamicReco": "factored_reco.agents.reco",
    "Supervisor": "factored_reco.agents.supervisors",
    "SupervisedPolicy": "factored_reco.agents.supervisors",
    "check_policy": "factored_reco.agents.checks",
    "PolicyCheck": "factored_reco.agents.checks",
    # baselines and environments
    "OptimalExpert": "factored_reco.experts",
    "collect": "factored_reco.data.collection",
    "FactoredBatchRL": "factored_reco.baselines.factored_batch_rl",
    "NearestNeighborPolicy": "factored_reco.baselines.nearest_neighbor",
    "NavigationEnv": "factored_reco.envs.navigation",
    "NavigationExpert": "factored_reco.experts",
    # persistence
    "save_solution": "factored_reco.agents.persistence",
    "load_solution": "factored_reco.agents.persistence",
    "save_agent": "factored_reco.agents.persistence",
    "load_agent": "factored_reco.agents.persistence",
    # learning the DBN
    "learn_dbn": "factored_reco.learn",
    "LearnedDBN": "factored_reco.learn",
    "LearnedEdge": "factored_reco.learn",
    # consistency
    "check_consistency": "factored_reco.consistency",
    "ConsistencyReport": "factored_reco.consistency",
    "ConsistencyWarning": "factored_reco.consistency",
    # errors
    "FactoredRecoError": "factored_reco.exceptions",
    "ModelFileError": "factored_reco.exceptions",
    "DatasetError": "factored_reco.exceptions",
    "ModelMismatchError": "factored_reco.exceptions",
    "UnknownNameError": "factored_reco.exceptions",
    "AbstractionError": "factored_reco.exceptions",
    "NotFittedError": "factored_reco.exceptions",
    "PersistenceError": "factored_reco.exceptions",
    "ConfigError": "factored_reco.exceptions",
    "ExpertError": "factored_reco.exceptions",
    "ParameterError": "factored_reco.exceptions",
    "PathError": "factored_reco.exceptions",
    "CapacityError": "factored_reco.exceptions",
    "PolicyCheckError": "factored_reco.exceptions",
    "ConvergenceWarning": "factored_reco.exceptions",
}

#: Public names that need an optional extra -> the module defining each. The
#: modules import without it; fitting (or exporting) says what to install.
_EXTRAS = {
    # continuous RECO: the `continuous` extra (torch for the networks, stable-baselines3 for PPO)
    "ContinuousReco": "factored_reco.continuous.agent",
    "ContinuousImitationAgent": "factored_reco.continuous.agent",
    "DynamicContinuousReco": "factored_reco.continuous.agent",
    "ContinuousImitation": "factored_reco.continuous.imitation",
    "AbstractTransition": "factored_reco.continuous.transition",
    "RecoverySimulator": "factored_reco.continuous.simulator",
    "RecoveryEnv": "factored_reco.continuous.simulator",
    "PPORecovery": "factored_reco.continuous.recovery",
    "WeightedL1": "factored_reco.continuous.distances",
    "DensityScore": "factored_reco.continuous.distances",
    # Minari data sets: the `minari` extra
    "to_minari": "factored_reco.data.minari_io",
    "from_minari": "factored_reco.data.minari_io",
}

_EXPORTS = {**_CORE, **_EXTRAS}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'factored_reco' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
