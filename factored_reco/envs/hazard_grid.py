"""A small grid task with hazards: where an abstraction may drop variables and where it may not.

An agent walks on a grid to the goal cell its episode names; cells marked
``H`` are hazards (a pit, a cliff edge): stepping onto one ends the episode
with a penalty. The state is ``(row, col, goal)``; the bundled model
``models/hazard_grid.toml`` declares two abstractions:

- ``cell = {row, col}`` drops only ``goal``, which never changes and on which
  no hazard depends: its recovery moves are the data's moves copied to the
  other goals, and none of them can step onto a hazard. It is *safe*.
- ``row = {row}`` also drops ``col``. Moving up or down changes ``row`` in the
  same way in every column, so ``{row}`` is consistent for the transitions;
  but whether the step lands on a hazard depends on the column, which ``{row}``
  cannot see. Its recovery policy walks straight up or down whatever column it
  is in, into the hazard row.

The default layout (rows top to bottom, ``/`` between rows)::

    SSSSSSS      S: start cells (reset: uniform over them, and over the goals)
    .......
    HHH.HHH      H: hazards, one gap in the middle
    .......
    A.....B      A, B: the goal cells of the goals "A" and "B"

Every step costs ``step_reward`` (-1); reaching the episode's own goal cell
gives ``goal_reward`` (+20) instead and ends the episode; a hazard gives
``hazard_reward`` (-20) instead and ends it, or, with ``hazard_ends=False``, a
cliff as gymnasium's CliffWalking has: the penalty and a move back to the
first start cell (in reading order), the episode going on. Moves against the
border stay in place. The transition table ``P`` (gymnasium's toy-text form) is exact, and the
environment is registered as ``factored_reco/HazardGrid-v0`` with a 50-step
``TimeLimit`` when :mod:`factored_reco.envs` is imported.

Examples
--------
>>> import gymnasium as gym
>>> import factored_reco.envs
>>> env = gym.make(HAZARD_GRID_ID)
>>> env.spec.max_episode_steps, env.observation_space, env.action_space
(50, Discrete(70), Discrete(4))
>>> grid = HazardGrid()
>>> s = grid.encode(1, 0, 0)                     # row 1, col 0, goal A
>>> env.unwrapped.P[s][ACTIONS.index("down")]    # onto the hazard at (2, 0)
[(1.0, 28, -20.0, True)]
>>> grid.decode(28)
(2, 0, 0)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import gymnasium as gym
import numpy as np

from factored_reco.envs.tabular import TabularDynamics
from factored_reco.exceptions import ConfigError

__all__ = ["HazardGrid", "HazardGridEnv", "HAZARD_GRID_ID", "ACTIONS", "DEFAULT_LAYOUT"]

#: The gymnasium id of :class:`HazardGridEnv`.
HAZARD_GRID_ID = "factored_reco/HazardGrid-v0"

#: Action names, in the order of the action indices.
ACTIONS = ("down", "up", "right", "left")
_MOVES = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])

#: The bundled layout (``models/hazard_grid.toml``): rows top to bottom, ``/`` between rows.
DEFAULT_LAYOUT = "SSSSSSS/......./HHH.HHH/......./A.....B"

_CELLS = set(".SH") | set("ABCDEFGHIJKLMNOPQRSTUVWXYZ")


@dataclass(frozen=True)
class HazardGrid:
    """The grid, its hazards and goals, as arrays; :meth:`dynamics` is the exact ``P``.

    Parameters
    ----------
    layout : str
        Rows separated by ``/``: ``.`` floor, ``S`` a start cell, ``H`` a
        hazard, another capital letter a goal cell (one per goal, the goals
        ordered alphabetically).
    step_reward, goal_reward, hazard_reward : float
        Reward of a step, of reaching the episode's goal, of stepping onto a hazard.
    hazard_ends : bool
        A hazard ends the episode (a pit); False: it sends the agent back to
        the first start cell and the episode goes on (a cliff).

    Examples
    --------
    >>> cliff = HazardGrid(hazard_ends=False)
    >>> s = cliff.encode(1, 0, 0)
    >>> d = cliff.dynamics
    >>> cliff.decode(int(d.next_states[s, 0, 0])), float(d.rewards[s, 0, 0]), bool(d.terminated[s, 0, 0])
    ((0, 0, 0), -20.0, False)
    """

    layout: str = DEFAULT_LAYOUT
    step_reward: float = -1.0
    goal_reward: float = 20.0
    hazard_reward: float = -20.0
    hazard_ends: bool = True

    def __post_init__(self):
        rows = self.layout.split("/")
        if not rows or any(len(r) != len(rows[0]) for r in rows) or not rows[0]:
            raise ConfigError(
                f"layout {self.layout!r}: rows separated by '/' must all have the same length"
            )
        bad = sorted({c for r in rows for c in r} - _CELLS)
        if bad:
            raise ConfigError(
                f"layout {self.layout!r}: unknown cell {bad[0]!r} (cells: '.', 'S', 'H', or a "
                "capital letter for a goal)"
            )
        goals = sorted({c for r in rows for c in r} - set(".SH"))
        if not goals:
            raise ConfigError(f"layout {self.layout!r}: no goal cell (a capital letter)")
        if "S" not in self.layout:
            raise ConfigError(f"layout {self.layout!r}: no start cell 'S'")
        for g in goals:
            if sum(r.count(g) for r in rows) != 1:
                raise ConfigError(f"layout {self.layout!r}: goal {g!r} must appear exactly once")

    @cached_property
    def _grid(self) -> np.ndarray:
        return np.array([list(r) for r in self.layout.split("/")])

    @property
    def height(self) -> int:
        return self._grid.shape[0]

    @property
    def width(self) -> int:
        return self._grid.shape[1]

    @cached_property
    def goals(self) -> tuple[str, ...]:
        """Goal names, alphabetically (the values of the ``goal`` variable)."""
        return tuple(sorted(set(self._grid.ravel()) - set(".SH")))

    @cached_property
    def goal_cells(self) -> np.ndarray:
        """``(G, 2)`` array: the (row, col) of each goal."""
        return np.array([np.argwhere(self._grid == g)[0] for g in self.goals])

    @property
    def hazards(self) -> np.ndarray:
        """Bool array (height, width): the hazard cells."""
        return self._grid == "H"

    @property
    def n_states(self) -> int:
        return self.height * self.width * len(self.goals)

    def encode(self, row, col, goal):
        """State id of ``(row, col, goal)``: mixed radix, ``row`` most significant."""
        return (np.asarray(row) * self.width + np.asarray(col)) * len(self.goals) + np.asarray(goal)

    def decode(self, ids):
        """``(row, col, goal)`` of state ids."""
        ids = np.asarray(ids)
        G, W = len(self.goals), self.width
        out = (ids // G // W, ids // G % W, ids % G)
        return tuple(int(v) for v in out) if ids.ndim == 0 else out

    @cached_property
    def dynamics(self) -> TabularDynamics:
        """The exact transition table, as :class:`~factored_reco.envs.tabular.TabularDynamics`."""
        H, W = self.height, self.width
        r, c, g = self.decode(np.arange(self.n_states))
        r2 = np.clip(r[:, None] + _MOVES[:, 0], 0, H - 1)  # (S, A)
        c2 = np.clip(c[:, None] + _MOVES[:, 1], 0, W - 1)
        gr, gc = self.goal_cells[g, 0][:, None], self.goal_cells[g, 1][:, None]
        at_goal = (r2 == gr) & (c2 == gc)
        hazard = self.hazards[r2, c2]
        reward = np.where(
            at_goal, self.goal_reward, np.where(hazard, self.hazard_reward, self.step_reward)
        )
        nxt = self.encode(r2, c2, g[:, None])
        ends = at_goal | hazard
        if not self.hazard_ends:  # a cliff: back to the first start cell, the episode goes on
            sr, sc = np.argwhere(self._grid == "S")[0]
            nxt = np.where(hazard & ~at_goal, self.encode(sr, sc, g[:, None]), nxt)
            ends = at_goal
        start = (self._grid == "S")[r, c].astype(np.float64)
        return TabularDynamics(
            probs=np.ones((self.n_states, len(ACTIONS), 1)),
            next_states=nxt[..., None].astype(np.int64),
            rewards=reward[..., None].astype(np.float64),
            terminated=ends[..., None],
            initial=start / start.sum(),
        )


class HazardGridEnv(gym.Env):
    """:class:`HazardGrid` as a gymnasium toy-text environment (``Discrete`` state ids, a ``P`` table).

    Parameters
    ----------
    layout, step_reward, goal_reward, hazard_reward, hazard_ends
        As :class:`HazardGrid` (``env_kwargs`` of a model file may set them).
    """

    metadata = {"render_modes": []}

    def __init__(self, layout: str = DEFAULT_LAYOUT, **settings):
        self.grid = HazardGrid(layout, **settings)
        dyn = self.grid.dynamics
        self.observation_space = gym.spaces.Discrete(self.grid.n_states)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.initial_state_distrib = dyn.initial
        nxt, rew, term = (
            dyn.next_states[..., 0].tolist(),
            dyn.rewards[..., 0].tolist(),
            dyn.terminated[..., 0].tolist(),
        )
        self.P = {
            s: {a: [(1.0, nxt[s][a], rew[s][a], term[s][a])] for a in range(len(ACTIONS))}
            for s in range(self.grid.n_states)
        }
        self.s = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        p = self.initial_state_distrib
        self.s = int(self.np_random.choice(len(p), p=p))
        return self.s, {"prob": float(p[self.s])}

    def step(self, action):
        _, s2, r, term = self.P[self.s][int(action)][0]
        self.s = int(s2)
        return self.s, float(r), bool(term), False, {"prob": 1.0}
