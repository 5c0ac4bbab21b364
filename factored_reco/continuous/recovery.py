"""The recovery policy ``pi_O``: stable-baselines3 PPO trained on the recovery simulator.

:class:`PPORecovery` trains PPO (torch on one thread) on
:func:`~factored_reco.continuous.simulator.make_recovery_vec_env` and answers
the policy protocol on ground states: ``act_batch`` (the greedy action),
``value`` (the critic's estimate) and ``recoverable`` (``value > 0``: the
paper's ``S_P``, states from which the policy expects to reach the data).
It saves in SB3's own zip format.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from factored_reco.continuous._mlp import require, scale_to_unit
from factored_reco.continuous.simulator import RecoverySimulator, make_recovery_vec_env
from factored_reco.exceptions import ConfigError, PersistenceError
from factored_reco.policies import BasePolicy

__all__ = ["PPORecovery"]


class PPORecovery(BasePolicy):
    """PPO on the recovery simulator (the paper's ``pi_O``; 3e4 steps by default).

    Parameters
    ----------
    total_timesteps : int
        Simulator steps of training (paper: 3e4).
    gamma : float
        Discount (paper: 0.99).
    n_envs : int
        Parallel simulator episodes.
    n_steps, batch_size, n_epochs, learning_rate, ent_coef, gae_lambda
        PPO hyperparameters (stable-baselines3 names).
    net_arch : tuple of int
        Hidden layers of the actor and the critic.
    seed : int
        Seeds PPO (torch) and the simulator.

    Attributes
    ----------
    ppo_ : stable_baselines3.PPO
    lows_, highs_ : ndarray
        Bounds used to scale states into observations.
    """

    def __init__(
        self,
        total_timesteps: int = 30_000,
        gamma: float = 0.99,
        n_envs: int = 8,
        n_steps: int = 128,
        batch_size: int = 256,
        n_epochs: int = 10,
        learning_rate: float = 1e-3,
        ent_coef: float = 0.01,
        gae_lambda: float = 0.95,
        net_arch: tuple = (64, 64),
        seed: int = 0,
    ):
        self.total_timesteps = total_timesteps
        self.gamma = gamma
        self.n_envs = n_envs
        self.n_steps = n_steps
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.learning_rate = learning_rate
        self.ent_coef = ent_coef
        self.gae_lambda = gae_lambda
        self.net_arch = net_arch
        self.seed = seed

    def fit(self, simulator: RecoverySimulator) -> PPORecovery:
        """Train PPO on the simulator; returns self."""
        torch = require("torch")
        PPO = require("stable_baselines3").PPO

        torch.set_num_threads(1)
        if int(self.total_timesteps) < 1:
            raise ConfigError(
                f"PPORecovery: total_timesteps must be >= 1; got {self.total_timesteps}"
            )
        venv = make_recovery_vec_env(simulator, n_envs=self.n_envs, seed=self.seed)
        self.ppo_ = PPO(
            "MlpPolicy",
            venv,
            gamma=self.gamma,
            n_steps=self.n_steps,
            batch_size=self.batch_size,
            n_epochs=self.n_epochs,
            learning_rate=self.learning_rate,
            ent_coef=self.ent_coef,
            gae_lambda=self.gae_lambda,
            policy_kwargs={"net_arch": list(self.net_arch)},
            seed=int(self.seed),
            device="cpu",
            verbose=0,
        )
        self.ppo_.learn(total_timesteps=int(self.total_timesteps), progress_bar=False)
        self.lows_, self.highs_ = simulator.lows, simulator.highs
        return self

    def _obs(self, states) -> np.ndarray:
        self._check_fitted("ppo_")
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        return scale_to_unit(s, self.lows_, self.highs_).astype(np.float32)

    def act_batch(self, states) -> np.ndarray:
        """The policy's most likely action in every state."""
        obs = self._obs(states)
        if len(obs) == 0:
            return np.zeros(0, dtype=np.int64)
        actions, _ = self.ppo_.predict(obs, deterministic=True)
        return np.asarray(actions, dtype=np.int64).reshape(len(obs))

    def value(self, states) -> np.ndarray:
        """The critic's value estimate of every state."""
        import torch

        torch.set_num_threads(1)
        obs = self._obs(states)
        if len(obs) == 0:
            return np.zeros(0)
        with torch.no_grad():
            v = self.ppo_.policy.predict_values(torch.as_tensor(obs))
        return v.numpy().astype(np.float64).reshape(len(obs))

    def recoverable(self, states) -> np.ndarray:
        """``S_P``: the critic expects to reach the data (``value > 0``)."""
        return self.value(states) > 0.0

    # ----------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write the PPO model in stable-baselines3's zip format (bounds included)."""
        from factored_reco._io import atomic_write

        self._check_fitted("ppo_")
        path = Path(path)
        self.ppo_.lows_, self.ppo_.highs_ = self.lows_.tolist(), self.highs_.tolist()
        atomic_write(path, lambda tmp: self.ppo_.save(tmp), suffix=".zip")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, **params) -> PPORecovery:
        """Read a model written by :meth:`save` (hyperparameters from ``params``)."""
        PPO = require("stable_baselines3").PPO
        path = Path(path)
        if not path.is_file():
            raise PersistenceError(f"{path}: no such file")
        try:
            ppo = PPO.load(path, device="cpu")
        except Exception as exc:  # SB3 raises many kinds on a bad zip
            raise PersistenceError(f"{path}: not a stable-baselines3 PPO zip ({exc})") from None
        obj = cls(**params)
        obj.ppo_ = ppo
        obj.lows_ = np.asarray(ppo.lows_, dtype=np.float64)
        obj.highs_ = np.asarray(ppo.highs_, dtype=np.float64)
        return obj
