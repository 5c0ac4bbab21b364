"""Scripted experts for gymnasium's classic-control tasks (for ``collect --expert``).

Each is a plain function ``state -> action`` on the model's variables, so it
works with :func:`~factored_reco.continuous.collect.collect_continuous` and
``factored-reco collect MODEL --expert factored_reco.envs.experts:NAME``.

Examples
--------
>>> mountain_car_expert([-0.5, -0.01]), mountain_car_expert([-0.5, 0.01])
(0, 2)
>>> cart_pole_expert([0.0, 0.0, 0.05, 0.0])
1
"""

from __future__ import annotations

import numpy as np

__all__ = ["mountain_car_expert", "cart_pole_expert", "ContinuousTaxiExpert"]


def mountain_car_expert(state) -> int:
    """MountainCar-v0: push in the direction of the velocity (pumps energy; reaches the flag).

    From gymnasium's reset distribution it reaches the goal in about 120 steps.
    """
    return 2 if float(np.asarray(state, dtype=float)[1]) >= 0.0 else 0


def cart_pole_expert(state) -> int:
    """CartPole-v1: a linear controller on ``(x, x_dot, theta, theta_dot)`` that balances for 500 steps."""
    s = np.asarray(state, dtype=float)
    return int(0.1 * s[0] + 0.3 * s[1] + 10.0 * s[2] + 1.5 * s[3] > 0.0)


class ContinuousTaxiExpert:
    """Continuous Taxi (``factored_reco/ContinuousTaxi-v0``): the navigation planner on the Taxi map.

    Geodesic distances to every stand (Dijkstra around the map's walls) and a
    3-step lookahead over the true dynamics; see
    :class:`~factored_reco.envs.navigation.NavigationExpert`. It answers
    ``act_batch`` on many states at once. Use it as
    ``--expert factored_reco.envs.experts:ContinuousTaxiExpert``.
    """

    def __init__(self):
        from factored_reco.envs.continuous_taxi import taxi_params
        from factored_reco.envs.navigation import NavigationExpert

        self.planner = NavigationExpert(taxi_params())

    def act_batch(self, states) -> np.ndarray:
        return self.planner.act_batch(states)

    def __call__(self, state) -> int:
        return int(self.act_batch(np.asarray(state, dtype=float).reshape(1, -1))[0])
