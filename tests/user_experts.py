"""A user's code, as a user would write it: experts for gymnasium tasks, good and broken, and an environment without ``P``.

The tests name these as ``--expert tests.user_experts:NAME`` (the repository
root is the current directory of every CLI test) and register the
environment with ``--allow-env-module tests.user_experts``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

# --------------------------------------------------------------- Blackjack-v1


def blackjack_policy(state):
    """Hit below 17, stick from 17 on: a function of the value-index vector."""
    player_sum, dealer, usable_ace = state
    return "hit" if player_sum < 17 else "stick"


class BlackjackBatch:
    """The same policy as an object answering a whole batch at once."""

    def act_batch(self, states):
        return np.where(np.asarray(states)[:, 0] < 17, 1, 0)


# ---------------------------------------------------------------- Acrobot-v1

ACROBOT = """\
[model]
name = "acrobot"
env = "Acrobot-v1"

[variables]
cos1 = { low = -1.0, high = 1.0 }
sin1 = { low = -1.0, high = 1.0 }
cos2 = { low = -1.0, high = 1.0 }
sin2 = { low = -1.0, high = 1.0 }
omega1 = { low = -12.567, high = 12.567 }
omega2 = { low = -28.275, high = 28.275 }

[actions]
names = ["push_neg", "none", "push_pos"]

[dbn]
reward = ["cos1", "sin1", "cos2", "sin2"]
terminal = ["cos1", "sin1", "cos2", "sin2"]
failure = []

[dbn.default]
cos1 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
sin1 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
cos2 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
sin2 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
omega1 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
omega2 = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]

[abstractions]
state = ["cos1", "sin1", "cos2", "sin2", "omega1", "omega2"]
"""


def acrobot_expert(state):
    """Pump energy: torque in the direction link 2 swings (reaches the line in about 80 steps)."""
    return 2 if state[5] > 0 else 0


# ------------------------------------------------------- experts that misbehave


def answers_nan(state):
    return float("nan")


def answers_inf(state):
    return float("inf")


def answers_none(state):
    return None


def answers_pair(state):
    return (0, 1)


def answers_fraction(state):
    return 1.7


def answers_out_of_range(state):
    return 7


def answers_unknown_name(state):
    return "double_down"


def answers_bool(state):
    return True


class BatchTwoD:
    def act_batch(self, states):
        return np.zeros((len(states), 2), dtype=np.int64)


class BatchEmpty:
    def act_batch(self, states):
        return np.zeros(0, dtype=np.int64)


class BatchShort:
    def act_batch(self, states):
        return np.zeros(max(len(states) - 1, 0), dtype=np.int64)


def raises(state):
    return {"a": 1}["no such key"]


class RaisesInConstructor:
    def __init__(self):
        raise RuntimeError("the weights file is missing")

    def act(self, state):  # pragma: no cover - never constructed
        return 0


NOT_AN_EXPERT = 42

#: The broken experts by name, with what the one-line message must say.
BROKEN = {
    "answers_nan": "returned float nan",
    "answers_inf": "returned float inf",
    "answers_none": "returned NoneType None",
    "answers_pair": r"returned tuple \(0, 1\)",
    "answers_fraction": "returned float 1.7",
    "answers_out_of_range": r"returned action 7 \(out of range\)",
    "answers_unknown_name": "the unknown action name 'double_down'",
    "answers_bool": "returned bool True",
    "BatchTwoD": r"act_batch returned shape \(\d+, 2\)",
    "BatchEmpty": r"act_batch returned shape \(0,\)",
    "BatchShort": r"act_batch returned shape \(\d+,\) .* for \d+ states",
    "raises": "raised KeyError: 'no such key', asked for state",
    "RaisesInConstructor": r"constructing RaisesInConstructor\(\) raised RuntimeError: the weights file is missing",
    "NOT_AN_EXPERT": "an expert must be a callable state -> action",
}


# ------------------------------------------- an environment that hides its table


class HiddenLake(gym.Env):
    """FrozenLake without its ``P`` table, observed as ``MultiDiscrete([4, 4])`` (row, column)."""

    metadata = {"render_modes": []}

    def __init__(self, is_slippery: bool = True):
        from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

        self._lake = FrozenLakeEnv(is_slippery=is_slippery)
        self.observation_space = gym.spaces.MultiDiscrete([4, 4])
        self.action_space = gym.spaces.Discrete(4)

    def _obs(self, s):
        return np.array([int(s) // 4, int(s) % 4], dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        s, info = self._lake.reset(seed=seed)
        return self._obs(s), info

    def step(self, action):
        s, r, term, trunc, info = self._lake.step(int(action))
        return self._obs(s), r, term, trunc, info


HIDDEN_ID = "user_experts/HiddenLake-v0"
if HIDDEN_ID not in gym.registry:
    gym.register(HIDDEN_ID, entry_point=HiddenLake, max_episode_steps=100)

HIDDEN_LAKE = """\
[model]
name = "hidden_lake"
env = "user_experts/HiddenLake-v0"

[variables]
row = { size = 4 }
col = { size = 4 }

[actions]
names = ["left", "down", "right", "up"]

[dbn]
reward = ["row", "col"]
terminal = ["row", "col"]

[dbn.default]
row = ["row"]
col = ["col"]

[abstractions]
row = ["row"]
col = ["col"]
"""

#: FrozenLake's 4x4 map: S start, F frozen, H hole, G goal.
LAKE_MAP = ("SFFF", "FHFH", "FFFH", "HFFG")


def lake_expert(state):
    """Down the first column, then right along the bottom row (reaches G when nothing slips)."""
    row, col = int(state[0]), int(state[1])
    if col == 0 and row < 2:
        return "down"
    if row == 2 and col < 1:
        return "right"
    if col == 1 and row == 2:
        return "down"
    return "right"


class HazardOptimal:
    """The optimal policy of the hazard grid's P table, handed over as a user's own expert object."""

    def __init__(self):
        from factored_reco.envs import dynamics_for
        from factored_reco.experts import OptimalExpert

        self._expert = OptimalExpert(dynamics_for("hazard_grid")).bind("hazard_grid")

    def act_batch(self, states):
        return self._expert.act_batch(states)
