"""The recovery policy ``pi_O``: stable-baselines3 PPO trained on the recovery simulator.

:class:`PPORecovery` trains PPO (torch on one thread) on
:func:`~factored_reco.continuous.simulator.make_recovery_vec_env` and answers
the policy protocol on ground states: ``act_batch`` (the greedy action),
``value`` (the critic's estimate) and ``recoverable`` (``value > 0``: the
paper's ``S_P``, states from which the policy expects to reach the data).
It saves the policy's ``state_dict`` as plain arrays in the project's
archive format (see :mod:`factored_reco.continuous._archive`) and rebuilds a
fresh ``ActorCriticPolicy`` from them on load: nothing is unpickled.
"""

from __future__ import annotations

import numpy as np

from factored_reco._validation import FIELDS, Bound
from factored_reco.base import BasePolicy
from factored_reco.continuous._archive import ArchivedPart
from factored_reco.continuous._mlp import require, scale_to_unit
from factored_reco.continuous.simulator import RecoverySimulator, make_recovery_vec_env

__all__ = ["PPORecovery", "check_ppo_params", "PPO_BOUNDS"]


#: The bounds of PPO's numeric hyperparameters (stable-baselines3 names).
PPO_BOUNDS = {
    "total_timesteps": FIELDS["ppo_timesteps"],
    "gamma": FIELDS["gamma"],
    "n_envs": Bound("int", 1, 4096),
    "n_steps": Bound("int", 1, 10**7),
    "batch_size": Bound("int", 1, 10**7),
    "n_epochs": Bound("int", 1, 10**5),
    "learning_rate": Bound("float", 0, None, low_open=True),
    "ent_coef": Bound("float", 0, None),
    "gae_lambda": Bound("float", 0, 1, low_open=True),
    "seed": FIELDS["seed"],
}


def check_ppo_params(params: dict) -> dict:
    """``params`` with every numeric hyperparameter checked by :data:`PPO_BOUNDS` (ParameterError).

    Examples
    --------
    >>> check_ppo_params({"n_envs": 2, "gamma": 0.9})
    {'n_envs': 2, 'gamma': 0.9}
    """
    out = dict(params)
    for name, bound in PPO_BOUNDS.items():
        if name in out and not (name == "seed" and out[name] is None):
            out[name] = bound.check(f"PPORecovery: {name}", out[name])
    return out


class PPORecovery(ArchivedPart, BasePolicy):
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
    policy_ : stable_baselines3.common.policies.ActorCriticPolicy
        The trained actor-critic (the whole ``PPO`` object is kept as
        ``ppo_`` after :meth:`fit`, not after :meth:`load`).
    lows_, highs_ : ndarray
        Bounds used to scale states into observations.
    """

    ARCHIVE_KIND = "ppo_recovery"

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

    def _params(self) -> dict:
        """:meth:`get_params` as JSON values (numbers as ``int``/``float``, ``net_arch`` a list)."""
        out = {}
        for k, v in self.get_params().items():
            if isinstance(v, (tuple, list)):
                out[k] = [int(n) for n in v]
            elif isinstance(v, (bool, np.bool_)):
                out[k] = bool(v)
            elif isinstance(v, (int, np.integer)):
                out[k] = int(v)
            else:
                out[k] = float(v)
        return out

    def fit(self, simulator: RecoverySimulator) -> PPORecovery:
        """Train PPO on the simulator; returns self."""
        torch = require("torch")
        PPO = require("stable_baselines3").PPO

        torch.set_num_threads(1)
        for name, value in check_ppo_params(self.get_params()).items():
            setattr(self, name, value)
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
        self.policy_ = self.ppo_.policy
        self.policy_.set_training_mode(False)
        self.lows_, self.highs_ = simulator.lows, simulator.highs
        self.n_actions_ = int(simulator.n_actions)
        return self

    def _obs(self, states) -> np.ndarray:
        self._check_fitted("policy_")
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        return scale_to_unit(s, self.lows_, self.highs_).astype(np.float32)

    def act_batch(self, states) -> np.ndarray:
        """The policy's most likely action in every state."""
        obs = self._obs(states)
        if len(obs) == 0:
            return np.zeros(0, dtype=np.int64)
        actions, _ = self.policy_.predict(obs, deterministic=True)
        return np.asarray(actions, dtype=np.int64).reshape(len(obs))

    def value(self, states) -> np.ndarray:
        """The critic's value estimate of every state."""
        import torch

        torch.set_num_threads(1)
        obs = self._obs(states)
        if len(obs) == 0:
            return np.zeros(0)
        with torch.no_grad():
            v = self.policy_.predict_values(torch.as_tensor(obs))
        return v.numpy().astype(np.float64).reshape(len(obs))

    def recoverable(self, states) -> np.ndarray:
        """``S_P``: the critic expects to reach the data (``value > 0``)."""
        return self.value(states) > 0.0

    # ----------------------------------------------------------- persistence
    def to_archive(self, prefix: str = "") -> tuple[dict, dict]:
        """The fitted policy as JSON metadata and plain arrays (its ``state_dict``, float32)."""
        self._check_fitted("policy_")
        state = self.policy_.state_dict()
        keys = list(state)
        meta = {
            "kind": "PPORecovery",
            "params": self._params(),
            "n_variables": len(self.lows_),
            "n_actions": self.n_actions_,
            "state_dict": keys,
        }
        arrays = {f"{prefix}lows": np.asarray(self.lows_, dtype=np.float64)}
        arrays[f"{prefix}highs"] = np.asarray(self.highs_, dtype=np.float64)
        for i, k in enumerate(keys):
            arrays[f"{prefix}policy{i}"] = state[k].detach().cpu().numpy()
        return meta, arrays

    @classmethod
    def from_archive(cls, reader, meta, prefix: str = "", where: str = "recovery") -> PPORecovery:
        """Rebuild the policy of :meth:`to_archive`: a fresh ``ActorCriticPolicy``, then its state."""
        torch = require("torch")
        from gymnasium import spaces

        ActorCriticPolicy = require("stable_baselines3.common.policies").ActorCriticPolicy

        torch.set_num_threads(1)
        if not isinstance(meta, dict) or meta.get("kind") != "PPORecovery":
            raise reader.fail(f"metadata {where} is not a PPORecovery table")
        params = reader.get("params", dict, meta, where)
        allowed = cls().__dict__
        unknown = sorted(set(params) - set(allowed))
        if unknown:
            raise reader.fail(f"metadata {where}.params has unknown keys {unknown}")
        try:
            obj = cls(**check_ppo_params(params))
            net_arch = [int(n) for n in obj.net_arch]
        except (TypeError, ValueError) as exc:
            raise reader.fail(f"metadata {where}.params: {exc}") from None
        if not net_arch or any(n < 1 or n > 4096 for n in net_arch) or len(net_arch) > 8:
            raise reader.fail(
                f"metadata {where}.params.net_arch is {net_arch}; expected 1..8 layer sizes in 1..4096"
            )
        k = reader.positive_int("n_variables", meta, where)
        n_actions = reader.positive_int("n_actions", meta, where)
        keys = reader.get("state_dict", list, meta, where)
        obj.lows_, obj.highs_ = reader.bounds(prefix, k)
        obj.n_actions_ = n_actions
        policy = ActorCriticPolicy(
            spaces.Box(-1.0, 1.0, shape=(k,), dtype=np.float32),
            spaces.Discrete(n_actions),
            lambda _: 0.0,
            net_arch=net_arch,
        )
        expected = policy.state_dict()
        if list(keys) != list(expected):
            raise reader.fail(
                f"metadata {where}.state_dict names {len(keys)} tensors that do not match the "
                f"policy of net_arch {net_arch} ({len(expected)} tensors)"
            )
        state = {}
        for i, key in enumerate(keys):
            arr = reader.floats(f"{prefix}policy{i}", shape=tuple(expected[key].shape))
            state[key] = torch.as_tensor(arr.astype(np.float32))
        policy.load_state_dict(state, strict=True)
        policy.set_training_mode(False)
        obj.policy_ = policy
        return obj
