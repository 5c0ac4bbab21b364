"""gymnasium's Taxi-v4 as a factored environment.

The model ``models/taxi.toml`` orders the variables ``(y, x, passenger,
destination)`` with domain sizes ``(5, 5, 5, 4)``; their mixed-radix id is
exactly gymnasium's state id, so :class:`FactoredObservation` only decodes.
The rainy variant (``is_rainy=True``, model ``taxi_rainy``) slips sideways
with probability 0.2.

Examples
--------
>>> env = make_taxi()
>>> obs, info = env.reset(seed=3)
>>> obs.shape, env.observation_space
((4,), MultiDiscrete([5 5 5 4]))
>>> dyn = taxi_dynamics()
>>> dyn.deterministic, taxi_dynamics(is_rainy=True).deterministic
(True, False)
"""

from __future__ import annotations

from functools import lru_cache

import gymnasium as gym
import numpy as np

from factored_reco.envs.tabular import TabularDynamics
from factored_reco.exceptions import ModelFileError
from factored_reco.model.factored_model import FactoredModel, load_model
from factored_reco.model.space import FactoredSpace

__all__ = ["FactoredObservation", "make_taxi", "taxi_dynamics", "taxi_model", "TAXI_ID"]

#: The gymnasium id (gymnasium 1.4 registers v4 only).
TAXI_ID = "Taxi-v4"


class FactoredObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Expose a ``Discrete`` state id as the model's factored value vector.

    Works for any environment whose state id is the mixed-radix encoding of
    the model's variables (first variable most significant).

    Parameters
    ----------
    env : gymnasium.Env
        With a ``Discrete(n)`` observation space, ``n`` = the model's state count.
    model : FactoredModel or str
    """

    def __init__(self, env: gym.Env, model: FactoredModel | str):
        # recorded so that gymnasium can rebuild the wrapper from env.spec (check_env does)
        gym.utils.RecordConstructorArgs.__init__(self, model=model)
        super().__init__(env)
        self.model = load_model(model)
        self.space = FactoredSpace(self.model.sizes)
        n = getattr(env.observation_space, "n", None)
        if n != self.space.n:
            raise ModelFileError(
                f"the environment has observation space {env.observation_space}; model {self.model.name!r} "
                f"has {self.space.n} states"
            )
        self.observation_space = gym.spaces.MultiDiscrete(self.model.sizes)

    def observation(self, observation) -> np.ndarray:
        return self.space.decode(np.int64(observation)).astype(np.int64)


def taxi_model(is_rainy: bool = False) -> FactoredModel:
    """The bundled model of the taxi variant."""
    return load_model("taxi_rainy" if is_rainy else "taxi")


def make_taxi(is_rainy: bool = False, factored: bool = True, **kwargs) -> gym.Env:
    """gymnasium's ``Taxi-v4``, wrapped with factored observations by default."""
    env = gym.make(TAXI_ID, is_rainy=is_rainy, **kwargs)
    return FactoredObservation(env, taxi_model(is_rainy)) if factored else env


@lru_cache(maxsize=4)
def taxi_dynamics(is_rainy: bool = False) -> TabularDynamics:
    """The numpy tables of gymnasium's ``P`` for Taxi-v4 (cached)."""
    return TabularDynamics.from_gymnasium(gym.make(TAXI_ID, is_rainy=is_rainy))
