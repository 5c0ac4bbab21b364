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

__all__ = ["mountain_car_expert", "cart_pole_expert"]


def mountain_car_expert(state) -> int:
    """MountainCar-v0: push in the direction of the velocity (pumps energy; reaches the flag).

    From gymnasium's reset distribution it reaches the goal in about 120 steps.
    """
    return 2 if float(np.asarray(state, dtype=float)[1]) >= 0.0 else 0


def cart_pole_expert(state) -> int:
    """CartPole-v1: a linear controller on ``(x, x_dot, theta, theta_dot)`` that balances for 500 steps."""
    s = np.asarray(state, dtype=float)
    return int(0.1 * s[0] + 0.3 * s[1] + 10.0 * s[2] + 1.5 * s[3] > 0.0)
