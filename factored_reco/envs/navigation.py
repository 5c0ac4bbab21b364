"""The paper's continuous navigation task (Figures 5 and 6) as a gymnasium environment.

A point moves in a walled rectangle towards one of four goal locations. The
state is ``(x, y, dx, dy, goal_x, goal_y)``: position, displacement per step
(velocity) and the goal of the episode. The actions ``north, south, west,
east`` add a fixed acceleration in their direction, and the displacement
decays each step::

    (dx', dy') = decay * (dx, dy) + accel * direction(a)
    (x', y')   = (x, y) + (dx', dy')

so that ``|dx|, |dy| < accel / (1 - decay)`` always (the bounds of the model
file ``models/navigation.toml``). Every step costs ``-1``; reaching the goal
(the segment of the move passes within ``goal_radius`` of it) gives ``+100``
instead, and hitting a wall or the border (the segment of the move crosses
it) gives the crash penalty instead; both end the episode. Reaching the step
limit gives the timeout penalty and truncates the episode.

Demonstrations start on the goal's vertical half (``start="goal_half"``: the
same side of ``x = width / 2`` as the goal), so part of the state space is
never demonstrated; test episodes start anywhere (``start="anywhere"``).

All dynamics are vectorized (:func:`navigation_step` steps many states at
once); :class:`NavigationEnv` is the one-episode gymnasium view of them.
:class:`~factored_reco.experts.NavigationExpert` is a planner (geodesic
distance fields plus a short lookahead over the true dynamics) that solves
the task, and :func:`~factored_reco.data.collection.rollout_navigation` rolls any
policy out from many start states at once.

Examples
--------
>>> env = NavigationEnv()
>>> obs, info = env.reset(seed=0)
>>> obs.shape, env.action_space
((6,), Discrete(4))
>>> obs, reward, terminated, truncated, info = env.step(ACTIONS.index("east"))
>>> float(obs[2]), float(obs[3]), reward       # dx = 0.5 * 0 + 2, dy = 0
(2.0, 0.0, -1.0)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from factored_reco._validation import as_rng
from factored_reco.exceptions import ConfigError

__all__ = [
    "ACTIONS",
    "DIRECTIONS",
    "START_KINDS",
    "NavigationLayout",
    "NavigationParams",
    "NavigationEnv",
    "navigation_step",
    "sample_starts",
    "OUTCOME_GOAL",
    "OUTCOME_CRASH",
    "OUTCOME_TIMEOUT",
    "OUTCOME_RUNNING",
]

#: Action names, in index order (as in ``models/navigation.toml``).
ACTIONS = ("north", "south", "west", "east")
#: Unit direction of every action, shape (4, 2): north = +y, east = +x.
DIRECTIONS = np.array([[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]])

#: Start distributions of :func:`sample_starts` and :class:`NavigationEnv`.
START_KINDS = ("anywhere", "goal_half", "goal_half_y")

#: Outcome codes of a step or an episode.
OUTCOME_RUNNING, OUTCOME_GOAL, OUTCOME_CRASH, OUTCOME_TIMEOUT = 0, 1, 2, 3


@dataclass(frozen=True)
class NavigationLayout:
    """Arena, walls and goal locations.

    Parameters
    ----------
    width, height : float
        The arena is ``[0, width] x [0, height]``; its border is a wall.
    walls : tuple of (x0, y0, x1, y1)
        Axis-aligned wall rectangles.
    goals : tuple of (x, y)
        Goal locations; an episode's goal is one of them.
    goal_radius : float
        The goal is reached when a move passes within this distance of it.

    Examples
    --------
    >>> layout = NavigationLayout()
    >>> len(layout.goals), layout.free([[15.0, 30.0], [5.0, 5.0]]).tolist()
    (4, [False, True])
    """

    width: float = 60.0
    height: float = 60.0
    walls: tuple[tuple[float, float, float, float], ...] = (
        (6.0, 28.0, 24.0, 32.0),  # a bar across each half, open in the middle and at the border
        (36.0, 28.0, 54.0, 32.0),
    )
    goals: tuple[tuple[float, float], ...] = (
        (15.0, 48.0),
        (15.0, 12.0),
        (45.0, 48.0),
        (45.0, 12.0),
    )
    goal_radius: float = 2.0

    def __post_init__(self):
        if not (self.width > 0 and self.height > 0):
            raise ConfigError(
                f"NavigationLayout: width and height must be > 0; got {self.width}, {self.height}"
            )
        if not self.goals:
            raise ConfigError("NavigationLayout: goals must name at least one (x, y) location")
        for w in self.walls:
            if len(w) != 4 or not (w[0] < w[2] and w[1] < w[3]):
                raise ConfigError(
                    f"NavigationLayout: a wall must be (x0, y0, x1, y1) with x0 < x1, y0 < y1; got {w}"
                )
        g = self.goal_array
        inside = (
            (g[:, 0] <= 0) | (g[:, 0] >= self.width) | (g[:, 1] <= 0) | (g[:, 1] >= self.height)
        )
        if inside.any() or not self.free(g, margin=self.goal_radius).all():
            bad = tuple(g[int(np.flatnonzero(inside | ~self.free(g, margin=self.goal_radius))[0])])
            raise ConfigError(
                f"NavigationLayout: goal {bad} must lie in free space, at least goal_radius "
                f"({self.goal_radius}) from every wall and the border"
            )

    @property
    def goal_array(self) -> np.ndarray:
        """Goals as a float64 array of shape (n_goals, 2)."""
        return np.asarray(self.goals, dtype=np.float64).reshape(-1, 2)

    @property
    def wall_array(self) -> np.ndarray:
        """Walls as a float64 array of shape (n_walls, 4)."""
        return np.asarray(self.walls, dtype=np.float64).reshape(-1, 4)

    def free(self, points, margin: float = 0.0) -> np.ndarray:
        """Whether points (``(n, 2)``) lie in the arena, ``margin`` away from walls and border."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        ok = (p[:, 0] >= margin) & (p[:, 0] <= self.width - margin)
        ok &= (p[:, 1] >= margin) & (p[:, 1] <= self.height - margin)
        w = self.wall_array
        if len(w):
            x, y = p[:, 0:1], p[:, 1:2]
            hit = (
                (x > w[:, 0] - margin)
                & (x < w[:, 2] + margin)
                & (y > w[:, 1] - margin)
                & (y < w[:, 3] + margin)
            )
            ok &= ~hit.any(axis=1)
        return ok


@dataclass(frozen=True)
class NavigationParams:
    """Dynamics and rewards of the navigation task.

    Parameters
    ----------
    layout : NavigationLayout
    accel : float
        Acceleration added by every action, in its direction.
    decay : float
        Factor the displacement keeps each step, in ``[0, 1)``.
    max_steps : int
        Step limit of an episode.
    step_reward, goal_reward, crash_reward, timeout_reward : float
        Reward of an ordinary step, of reaching the goal, of hitting a wall or
        the border, and of the step that reaches the step limit.
    start_margin : float
        Start positions keep this distance from walls, the border and the goal.
    """

    layout: NavigationLayout = field(default_factory=NavigationLayout)
    accel: float = 2.0
    decay: float = 0.5
    max_steps: int = 100
    step_reward: float = -1.0
    goal_reward: float = 100.0
    crash_reward: float = -100.0
    timeout_reward: float = -100.0
    start_margin: float = 2.0

    def __post_init__(self):
        if not 0.0 <= self.decay < 1.0:
            raise ConfigError(f"NavigationParams: decay must be in [0, 1); got {self.decay}")
        if not self.accel > 0:
            raise ConfigError(f"NavigationParams: accel must be > 0; got {self.accel}")
        if int(self.max_steps) < 1:
            raise ConfigError(f"NavigationParams: max_steps must be >= 1; got {self.max_steps}")

    @property
    def max_speed(self) -> float:
        """The bound ``accel / (1 - decay)`` of ``|dx|`` and ``|dy|``."""
        return self.accel / (1.0 - self.decay)

    @property
    def lows(self) -> np.ndarray:
        """Lower bounds of ``(x, y, dx, dy, goal_x, goal_y)``."""
        v = self.max_speed
        return np.array([0.0, 0.0, -v, -v, 0.0, 0.0])

    @property
    def highs(self) -> np.ndarray:
        """Upper bounds of ``(x, y, dx, dy, goal_x, goal_y)``."""
        w, h, v = self.layout.width, self.layout.height, self.max_speed
        return np.array([w, h, v, v, w, h])


def _segment_box_entry(p: np.ndarray, d: np.ndarray, box: np.ndarray) -> np.ndarray:
    """First ``t in [0, 1]`` where ``p + t d`` enters the open boxes; ``inf`` if never.

    ``p, d``: (n, 2); ``box``: (m, 4). Returns (n, m).
    """
    n, m = len(p), len(box)
    if m == 0:
        return np.full((n, 0), np.inf)
    t_lo = np.full((n, m), -np.inf)
    t_hi = np.full((n, m), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            lo, hi = box[None, :, axis], box[None, :, axis + 2]
            pa, da = p[:, axis : axis + 1], d[:, axis : axis + 1]
            t1, t2 = (lo - pa) / da, (hi - pa) / da
            moving = da != 0
            a_lo = np.where(
                moving, np.minimum(t1, t2), np.where((pa > lo) & (pa < hi), -np.inf, np.inf)
            )
            a_hi = np.where(
                moving, np.maximum(t1, t2), np.where((pa > lo) & (pa < hi), np.inf, -np.inf)
            )
            t_lo = np.maximum(t_lo, a_lo)
            t_hi = np.minimum(t_hi, a_hi)
    hit = (t_hi > t_lo) & (t_hi > 0) & (t_lo <= 1)
    return np.where(hit, np.maximum(t_lo, 0.0), np.inf)


def _segment_border_exit(p: np.ndarray, d: np.ndarray, width: float, height: float) -> np.ndarray:
    """First ``t in [0, 1]`` where ``p + t d`` leaves the arena; ``inf`` if never. Shape (n,)."""
    t = np.full(len(p), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, size in ((0, width), (1, height)):
            da, pa = d[:, axis], p[:, axis]
            ta = np.where(da > 0, (size - pa) / da, np.where(da < 0, -pa / da, np.inf))
            t = np.minimum(t, np.where(ta <= 1, np.maximum(ta, 0.0), np.inf))
    return t


def _segment_goal_entry(p: np.ndarray, d: np.ndarray, g: np.ndarray, r: float) -> np.ndarray:
    """First ``t in [0, 1]`` with ``|p + t d - g| <= r``; ``inf`` if never. Shape (n,)."""
    q = p - g
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * np.einsum("ij,ij->i", q, d)
    c = np.einsum("ij,ij->i", q, q) - r * r
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
        t2 = (-b + np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    inside = c <= 0
    hit = (a > 0) & (disc >= 0) & (t2 >= 0) & (t1 <= 1)
    return np.where(inside, 0.0, np.where(hit, np.maximum(t1, 0.0), np.inf))


def navigation_step(
    params: NavigationParams, states, actions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step many states at once (the step limit is the caller's).

    Parameters
    ----------
    params : NavigationParams
    states : array_like, shape (n, 6)
        ``(x, y, dx, dy, goal_x, goal_y)``.
    actions : array_like of int, shape (n,)
        Indices into :data:`ACTIONS`.

    Returns
    -------
    next_states : ndarray (n, 6)
        After a crash, the point where the move met the wall or border.
    rewards : ndarray (n,)
    outcomes : ndarray of int (n,)
        :data:`OUTCOME_RUNNING`, :data:`OUTCOME_GOAL` or :data:`OUTCOME_CRASH`.

    Examples
    --------
    >>> p = NavigationParams()
    >>> s = np.array([[10.0, 10.0, 4.0, 0.0, 45.0, 48.0]])
    >>> nxt, r, out = navigation_step(p, s, [ACTIONS.index("north")])
    >>> nxt[0, :4].tolist(), float(r[0]), int(out[0])   # dx: 0.5 * 4, dy: 0 + 2
    ([12.0, 12.0, 2.0, 2.0], -1.0, 0)
    """
    s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
    a = np.asarray(actions, dtype=np.int64).reshape(-1)
    if len(a) != len(s):
        raise ConfigError(f"navigation_step: {len(s)} states but {len(a)} actions")
    if len(a) and (a.min() < 0 or a.max() >= len(ACTIONS)):
        raise ConfigError(
            f"navigation_step: actions must be in 0..{len(ACTIONS) - 1} ({', '.join(ACTIONS)})"
        )
    layout = params.layout
    p, g = s[:, 0:2], s[:, 4:6]
    vel = params.decay * s[:, 2:4] + params.accel * DIRECTIONS[a]
    vmax = params.max_speed
    vel = np.clip(vel, -vmax, vmax)
    t_wall = _segment_box_entry(p, vel, layout.wall_array).min(axis=1, initial=np.inf)
    t_wall = np.minimum(t_wall, _segment_border_exit(p, vel, layout.width, layout.height))
    t_goal = _segment_goal_entry(p, vel, g, layout.goal_radius)
    goal = np.isfinite(t_goal) & (t_goal <= t_wall)
    crash = np.isfinite(t_wall) & ~goal
    t_end = np.where(crash, t_wall, 1.0)
    nxt = s.copy()
    nxt[:, 0:2] = np.clip(p + t_end[:, None] * vel, [0.0, 0.0], [layout.width, layout.height])
    nxt[:, 2:4] = vel
    rewards = np.where(
        goal, params.goal_reward, np.where(crash, params.crash_reward, params.step_reward)
    )
    outcomes = np.where(goal, OUTCOME_GOAL, np.where(crash, OUTCOME_CRASH, OUTCOME_RUNNING)).astype(
        np.int64
    )
    return nxt, rewards, outcomes


def sample_starts(
    params: NavigationParams, n: int, seed=None, start: str = "anywhere", goals=None
) -> np.ndarray:
    """Random start states: a goal, and a free position at rest.

    Parameters
    ----------
    params : NavigationParams
    n : int
    seed : int, Generator or None
    start : {"anywhere", "goal_half", "goal_half_y"}
        ``"goal_half"``: the position is on the goal's side of ``x = width / 2``
        (how the navigation task's demonstrations start); ``"goal_half_y"``:
        on the goal's side of ``y = height / 2``; ``"anywhere"``: in the
        whole arena.
    goals : array_like of int, optional
        Goal index of every start (default: uniform).

    Returns
    -------
    ndarray (n, 6)

    Examples
    --------
    >>> p = NavigationParams()
    >>> s = sample_starts(p, 500, seed=1, start="goal_half")
    >>> bool(np.all((s[:, 0] < 30) == (s[:, 4] < 30))), bool(p.layout.free(s[:, :2], 2.0).all())
    (True, True)
    """
    if start not in START_KINDS:
        raise ConfigError(
            f"sample_starts: start must be one of {', '.join(START_KINDS)}; got {start!r}"
        )
    rng = as_rng(seed)
    layout = params.layout
    goal_xy = layout.goal_array
    if goals is None:
        gi = rng.integers(len(goal_xy), size=n)
    else:
        gi = np.broadcast_to(np.asarray(goals, dtype=np.int64), (n,))
    out = np.zeros((n, 6))
    out[:, 4:6] = goal_xy[gi]
    todo = np.arange(n)
    half = layout.width / 2.0
    for _ in range(1000):  # rejection sampling; each round keeps the valid draws
        if len(todo) == 0:
            break
        m = len(todo)
        xy = rng.random((m, 2)) * [layout.width, layout.height]
        if start == "goal_half":
            left = out[todo, 4] < half
            xy[:, 0] = np.where(left, xy[:, 0] * 0.5, half + xy[:, 0] * 0.5)
        elif start == "goal_half_y":
            mid = layout.height / 2.0
            low = out[todo, 5] < mid
            xy[:, 1] = np.where(low, xy[:, 1] * 0.5, mid + xy[:, 1] * 0.5)
        ok = layout.free(xy, params.start_margin)
        ok &= np.hypot(*(xy - out[todo, 4:6]).T) > layout.goal_radius + params.start_margin
        out[todo[ok], 0:2] = xy[ok]
        todo = todo[~ok]
    if len(todo):
        raise ConfigError("sample_starts: found no free start position; the walls cover the arena")
    return out


class NavigationEnv(gym.Env):
    """The navigation task as a gymnasium environment (one episode at a time).

    Parameters
    ----------
    params : NavigationParams, optional
    start : {"anywhere", "goal_half", "goal_half_y"}
        Start distribution of :meth:`reset` (see :func:`sample_starts`).
    render_mode : None
        No rendering; the experiment draws episodes with matplotlib.

    Notes
    -----
    ``reset(options={"state": s})`` starts from a given state,
    ``reset(options={"goal": i})`` fixes the goal index and
    ``reset(options={"start": "anywhere"})`` overrides ``start`` for one episode. ``info`` carries
    ``"outcome"`` (see :data:`OUTCOME_GOAL` and friends).
    """

    metadata = {"render_modes": []}

    def __init__(
        self, params: NavigationParams | None = None, start: str = "anywhere", render_mode=None
    ):
        self.params = params if params is not None else NavigationParams()
        if start not in START_KINDS:
            raise ConfigError(
                f"NavigationEnv: start must be one of {', '.join(START_KINDS)}; got {start!r}"
            )
        self.start = start
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(
            self.params.lows, self.params.highs, dtype=np.float64
        )
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self._state = None
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            state = np.asarray(options["state"], dtype=np.float64).reshape(6)
        else:
            start = options.get("start", self.start)
            if start not in START_KINDS:
                raise ConfigError(
                    f"NavigationEnv.reset: options['start'] must be one of {', '.join(START_KINDS)}; "
                    f"got {start!r}"
                )
            state = sample_starts(self.params, 1, self.np_random, start, options.get("goal"))[0]
        self._state = state
        self._t = 0
        return state.copy(), {"outcome": OUTCOME_RUNNING}

    def step(self, action):
        if self._state is None:
            raise ConfigError("NavigationEnv: call reset() before step()")
        nxt, r, out = navigation_step(self.params, self._state[None, :], [int(action)])
        self._t += 1
        outcome = int(out[0])
        reward = float(r[0])
        truncated = outcome == OUTCOME_RUNNING and self._t >= self.params.max_steps
        if truncated:
            reward = float(self.params.timeout_reward)
            outcome = OUTCOME_TIMEOUT
        self._state = nxt[0]
        return (
            self._state.copy(),
            reward,
            outcome in (OUTCOME_GOAL, OUTCOME_CRASH),
            truncated,
            {"outcome": outcome},
        )
