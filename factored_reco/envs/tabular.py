"""Tabular dynamics taken from a gymnasium toy-text environment's ``P`` table.

:class:`TabularDynamics` holds ``P`` as dense numpy arrays (outcomes padded to
the largest branching factor), so that many episodes step at once with one
vectorized call, and gives the per-action sparse transition matrices the
solvers take. It also knows where episodes may start
(:meth:`TabularDynamics.start_states`, the rule of ``start="uniform"``) and the
environment's registered episode limit (``max_episode_steps``).

Examples
--------
>>> import gymnasium as gym
>>> dyn = TabularDynamics.from_gymnasium(gym.make("Taxi-v4"))
>>> dyn.n_states, dyn.n_actions, dyn.n_outcomes
(500, 6, 1)
>>> int(dyn.next_states[0, 0, 0]), float(dyn.rewards[0, 0, 0])
(100, -1.0)
>>> dyn.max_episode_steps, int(dyn.start_states().sum())   # Taxi-v4's TimeLimit; passenger != destination
(200, 400)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factored_reco.exceptions import ConfigError, ParameterError

__all__ = ["TabularDynamics", "DEFAULT_MAX_STEPS", "START_RULES"]

#: Episode cap where the environment registers no ``max_episode_steps``.
DEFAULT_MAX_STEPS = 200

#: Start-state rules of ``collect`` and the tabular experiment.
START_RULES = ("reset", "uniform")


@dataclass(frozen=True, eq=False)
class TabularDynamics:
    """``P[s][a] = [(p, s', r, terminated), ...]`` as arrays of shape ``(S, A, K)``.

    Attributes
    ----------
    probs : float64 array (S, A, K)
        Outcome probabilities (padding outcomes have probability 0).
    next_states : int64 array (S, A, K)
    rewards : float64 array (S, A, K)
    terminated : bool array (S, A, K)
    initial : float64 array (S,)
        Start-state distribution of ``reset``.
    max_episode_steps : int or None
        The environment's registered episode limit (gymnasium's ``TimeLimit``,
        ``env.spec.max_episode_steps``); ``None`` when it registers none.
    """

    probs: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    initial: np.ndarray
    max_episode_steps: int | None = None

    @classmethod
    def from_P(cls, P: dict, initial, max_episode_steps: int | None = None) -> TabularDynamics:
        """Build from a gymnasium-style ``P`` dict, a start distribution and an episode limit."""
        S = len(P)
        A = len(P[0])
        K = max(len(P[s][a]) for s in range(S) for a in range(A))
        probs = np.zeros((S, A, K))
        nxt = np.zeros((S, A, K), dtype=np.int64)
        rew = np.zeros((S, A, K))
        term = np.zeros((S, A, K), dtype=bool)
        for s in range(S):
            for a in range(A):
                for k, (p, s2, r, t) in enumerate(P[s][a]):
                    probs[s, a, k], nxt[s, a, k], rew[s, a, k], term[s, a, k] = p, s2, r, t
                # padding repeats the first outcome with probability 0
                for k in range(len(P[s][a]), K):
                    nxt[s, a, k], rew[s, a, k], term[s, a, k] = (
                        nxt[s, a, 0],
                        rew[s, a, 0],
                        term[s, a, 0],
                    )
        limit = None if max_episode_steps is None else int(max_episode_steps)
        return cls(probs, nxt, rew, term, np.asarray(initial, dtype=np.float64), limit)

    @classmethod
    def from_gymnasium(cls, env) -> TabularDynamics:
        """Read ``env.unwrapped.P``, ``initial_state_distrib`` and ``env.spec.max_episode_steps``."""
        u = env.unwrapped
        spec = getattr(env, "spec", None)
        return cls.from_P(
            u.P, u.initial_state_distrib, getattr(spec, "max_episode_steps", None) or None
        )

    @property
    def n_states(self) -> int:
        return self.probs.shape[0]

    @property
    def n_actions(self) -> int:
        return self.probs.shape[1]

    @property
    def n_outcomes(self) -> int:
        return self.probs.shape[2]

    @property
    def deterministic(self) -> bool:
        return bool(np.all(self.probs.max(axis=2) == 1.0))

    def expected_rewards(self) -> np.ndarray:
        """``R[s, a] = sum_k p_k r_k``, shape (S, A)."""
        return (self.probs * self.rewards).sum(axis=2)

    def transition_matrices(self, absorbing_terminal: bool = True) -> list:
        """One sparse ``(S, S)`` matrix per action.

        With ``absorbing_terminal``, outcomes that end the episode lead out of
        the MDP (their probability mass is dropped, so their value is 0).
        """
        import scipy.sparse as sp

        S, A, K = self.probs.shape
        mats = []
        for a in range(A):
            p = self.probs[:, a, :].copy()
            if absorbing_terminal:
                p[self.terminated[:, a, :]] = 0.0
            rows = np.repeat(np.arange(S), K)
            m = sp.csr_matrix((p.ravel(), (rows, self.next_states[:, a, :].ravel())), shape=(S, S))
            m.eliminate_zeros()
            mats.append(m)
        return mats

    def sample_outcomes(self, states, actions, rng: np.random.Generator) -> np.ndarray:
        """Index ``k`` of the sampled outcome for each (state, action) pair."""
        states = np.asarray(states)
        actions = np.asarray(actions)
        if self.n_outcomes == 1:
            return np.zeros(states.shape, dtype=np.int64)
        cum = np.cumsum(self.probs[states, actions], axis=-1)
        u = rng.random(states.shape)[..., None]
        return np.minimum((u >= cum).sum(axis=-1), self.n_outcomes - 1)

    def step(self, states, actions, rng: np.random.Generator | None = None):
        """Step many episodes at once.

        Returns ``(next_states, rewards, terminated)`` arrays of the states' shape.
        ``rng`` is needed only for stochastic dynamics.
        """
        states = np.asarray(states, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        if self.n_outcomes == 1:
            k = np.zeros(states.shape, dtype=np.int64)
        else:
            if rng is None:
                raise ParameterError("stochastic dynamics need an rng to step (rng=...)")
            k = self.sample_outcomes(states, actions, rng)
        return (
            self.next_states[states, actions, k],
            self.rewards[states, actions, k],
            self.terminated[states, actions, k],
        )

    def sample_initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` start states drawn from the reset distribution."""
        return rng.choice(self.n_states, size=n, p=self.initial)

    def episode_limit(self, max_steps: int | None = None) -> int:
        """The episode cap: ``max_steps`` when given, else the registered limit, else 200.

        Examples
        --------
        >>> import gymnasium as gym
        >>> TabularDynamics.from_gymnasium(gym.make("FrozenLake-v1")).episode_limit()
        100
        >>> TabularDynamics.from_gymnasium(gym.make("CliffWalking-v1")).episode_limit()
        200
        """
        if max_steps is not None:
            return int(max_steps)
        return self.max_episode_steps or DEFAULT_MAX_STEPS

    def absorbing_states(self) -> np.ndarray:
        """States where every outcome of every action ends the episode and stays put (bool, (S,)).

        gymnasium's toy-text tasks write their end states this way (FrozenLake's
        holes and goal: ``P[s][a] == [(1.0, s, 0, True)]``).
        """
        S = self.n_states
        stays = self.next_states == np.arange(S)[:, None, None]
        dead = (self.probs == 0.0) | (self.terminated & stays)
        return dead.all(axis=(1, 2))

    def start_states(self) -> np.ndarray:
        """The states an episode can be in: where ``start="uniform"`` draws from (bool, (S,)).

        A state qualifies when it can occur *during* an episode that began with
        the environment's own reset: it is in the support of the reset
        distribution, or reachable from it by transitions of positive
        probability that do not end the episode (under any actions). States
        that are only ever entered by a terminating transition (FrozenLake's
        holes and goal, CliffWalking's goal, taxi's states with the passenger
        delivered), that are never entered at all (CliffWalking's cliff), or
        whose every action is an absorbing end (:meth:`absorbing_states`) are
        left out.

        Examples
        --------
        >>> import gymnasium as gym
        >>> lake = TabularDynamics.from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False))
        >>> np.flatnonzero(~lake.start_states()).tolist()   # the four holes and the goal
        [5, 7, 11, 12, 15]
        """
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import breadth_first_order

        S, A, K = self.probs.shape
        live = (self.probs > 0.0) & ~self.terminated
        src = np.broadcast_to(np.arange(S)[:, None, None], live.shape)[live]
        dst = self.next_states[live]
        # one extra node (index S) points to the reset support: one BFS reaches everything
        roots = np.flatnonzero(self.initial > 0.0)
        rows = np.concatenate([src, np.full(len(roots), S)])
        cols = np.concatenate([dst, roots])
        graph = csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(S + 1, S + 1))
        order = breadth_first_order(graph, S, directed=True, return_predecessors=False)
        reach = np.zeros(S + 1, dtype=bool)
        reach[order] = True
        return reach[:S] & ~self.absorbing_states()

    def sample_starts(self, n: int, rng: np.random.Generator, start: str = "reset") -> np.ndarray:
        """``n`` start state ids: ``"reset"`` the reset distribution, ``"uniform"`` :meth:`start_states`.

        Raises
        ------
        ConfigError
            An unknown rule, or no state qualifies for ``"uniform"``.
        """
        if start == "reset":
            return self.sample_initial(n, rng)
        if start != "uniform":
            raise ConfigError(f"start must be 'reset' or 'uniform'; got {start!r}")
        pool = np.flatnonzero(self.start_states())
        if len(pool) == 0:
            raise ConfigError(
                "start='uniform' has no state to draw from: every state is an episode end "
                "or unreachable from the reset distribution; use start='reset'"
            )
        return pool[rng.integers(0, len(pool), size=n)]
