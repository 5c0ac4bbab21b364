"""Tabular dynamics taken from a gymnasium toy-text environment's ``P`` table.

:class:`TabularDynamics` holds ``P`` as dense numpy arrays (outcomes padded to
the largest branching factor), so that many episodes step at once with one
vectorized call, and gives the per-action sparse transition matrices the
solvers take.

Examples
--------
>>> import gymnasium as gym
>>> dyn = TabularDynamics.from_gymnasium(gym.make("Taxi-v4"))
>>> dyn.n_states, dyn.n_actions, dyn.n_outcomes
(500, 6, 1)
>>> int(dyn.next_states[0, 0, 0]), float(dyn.rewards[0, 0, 0])
(100, -1.0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TabularDynamics"]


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
    """

    probs: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    initial: np.ndarray

    @classmethod
    def from_P(cls, P: dict, initial) -> TabularDynamics:
        """Build from a gymnasium-style ``P`` dict and a start distribution."""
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
        return cls(probs, nxt, rew, term, np.asarray(initial, dtype=np.float64))

    @classmethod
    def from_gymnasium(cls, env) -> TabularDynamics:
        """Read ``env.unwrapped.P`` and ``initial_state_distrib`` of a toy-text environment."""
        u = env.unwrapped
        return cls.from_P(u.P, u.initial_state_distrib)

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
                raise ValueError("stochastic dynamics need an rng to step")
            k = self.sample_outcomes(states, actions, rng)
        return (
            self.next_states[states, actions, k],
            self.rewards[states, actions, k],
            self.terminated[states, actions, k],
        )

    def sample_initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` start states drawn from the reset distribution."""
        return rng.choice(self.n_states, size=n, p=self.initial)
