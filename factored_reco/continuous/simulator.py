"""The recovery simulator of continuous RECO (Definition 6).

States are ground states; only the abstraction's variables move, by the
learned transition model ``phi_T``; the other variables keep their values.
The reward of ``(s_t, a_t, s_{t+1})`` is

- ``+1`` if ``s_{t+1}`` is near the data (``d(s_{t+1}, D) < zeta_D``): the
  agent is back where the imitation policy is trusted; the episode ends;
- ``0`` else, if ``a_t`` was taken from an abstract state near ``s_bar_t``
  (``d_a((s_bar_t, a_t), D_bar) < zeta_mu``): a move the data supports;
- ``-1`` otherwise; the episode ends.

A step that is a failure in the data (a crash, a loss: by the one definition
of :func:`~factored_reco.data.failures.failure_steps`) is absorbing: where the
nearest abstract transition of the data under ``a_t`` (weighted L1 over the
abstract variables, :class:`FailureLookup`) was a failure, the step gets
``-1`` and ends the episode, as a move the data does not support does (the
tabular recovery MDP's sink, value 0 there), so ``pi_O`` never plans through a
hazard (docs/model-format.md, "Failures").

An episode starts from a state of ``D`` whose abstract variables are replaced
by uniform random values within their bounds, and ends after ``max_steps``
steps with ``timeout_reward``.

:class:`RecoverySimulator` steps many states at once (numpy);
:class:`RecoveryEnv` is its gymnasium view (one episode), and
:func:`make_recovery_vec_env` its stable-baselines3 ``VecEnv`` view (many
episodes, no Python loop over them) on which PPO is trained. Observations of
both views are the states scaled to ``[-1, 1]`` by the model's bounds.

Examples
--------
>>> from factored_reco.data.collection import collect_navigation
>>> from factored_reco.experts import NavigationExpert
>>> from factored_reco.continuous.distances import WeightedL1
>>> from factored_reco.continuous.transition import AbstractTransition
>>> data = collect_navigation(NavigationExpert(), n_trajectories=10, seed=0)
>>> sim = RecoverySimulator.from_data(data, "xyv", AbstractTransition("xyv", epochs=200).fit(data),
...                                   zeta_d=10.0, zeta_mu=6.0)
>>> s = sim.sample_starts(5, seed=0)
>>> bool(np.all(s[:, 4:] == data.states[:, 4:][np.argmin(np.abs(data.states[:, 4:][None] - s[:, None, 4:]).sum(2), 1)]))
True
>>> nxt, r, done = sim.step(data.states[:3], data.actions[:3])   # from the data: straight back to it
>>> r.tolist(), done.tolist()
([1.0, 1.0, 1.0], [True, True, True])
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from factored_reco._validation import as_rng
from factored_reco.continuous._mlp import scale_to_unit
from factored_reco.continuous.distances import make_measure, scaled_weights
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError

__all__ = ["RecoverySimulator", "RecoveryEnv", "make_recovery_vec_env", "FailureLookup"]


class FailureLookup:
    """Whether a step ``(s_bar, a)`` is a failure: the failure flag of its nearest data transition.

    One weighted-L1 nearest-neighbour index per action over the abstract
    states of the data's transitions (those taken with that action); an
    action whose data holds no failure never fails (no index is queried).

    Parameters
    ----------
    weights : array_like
        One weight per abstract column (those of the action measure).

    Examples
    --------
    >>> look = FailureLookup([1.0]).fit(np.array([[0.0], [5.0], [9.0]]), np.array([0, 0, 1]),
    ...                                 np.array([False, True, True]), n_actions=2)
    >>> look.fails(np.array([[1.0], [4.0], [1.0]]), np.array([0, 0, 1])).tolist()
    [False, True, True]
    """

    def __init__(self, weights):
        self.weights = np.asarray(weights, dtype=np.float64)

    def fit(self, points, actions, failed, n_actions: int) -> FailureLookup:
        """Index the abstract states ``points`` (``(n, d)``) by action, with their failure flags."""
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64)
        acts = np.asarray(actions, dtype=np.int64)
        failed = np.asarray(failed, dtype=bool)
        self.parts_ = []
        for a in range(int(n_actions)):
            sel = acts == a
            if not failed[sel].any():
                self.parts_.append(None)  # never a failure under a
                continue
            self.parts_.append((cKDTree(pts[sel] * self.weights), failed[sel]))
        return self

    @property
    def any(self) -> bool:
        """Whether some action has a failure in the data."""
        return any(p is not None for p in self.parts_)

    def fails(self, abstract_states, actions) -> np.ndarray:
        """Per step: is the nearest data transition under its action a failure?"""
        pts = np.asarray(abstract_states, dtype=np.float64)
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (len(pts),))
        out = np.zeros(len(pts), dtype=bool)
        for a, part in enumerate(self.parts_):
            if part is None:
                continue
            sel = np.flatnonzero(acts == a)
            if len(sel):
                tree, flags = part
                _, idx = tree.query(pts[sel] * self.weights, k=1, p=1)
                out[sel] = flags[np.asarray(idx, dtype=np.int64)]
        return out


class RecoverySimulator:
    """Vectorized recovery MDP of Definition 6.

    Parameters
    ----------
    start_states : ndarray (n, k)
        States of ``D`` that episodes start from (abstract variables resampled).
    columns : array_like of int
        Positions of the abstraction's variables in the state vector.
    lows, highs : ndarray (k,)
        Bounds of all variables.
    transition : object
        ``transition.predict(abstract_states, actions) -> abstract next states``.
    data_measure : distance measure
        ``near(states)``: the ``d(s, D) < zeta_D`` test on ground states.
    action_measure : distance measure
        ``near(abstract_states, actions)``: the ``d_a < zeta_mu`` test.
    n_actions : int
    max_steps : int
        Episode step limit.
    timeout_reward : float
        Reward of the step that reaches the limit (the "large penalty").
    failure_lookup : FailureLookup, optional
        ``fails(abstract_states, actions)``: the steps that are failures in the
        data (absorbing: reward ``-1``, the episode ends); None: no step fails.
    """

    def __init__(
        self,
        start_states,
        columns,
        lows,
        highs,
        transition,
        data_measure,
        action_measure,
        n_actions: int,
        max_steps: int = 50,
        timeout_reward: float = -1.0,
        failure_lookup: FailureLookup | None = None,
    ):
        self.failure_lookup = (
            failure_lookup if failure_lookup is not None and failure_lookup.any else None
        )
        self.start_states = np.asarray(start_states, dtype=np.float64)
        if len(self.start_states) == 0:
            raise ConfigError(
                "RecoverySimulator: needs at least one start state (an empty data set?)"
            )
        self.columns = np.asarray(columns, dtype=np.int64)
        self.lows = np.asarray(lows, dtype=np.float64)
        self.highs = np.asarray(highs, dtype=np.float64)
        self.transition = transition
        self.data_measure = data_measure
        self.action_measure = action_measure
        self.n_actions = int(n_actions)
        if int(max_steps) < 1:
            raise ConfigError(f"RecoverySimulator: max_steps must be >= 1; got {max_steps}")
        self.max_steps = int(max_steps)
        self.timeout_reward = float(timeout_reward)

    @classmethod
    def from_data(
        cls,
        data: Dataset,
        abstraction,
        transition,
        *,
        distance: str = "l1",
        zeta_d: float = 10.0,
        zeta_mu: float = 6.0,
        quantile_d: float = 0.02,
        quantile_mu: float = 0.02,
        scale: str = "raw",
        max_steps: int = 50,
        timeout_reward: float = -1.0,
        seed: int = 0,
        data_measure=None,
        action_measure=None,
        failure_lookup: FailureLookup | None = None,
    ) -> RecoverySimulator:
        """Build the simulator of a data set: fit both distance measures on ``D`` and ``D_bar``.

        ``distance`` is ``"l1"`` (thresholds ``zeta_d``, ``zeta_mu``),
        ``"density"`` or ``"ensemble"`` (thresholds at the quantiles
        ``quantile_d``, ``quantile_mu``); ``scale`` says how the model's
        weights apply (:func:`~factored_reco.continuous.distances.scaled_weights`).
        Measures already fit (``data_measure``, ``action_measure``) are used as
        they are. The failures of ``data``
        (:func:`~factored_reco.data.failures.failure_steps`) make a
        :class:`FailureLookup` with the action measure's weights, unless
        ``failure_lookup`` is given.
        """

        model = data.model
        names = model.abstraction(abstraction)
        cols = np.array([model.variable_index(v) for v in names], dtype=np.int64)
        w = scaled_weights(model.weights, model.lows, model.highs, scale)
        if data_measure is None:
            data_measure = make_measure(
                distance, w, threshold=zeta_d, quantile=quantile_d, seed=seed
            ).fit_dataset(data)
        if action_measure is None:
            action_measure = make_measure(
                distance, w[cols], threshold=zeta_mu, quantile=quantile_mu, seed=seed
            ).fit_dataset(data, cols, per_action=True)
        if failure_lookup is None:
            from factored_reco.data.failures import failure_steps

            failed = failure_steps(data)
            if failed.any():
                weights = getattr(action_measure, "weights", None)
                weights = w[cols] if weights is None else weights
                failure_lookup = FailureLookup(weights).fit(
                    data.states[:, cols], data.actions, failed, model.n_actions
                )
        return cls(
            data.states,
            cols,
            model.lows,
            model.highs,
            transition,
            data_measure,
            action_measure,
            model.n_actions,
            max_steps=max_steps,
            timeout_reward=timeout_reward,
            failure_lookup=failure_lookup,
        )

    @property
    def n_variables(self) -> int:
        return self.start_states.shape[1]

    def sample_starts(self, n: int, seed=None) -> np.ndarray:
        """``n`` start states: data states with uniform abstract variables."""
        rng = as_rng(seed)
        s = self.start_states[rng.integers(len(self.start_states), size=n)].copy()
        lo, hi = self.lows[self.columns], self.highs[self.columns]
        s[:, self.columns] = lo + rng.random((n, len(self.columns))) * (hi - lo)
        return s

    def step(self, states, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One step of many states (the step limit is the caller's).

        Returns
        -------
        next_states : ndarray (n, k)
        rewards : ndarray (n,)
            ``1``, ``0`` or ``-1`` as in Definition 6; ``-1`` for a failure.
        done : ndarray of bool (n,)
            The episode ended (reward ``1`` or ``-1``).
        """
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        a = np.broadcast_to(np.asarray(actions, dtype=np.int64), (len(s),))
        abstract = s[:, self.columns]
        nxt = s.copy()
        nxt[:, self.columns] = self.transition.predict(abstract, a)
        back = self.data_measure.near(nxt)
        supported = self.action_measure.near(abstract, a)
        rewards = np.where(back, 1.0, np.where(supported, 0.0, -1.0))
        if self.failure_lookup is not None:  # a failure of the data is absorbing
            rewards[self.failure_lookup.fails(abstract, a)] = -1.0
        return nxt, rewards, rewards != 0.0

    def observe(self, states) -> np.ndarray:
        """States as observations: scaled to ``[-1, 1]`` by the bounds (float32)."""
        return scale_to_unit(states, self.lows, self.highs).astype(np.float32)

    @property
    def observation_space(self) -> gym.spaces.Box:
        k = self.n_variables
        return gym.spaces.Box(-1.0, 1.0, shape=(k,), dtype=np.float32)

    @property
    def action_space(self) -> gym.spaces.Discrete:
        return gym.spaces.Discrete(self.n_actions)


class RecoveryEnv(gym.Env):
    """The recovery simulator as a gymnasium environment (one episode at a time).

    Observations are scaled states (see :meth:`RecoverySimulator.observe`);
    ``info["state"]`` holds the unscaled state. ``reset(options={"state": s})``
    starts from a given ground state.
    """

    metadata = {"render_modes": []}

    def __init__(self, simulator: RecoverySimulator, render_mode=None):
        self.simulator = simulator
        self.observation_space = simulator.observation_space
        self.action_space = simulator.action_space
        self.render_mode = render_mode
        self._state = None
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            self._state = np.asarray(options["state"], dtype=np.float64).reshape(
                self.simulator.n_variables
            )
        else:
            self._state = self.simulator.sample_starts(1, self.np_random)[0]
        self._t = 0
        return self.simulator.observe(self._state[None])[0], {"state": self._state.copy()}

    def step(self, action):
        if self._state is None:
            raise ConfigError("RecoveryEnv: call reset() before step()")
        nxt, r, done = self.simulator.step(self._state[None], [int(action)])
        self._t += 1
        self._state = nxt[0]
        reward, terminated = float(r[0]), bool(done[0])
        truncated = False
        if not terminated and self._t >= self.simulator.max_steps:
            reward, terminated = self.simulator.timeout_reward, True
        return (
            self.simulator.observe(nxt)[0],
            reward,
            terminated,
            truncated,
            {"state": self._state.copy()},
        )


def make_recovery_vec_env(simulator: RecoverySimulator, n_envs: int = 8, seed: int = 0):
    """The simulator as a stable-baselines3 ``VecEnv`` of ``n_envs`` parallel episodes.

    All episodes step in one vectorized call; finished episodes restart at
    once (``infos[i]["terminal_observation"]`` holds the last observation, as
    SB3 expects). Reaching the step limit is a termination with
    ``timeout_reward``, not a truncation: the penalty is the point.
    """
    from factored_reco.continuous._mlp import require

    VecEnv = require("stable_baselines3.common.vec_env.base_vec_env").VecEnv

    class _RecoveryVecEnv(VecEnv):
        def __init__(self):
            self.simulator = simulator
            self.render_mode = None
            self._rng = as_rng(seed)
            super().__init__(int(n_envs), simulator.observation_space, simulator.action_space)
            self._states = simulator.sample_starts(self.num_envs, self._rng)
            self._t = np.zeros(self.num_envs, dtype=np.int64)
            self._actions = None

        def reset(self):
            if self._seeds[0] is not None:
                self._rng = as_rng(int(self._seeds[0]))
                self._reset_seeds()
            self._states = self.simulator.sample_starts(self.num_envs, self._rng)
            self._t[:] = 0
            return self.simulator.observe(self._states)

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

        def step_wait(self):
            sim = self.simulator
            nxt, r, done = sim.step(self._states, self._actions)
            self._t += 1
            timeout = ~done & (self._t >= sim.max_steps)
            r = np.where(timeout, sim.timeout_reward, r)
            done = done | timeout
            obs = sim.observe(nxt)
            infos = [{} for _ in range(self.num_envs)]
            idx = np.flatnonzero(done)
            for i in idx.tolist():  # one dict per finished episode, as SB3's API requires
                infos[i]["terminal_observation"] = obs[i].copy()
            if len(idx):
                nxt[idx] = sim.sample_starts(len(idx), self._rng)
                self._t[idx] = 0
                obs[idx] = sim.observe(nxt[idx])
            self._states = nxt
            return obs, r.astype(np.float32), done, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            return [
                getattr(self, method_name)(*method_args, **method_kwargs)
                for _ in self._get_indices(indices)
            ]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(list(self._get_indices(indices)))

    return _RecoveryVecEnv()
