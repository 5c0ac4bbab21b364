"""The old home of the classic-control and continuous-taxi experts: re-exports :mod:`factored_reco.experts`.

Every expert lives in :mod:`factored_reco.experts`; this module keeps the
import path ``factored_reco.envs.experts:NAME`` that ``collect --expert``
documented working (no warning). New code names
``factored_reco.experts:NAME``.

Examples
--------
>>> from factored_reco.envs.experts import ContinuousTaxiExpert, mountain_car_expert
>>> import factored_reco.experts as experts
>>> ContinuousTaxiExpert is experts.ContinuousTaxiExpert, mountain_car_expert([-0.5, 0.01])
(True, 2)
"""

from factored_reco.experts import ContinuousTaxiExpert, cart_pole_expert, mountain_car_expert

__all__ = ["mountain_car_expert", "cart_pole_expert", "ContinuousTaxiExpert"]
