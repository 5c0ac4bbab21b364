"""Experts: the scripted and optimal policies that demonstrate a task.

One place for every expert the toolkit ships:

- :class:`OptimalExpert`: the optimal policy of a tabular environment (its
  true MDP solved by value iteration), any model whose ``[model] env`` has a
  ``P`` table (Taxi-v4, FrozenLake-v1, the hazard grid, a user's own);
- :class:`ShortestPathExpert`: the grid taxi's delivery on shortest paths
  (:class:`~factored_reco.envs.grid_taxi.GridTaxi`, any size);
- :class:`NavigationExpert`: a planner for the continuous navigation task
  (:mod:`factored_reco.envs.navigation`), and :class:`ContinuousTaxiExpert`,
  the same planner on the continuous taxi's map;
- :func:`mountain_car_expert`, :func:`cart_pole_expert`: scripted
  controllers of gymnasium's classic-control tasks, and
  :func:`blackjack_expert`, the dealer's rule for Blackjack-v1 (a task
  without a ``P`` table: docs/blackjack.md writes the same expert as a
  user's module).

Each answers ``act_batch(states)`` (the functions ``state -> action``), so
:mod:`factored_reco.data.collection` rolls any of them out, and ``factored-reco
collect MODEL --expert factored_reco.experts:NAME`` names one on the command
line (the old path ``factored_reco.experts:NAME`` still works).

Examples
--------
>>> from factored_reco.envs.taxi import taxi_dynamics
>>> expert = OptimalExpert(taxi_dynamics())
>>> round(float(expert.values_[taxi_dynamics().initial > 0].mean()), 2)   # discounted, gamma 0.99
6.33
>>> from factored_reco.envs.grid_taxi import GridTaxi
>>> ShortestPathExpert(GridTaxi.standard()).act([0, 4, 4, 1])   # at G with the passenger: drop off
5
>>> mountain_car_expert([-0.5, -0.01]), mountain_car_expert([-0.5, 0.01])
(0, 2)
>>> cart_pole_expert([0.0, 0.0, 0.05, 0.0])
1
>>> blackjack_expert([13, 10, 0]), blackjack_expert([18, 10, 0])
('hit', 'stick')
"""

from __future__ import annotations

from dataclasses import replace
from functools import cached_property

import numpy as np

from factored_reco._validation import PLANNING_DISCOUNT, Bound, as_states, check_positive_float
from factored_reco.base import BasePolicy
from factored_reco.envs.continuous_taxi import taxi_params
from factored_reco.envs.grid_taxi import ACTIONS as TAXI_ACTIONS
from factored_reco.envs.grid_taxi import DROPOFF, PICKUP, GridTaxi
from factored_reco.envs.navigation import (
    ACTIONS,
    OUTCOME_CRASH,
    OUTCOME_GOAL,
    NavigationParams,
    navigation_step,
)
from factored_reco.envs.tabular import TabularDynamics
from factored_reco.exceptions import ConfigError, ParameterError
from factored_reco.model.factored_model import FactoredModel, load_model
from factored_reco.model.space import FactoredSpace
from factored_reco.solvers import greedy_actions, value_iteration

__all__ = [
    "OptimalExpert",
    "ShortestPathExpert",
    "NavigationExpert",
    "ContinuousTaxiExpert",
    "mountain_car_expert",
    "cart_pole_expert",
    "blackjack_expert",
]


class OptimalExpert(BasePolicy):
    """Greedy policy of the optimal values of a tabular MDP.

    An estimator (:class:`~factored_reco.base.BaseEstimator`): ``fit(dynamics)``
    solves the MDP and returns self; ``OptimalExpert(dynamics)`` is the
    documented shortcut that calls it. :meth:`bind` lets ``act_batch`` take
    the model's factored states; without it the expert acts on state ids
    (:meth:`act_ids`).

    Parameters
    ----------
    dynamics : TabularDynamics, optional
        The true environment; given here, the expert is fitted on construction.
    gamma : float
        Discount used to plan (0.99 makes the shortest successful route optimal
        in taxi).
    tol : float
        Value-iteration tolerance.

    Attributes
    ----------
    values_ : ndarray (S,)
        Optimal values.
    actions_ : ndarray (S,)
        Greedy action of every state id.
    """

    def __init__(
        self,
        dynamics: TabularDynamics | None = None,
        gamma: float = 0.99,
        tol: float = 1e-10,
    ):
        self.dynamics = dynamics
        self.gamma = PLANNING_DISCOUNT.check("OptimalExpert: gamma", gamma)
        self.tol = check_positive_float("OptimalExpert: tol", tol)
        self._space = None
        if (
            dynamics is not None
        ):  # the documented shortcut: OptimalExpert(dynamics) == .fit(dynamics)
            self.fit(dynamics)

    def fit(self, dynamics: TabularDynamics | None = None) -> OptimalExpert:
        """Solve the MDP of ``dynamics`` (default: the constructor's) by value iteration; returns self."""
        if dynamics is None:
            dynamics = self.dynamics
        if dynamics is None:
            raise ConfigError(
                "OptimalExpert.fit needs the environment's dynamics (a TabularDynamics)"
            )
        self.dynamics = dynamics
        P = dynamics.transition_matrices(absorbing_terminal=True)
        R = dynamics.expected_rewards().T  # (A, S)
        res = value_iteration(P, R, self.gamma, tol=self.tol)
        self.values_ = res.values
        self.actions_, _ = greedy_actions(P, res.values, self.gamma, R, tie_tol=1e-9)
        self.n_actions_ = dynamics.n_actions
        return self

    def act_ids(self, ids) -> np.ndarray:
        """Actions for state ids."""
        self._check_fitted("actions_")
        return self.actions_[np.asarray(ids, dtype=np.int64)]

    def bind(self, model: FactoredModel | str) -> OptimalExpert:
        """Let ``act_batch`` take the model's factored states; returns self."""
        self._model = load_model(model)
        self._space = FactoredSpace(self._model.sizes)
        return self

    def _state_model(self):
        return getattr(self, "_model", None)

    def act_batch(self, states) -> np.ndarray:
        if self._space is None:
            raise ConfigError(
                "call bind(model) before act_batch on factored states, or use act_ids on state ids"
            )
        return self.act_ids(self._space.encode(as_states(self._model, states), check_input=False))


class ShortestPathExpert(BasePolicy):
    """Drives to the passenger, picks up, drives to the destination, drops off, on shortest paths.

    One BFS per location gives every cell's distance to it; among the moves
    that shorten the distance the lowest action index wins (so at 5x5 the
    expert matches the optimal greedy policy of Taxi-v4 with ``gamma = 0.99``).
    With slips it keeps the same plan (optimal without slips).

    Parameters
    ----------
    taxi : GridTaxi

    Examples
    --------
    >>> expert = ShortestPathExpert(GridTaxi.standard())
    >>> expert.act([4, 0, 2, 1]), expert.act([4, 0, 4, 1]), expert.act([0, 4, 4, 1])
    (4, 1, 5)
    """

    def __init__(self, taxi: GridTaxi):
        self.taxi = taxi
        self.distances_ = taxi.location_distances

    def _n_actions(self) -> int:
        return len(TAXI_ACTIONS)

    def act_batch(self, states) -> np.ndarray:
        s = np.asarray(states, dtype=np.int64)
        if s.ndim == 1:
            s = s[None, :]
        t = self.taxi
        cell = s[:, 0] * t.width + s[:, 1]
        p, d = s[:, 2], s[:, 3]
        target = np.where(p < t.in_taxi, p, d)
        dist = self.distances_
        here = dist[target, cell]
        best = np.full(len(s), -1, dtype=np.int64)
        for a in range(3, -1, -1):  # lowest index wins: write it last
            ok = dist[target, t.next_cell[a, cell]] == here - 1
            best[ok] = a
        arrived = cell == t.location_cells[target]
        return np.where(arrived, np.where(p < t.in_taxi, PICKUP, DROPOFF), best)

    def act_ids(self, ids) -> np.ndarray:
        """Actions for flat state ids."""
        return self.act_batch(self.taxi.space.decode(ids))


class NavigationExpert(BasePolicy):
    """A planner that solves the navigation task: geodesic distances plus lookahead.

    For every goal, Dijkstra over a grid of ``resolution``-sized cells (walls
    inflated by ``clearance``) gives the walking distance to the goal. In a
    state, the expert tries every action sequence of length ``depth`` on the
    true dynamics and takes the first action of the best: reaching the goal
    soonest, else the fewest steps plus remaining distance over the top speed;
    sequences that crash are never chosen while another survives.

    Parameters
    ----------
    params : NavigationParams, optional
    depth : int
        Lookahead depth (``4 ** depth`` sequences per state).
    resolution : float
        Grid cell size of the distance fields.
    clearance : float
        Distance the planned route keeps from walls.

    Examples
    --------
    >>> expert = NavigationExpert()
    >>> s = np.array([[3.0, 48.0, 0.0, 0.0, 15.0, 48.0]])   # goal straight east
    >>> ACTIONS[expert.act(s[0])]
    'east'
    """

    def __init__(
        self,
        params: NavigationParams | None = None,
        depth: int = 3,
        resolution: float = 1.0,
        clearance: float = 2.0,
    ):
        self.params = params if params is not None else NavigationParams()
        self.depth = Bound("int", 1, 8).check("NavigationExpert: depth", depth)
        size = min(self.params.layout.width, self.params.layout.height)
        self.resolution = Bound("float", 0, size / 2, low_open=True).check(
            "NavigationExpert: resolution", resolution
        )
        self.clearance = Bound("float", 0, None).check("NavigationExpert: clearance", clearance)

    @cached_property
    def _fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance fields ``(n_goals, ny, nx)`` on cell centers, and the centers."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        lay = self.params.layout
        res = self.resolution
        xs = np.arange(res / 2, lay.width, res)
        ys = np.arange(res / 2, lay.height, res)
        gx, gy = np.meshgrid(xs, ys)
        pts = np.column_stack([gx.ravel(), gy.ravel()])
        free = lay.free(pts, self.clearance)
        ny, nx = len(ys), len(xs)
        ids = np.arange(ny * nx).reshape(ny, nx)
        rows, cols, w = [], [], []
        for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
            j0, j1 = max(0, -dj), nx - max(0, dj)
            a = ids[0 : ny - di, j0:j1].ravel()
            b = ids[di:ny, j0 + dj : j1 + dj].ravel()
            ok = free[a] & free[b]
            rows.append(a[ok])
            cols.append(b[ok])
            w.append(np.full(int(ok.sum()), res * np.hypot(di, dj)))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        graph = coo_matrix((ww, (r, c)), shape=(ny * nx, ny * nx)).tocsr()
        goals = lay.goal_array
        gi = np.clip(np.floor(goals / res).astype(np.int64), 0, [nx - 1, ny - 1])
        sources = ids[gi[:, 1], gi[:, 0]]
        dist = dijkstra(graph, directed=False, indices=sources)
        dist[:, ~free] = np.inf
        return dist.reshape(len(goals), ny, nx), xs, ys

    def distance_to_goal(self, points, goal_index) -> np.ndarray:
        """Walking distance from points ``(n, 2)`` to their goals (``inf`` near walls)."""
        fields, xs, ys = self._fields
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        res = self.resolution
        i = np.clip(np.floor(p[:, 0] / res).astype(np.int64), 0, len(xs) - 1)
        j = np.clip(np.floor(p[:, 1] / res).astype(np.int64), 0, len(ys) - 1)
        gp = self.params.layout.goal_array[goal_index]
        straight = np.hypot(*(p - gp).T)
        d = fields[goal_index, j, i]
        # inside the goal's own cell neighborhood, the straight distance is exact
        return np.where(straight < 2 * res, straight, d)

    def goal_index(self, states) -> np.ndarray:
        """Index of each state's goal among the layout's goals."""
        g = self.params.layout.goal_array
        s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        return np.argmin(np.abs(s[:, None, 4:6] - g[None]).sum(axis=2), axis=1)

    def _n_actions(self) -> int:
        return len(ACTIONS)

    def act_batch(self, states) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        if s.ndim != 2 or s.shape[1] != 6 or not np.isfinite(s).all():
            raise ParameterError(
                "NavigationExpert: states must be finite, of shape (n, 6) for x, y, dx, dy, goal_x, "
                f"goal_y; got shape {s.shape}"
                + ("" if np.isfinite(s).all() else " with NaN or inf")
            )
        n, k, depth = len(s), len(ACTIONS), self.depth
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        gidx = self.goal_index(s)
        seqs = (
            np.array(np.meshgrid(*[np.arange(k)] * depth, indexing="ij")).reshape(depth, -1).T
        )  # (m, depth)
        m = len(seqs)
        cur = np.repeat(s, m, axis=0)
        g_rep = np.repeat(gidx, m)
        cost = np.zeros(n * m)
        done = np.zeros(n * m, dtype=bool)
        vmax = self.params.max_speed
        for t in range(depth):
            acts = np.tile(seqs[:, t], n)
            live = ~done
            nxt, _, out = navigation_step(self.params, cur[live], acts[live])
            idx = np.flatnonzero(live)
            goal = out == OUTCOME_GOAL
            crash = out == OUTCOME_CRASH
            cost[idx[goal]] = t - 1e6
            cost[idx[crash]] = 1e9
            done[idx[goal | crash]] = True
            cur[idx] = nxt
        live = ~done
        d = self.distance_to_goal(cur[live, 0:2], g_rep[live])
        cost[live] = depth + np.where(np.isfinite(d), d / vmax, 1e7)
        cost = cost.reshape(n, m)
        best = np.argmin(cost, axis=1)  # ties: the lowest sequence index (lowest first action)
        return seqs[best, 0].astype(np.int64)

    def with_params(self, **changes) -> NavigationExpert:
        """A copy planning for modified dynamics (``NavigationParams`` fields)."""
        return NavigationExpert(
            replace(self.params, **changes), self.depth, self.resolution, self.clearance
        )


class ContinuousTaxiExpert:
    """Continuous Taxi (``factored_reco/ContinuousTaxi-v0``): the navigation planner on the Taxi map.

    Geodesic distances to every stand (Dijkstra around the map's walls) and a
    3-step lookahead over the true dynamics; see
    :class:`NavigationExpert`. It answers
    ``act_batch`` on many states at once. Use it as
    ``--expert factored_reco.experts:ContinuousTaxiExpert``.
    """

    def __init__(self):
        self.planner = NavigationExpert(taxi_params())

    def act_batch(self, states) -> np.ndarray:
        return self.planner.act_batch(states)

    def __call__(self, state) -> int:
        return int(self.act_batch(np.asarray(state, dtype=float).reshape(1, -1))[0])


def mountain_car_expert(state) -> int:
    """MountainCar-v0: push in the direction of the velocity (pumps energy; reaches the flag).

    From gymnasium's reset distribution it reaches the goal in about 120 steps.
    """
    return 2 if float(np.asarray(state, dtype=float)[1]) >= 0.0 else 0


def cart_pole_expert(state) -> int:
    """CartPole-v1: a linear controller on ``(x, x_dot, theta, theta_dot)`` that balances for 500 steps."""
    s = np.asarray(state, dtype=float)
    return int(0.1 * s[0] + 0.3 * s[1] + 10.0 * s[2] + 1.5 * s[3] > 0.0)


def blackjack_expert(state) -> str:
    """Blackjack-v1 (model ``blackjack``): hit below 17, stick from 17 on, the dealer's own rule.

    ``state`` is ``(player_sum, dealer, usable_ace)``; it answers by action name.
    """
    return "hit" if int(np.asarray(state)[0]) < 17 else "stick"
