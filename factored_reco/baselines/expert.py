"""The Expert baseline's old import path: re-exports the expert and the collectors.

:class:`~factored_reco.experts.OptimalExpert` lives in
:mod:`factored_reco.experts`, :func:`~factored_reco.collection.collect`
(and :func:`~factored_reco.collection.rollout`,
:func:`~factored_reco.collection.identical_trajectories`,
:class:`~factored_reco.collection.CollectWarning`) in
:mod:`factored_reco.collection`, :func:`~factored_reco.envs.make_env` and
:func:`~factored_reco.envs.dynamics_for` in :mod:`factored_reco.envs`. This
module keeps ``from factored_reco.baselines.expert import ...`` working.

Examples
--------
>>> from factored_reco.baselines.expert import OptimalExpert, collect
>>> import factored_reco
>>> OptimalExpert is factored_reco.OptimalExpert, collect is factored_reco.collect
(True, True)
"""

from factored_reco.collection import CollectWarning, collect, identical_trajectories, rollout
from factored_reco.envs import dynamics_for, make_env
from factored_reco.experts import OptimalExpert

__all__ = [
    "OptimalExpert",
    "CollectWarning",
    "collect",
    "dynamics_for",
    "make_env",
    "rollout",
    "identical_trajectories",
]
