"""Continuous RECO (Definitions 6 and 7 of the paper).

- :mod:`~factored_reco.continuous.distances`: weighted L1 (``"l1"``),
  mixture-density (``"density"``) and ensemble-disagreement (``"ensemble"``)
  out-of-distribution measures.
- :mod:`~factored_reco.continuous.imitation`: the imitation classifier ``pi_D``.
- :mod:`~factored_reco.continuous.transition`: the abstract transition model ``phi_T``.
- :mod:`~factored_reco.continuous.simulator`: the recovery simulator, as a
  gymnasium ``Env`` and a stable-baselines3 ``VecEnv``.
- :mod:`~factored_reco.continuous.recovery`: PPO (stable-baselines3) on the simulator.
- :mod:`~factored_reco.continuous.agent`: the RECO policy, Dynamic continuous
  RECO and the Imitation baseline.

Names are imported lazily: torch, stable-baselines3 and pomegranate load only
when a learner is fit.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "WeightedL1": "factored_reco.continuous.distances",
    "DensityScore": "factored_reco.continuous.distances",
    "make_measure": "factored_reco.continuous.distances",
    "ContinuousImitation": "factored_reco.continuous.imitation",
    "AbstractTransition": "factored_reco.continuous.transition",
    "RecoverySimulator": "factored_reco.continuous.simulator",
    "RecoveryEnv": "factored_reco.continuous.simulator",
    "make_recovery_vec_env": "factored_reco.continuous.simulator",
    "PPORecovery": "factored_reco.continuous.recovery",
    "ContinuousReco": "factored_reco.continuous.agent",
    "ContinuousImitationAgent": "factored_reco.continuous.agent",
    "DynamicContinuousReco": "factored_reco.continuous.agent",
    "ThresholdWarning": "factored_reco.continuous.agent",
    "IMITATION": "factored_reco.continuous.agent",
    "RECOVERY": "factored_reco.continuous.agent",
    "FALLBACK": "factored_reco.continuous.agent",
    "SOURCE_NAMES": "factored_reco.continuous.agent",
    "EnsembleDisagreement": "factored_reco.continuous.distances",
    "scaled_weights": "factored_reco.continuous.distances",
    "heldout_nn_distances": "factored_reco.continuous.distances",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'factored_reco.continuous' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
