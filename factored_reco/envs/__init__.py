"""Environments: gymnasium's Taxi-v4 adapter, continuous navigation and taxi, scalable grid taxi, hazard grid.

Importing this package registers the toolkit's gymnasium ids (the modules are
imported only when ``gymnasium.make`` builds one):

- ``factored_reco/HazardGrid-v0``: :mod:`factored_reco.envs.hazard_grid`
  (``models/hazard_grid.toml``), episodes capped at 50 steps;
- ``factored_reco/GridTaxi-v0``: :mod:`factored_reco.envs.grid_taxi`;
- ``factored_reco/ContinuousTaxi-v0``: :mod:`factored_reco.envs.continuous_taxi`
  (``models/continuous_taxi.toml``), episodes capped at 100 steps.

Examples
--------
>>> import gymnasium as gym
>>> import factored_reco.envs
>>> gym.spec("factored_reco/HazardGrid-v0").max_episode_steps
50
"""

import gymnasium as _gym

_REGISTERED = {
    "factored_reco/HazardGrid-v0": ("factored_reco.envs.hazard_grid:HazardGridEnv", 50),
    "factored_reco/GridTaxi-v0": ("factored_reco.envs.grid_taxi:GridTaxiEnv", None),
    "factored_reco/ContinuousTaxi-v0": (
        "factored_reco.envs.continuous_taxi:ContinuousTaxiEnv",
        100,
    ),
}

for _id, (_entry, _limit) in _REGISTERED.items():
    if _id not in _gym.registry:
        _gym.register(id=_id, entry_point=_entry, max_episode_steps=_limit)

# the one way the toolkit makes the environment a model file names (no code from the file)
from factored_reco.envs._make import dynamics_for, make_env, resolve_env_id  # noqa: E402

__all__ = ["make_env", "resolve_env_id", "dynamics_for"]
