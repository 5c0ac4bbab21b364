"""The taxi experiment on the rainy variant (``models/taxi_rainy.toml``).

Identical to :mod:`factored_reco.experiments.taxi` with ``model="taxi_rainy"``:
moves slip sideways with probability 0.2, so the abstract data is stochastic
and the recovery MDPs are solved by value iteration on maximum-likelihood
transitions. Outputs go to ``results/taxi-rainy`` by default.

Examples
--------
>>> rainy_config().model
'taxi_rainy'
"""

from __future__ import annotations

from factored_reco.experiments.taxi import TaxiConfig

__all__ = ["MODEL", "rainy_config"]

#: The bundled model of the rainy taxi.
MODEL = "taxi_rainy"


def rainy_config(**overrides) -> TaxiConfig:
    """A :class:`~factored_reco.experiments.taxi.TaxiConfig` for the rainy taxi."""
    return TaxiConfig(model=MODEL, **overrides)
