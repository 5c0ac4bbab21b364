"""Continuous RECO (Definition 7): imitation near the data, PPO recovery where it expects to get back.

:class:`ContinuousReco` fits, on one data set ``D`` and one abstraction
``mu``: the imitation classifier ``pi_D``, the out-of-distribution measures
``d`` (on ``D``) and ``d_a`` (on ``D_bar``, per action), the abstract
transition model ``phi_T``, the recovery simulator, and PPO on it. Then

- ``d(s, D) < zeta_D``: act with ``pi_D`` (source ``IMITATION``);
- else, if ``s`` is in ``S_P`` (PPO's critic is positive): act with ``pi_O``
  (source ``RECOVERY``);
- else: act with ``pi_D`` anyway (source ``FALLBACK``).

:class:`ContinuousImitationAgent` is the paper's Imitation baseline: ``pi_D``
everywhere. Both answer ``act``/``act_batch``/``decide_batch``, and save to a
folder (``.npz`` networks, SB3 zip, JSON metadata; no pickle of our own).

Examples
--------
>>> from factored_reco.envs.navigation import NavigationExpert, collect_navigation
>>> data = collect_navigation(NavigationExpert(), n_trajectories=10, seed=0)
>>> agent = ContinuousReco("navigation", ppo_timesteps=2048, imitation_epochs=100,
...                        transition_epochs=100, seed=0).fit(data)
>>> actions, sources = agent.decide_batch(data.states[:4])
>>> sources.tolist()                        # states of D: the imitation policy
[0, 0, 0, 0]
>>> agent.explain(data.states[0])
'imitation (d(s, D) = 0 < zeta_D = 10)'
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from factored_reco.continuous.distances import MEASURES
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery
from factored_reco.continuous.simulator import RecoverySimulator
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.dataset import Dataset
from factored_reco.exceptions import ConfigError, PersistenceError
from factored_reco.model import FactoredModel, load_model
from factored_reco.policies import BasePolicy

__all__ = ["ContinuousReco", "ContinuousImitationAgent", "IMITATION", "RECOVERY", "FALLBACK"]

#: Decision sources of :meth:`ContinuousReco.decide_batch`.
IMITATION, RECOVERY, FALLBACK = 0, 1, 2

_FORMAT_VERSION = 1


class ContinuousImitationAgent(BasePolicy):
    """The Imitation baseline: the classifier ``pi_D`` in every state.

    Parameters
    ----------
    hidden, epochs, lr, seed
        Passed to :class:`~factored_reco.continuous.imitation.ContinuousImitation`.
    """

    def __init__(self, hidden: int = 100, epochs: int = 1000, lr: float = 1e-2, seed: int = 0):
        self.hidden = hidden
        self.epochs = epochs
        self.lr = lr
        self.seed = seed

    def fit(self, data: Dataset) -> ContinuousImitationAgent:
        self.imitation_ = ContinuousImitation(
            self.hidden, self.epochs, self.lr, seed=self.seed
        ).fit(data)
        return self

    def decide_batch(self, states):
        self._check_fitted("imitation_")
        a = self.imitation_.act_batch(states)
        return a, np.full(len(a), IMITATION, dtype=np.int64)

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]


class ContinuousReco(BasePolicy):
    """Continuous RECO with one abstraction (Definitions 6 and 7).

    Parameters
    ----------
    model : FactoredModel or str
        A model with continuous variables (bounds and weights are used).
    abstraction : str or list of str, optional
        Declared name or variables; default: the model's only declared abstraction.
    distance : {"l1", "density"}
        Out-of-distribution measure: weighted L1 with thresholds ``zeta_d``,
        ``zeta_mu`` (the paper), or a pomegranate mixture density with
        thresholds at the quantiles ``quantile_d``, ``quantile_mu`` of the data's scores.
    zeta_d, zeta_mu : float
        Paper: 10 and 6.
    quantile_d, quantile_mu : float
        The density measure's thresholds.
    gamma : float
        Discount of the recovery MDP (paper: 0.99).
    ppo_timesteps : int
        PPO training steps on the simulator (paper: 3e4).
    sim_max_steps : int
        Step limit of a simulator episode.
    timeout_reward : float
        Reward at the simulator's step limit.
    hidden : int
        Hidden units of the imitation and transition networks (paper: 100).
    imitation_epochs, transition_epochs : int
        Full-batch Adam steps of the two networks.
    ppo_kwargs : dict, optional
        More :class:`~factored_reco.continuous.recovery.PPORecovery` parameters.
    seed : int
        Seeds every learner.

    Attributes
    ----------
    imitation_ : ContinuousImitation
    transition_ : AbstractTransition
    simulator_ : RecoverySimulator
    recovery_ : PPORecovery
    data_measure_, action_measure_ : distance measures

    References
    ----------
    Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from
    Expert Demonstrations." ICAPS 2021, Definitions 6 and 7.
    """

    def __init__(
        self,
        model: FactoredModel | str,
        abstraction=None,
        distance: str = "l1",
        zeta_d: float = 10.0,
        zeta_mu: float = 6.0,
        quantile_d: float = 0.02,
        quantile_mu: float = 0.02,
        gamma: float = 0.99,
        ppo_timesteps: int = 30_000,
        sim_max_steps: int = 50,
        timeout_reward: float = -1.0,
        hidden: int = 100,
        imitation_epochs: int = 1000,
        transition_epochs: int = 1000,
        ppo_kwargs: dict | None = None,
        seed: int = 0,
    ):
        self.model = load_model(model)
        if abstraction is None:
            if len(self.model.abstractions) != 1:
                raise ConfigError(
                    f"{self.model.source}: ContinuousReco needs one abstraction; the model declares "
                    f"{len(self.model.abstractions)} ({', '.join(self.model.abstractions) or 'none'}); pass abstraction="
                )
            abstraction = next(iter(self.model.abstractions))
        self.abstraction = abstraction
        if distance not in MEASURES:
            raise ConfigError(
                f"ContinuousReco: unknown distance {distance!r} (allowed: {', '.join(MEASURES)})"
            )
        self.distance = distance
        self.zeta_d = zeta_d
        self.zeta_mu = zeta_mu
        self.quantile_d = quantile_d
        self.quantile_mu = quantile_mu
        self.gamma = gamma
        self.ppo_timesteps = ppo_timesteps
        self.sim_max_steps = sim_max_steps
        self.timeout_reward = timeout_reward
        self.hidden = hidden
        self.imitation_epochs = imitation_epochs
        self.transition_epochs = transition_epochs
        self.ppo_kwargs = dict(ppo_kwargs or {})
        self.seed = seed
        self.variables = self.model.abstraction(abstraction)

    def _params(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "distance",
                "zeta_d",
                "zeta_mu",
                "quantile_d",
                "quantile_mu",
                "gamma",
                "ppo_timesteps",
                "sim_max_steps",
                "timeout_reward",
                "hidden",
                "imitation_epochs",
                "transition_epochs",
                "ppo_kwargs",
                "seed",
            )
        }

    def _ppo(self) -> PPORecovery:
        return PPORecovery(
            total_timesteps=self.ppo_timesteps, gamma=self.gamma, seed=self.seed, **self.ppo_kwargs
        )

    def fit(
        self,
        data: Dataset,
        *,
        imitation: ContinuousImitation | None = None,
        transition: AbstractTransition | None = None,
    ) -> ContinuousReco:
        """Fit ``pi_D``, the measures, ``phi_T``, the simulator and PPO on ``data``; returns self.

        ``imitation`` and ``transition``, when given, are used as they are
        (already fit on ``data``), so that agents that differ only in their
        distance measure share them.
        """
        if data.model.content_hash != self.model.content_hash:
            raise ConfigError(
                f"{data.source}: the data belongs to model {data.model.name!r}, not {self.model.name!r}"
            )
        self.data_states_ = np.array(data.states)
        self.data_actions_ = np.array(data.actions)
        if imitation is None:
            imitation = ContinuousImitation(self.hidden, self.imitation_epochs, seed=self.seed).fit(
                data
            )
        if transition is None:
            transition = AbstractTransition(
                self.variables, self.hidden, self.transition_epochs, seed=self.seed
            ).fit(data)
        self.imitation_ = imitation
        self.transition_ = transition
        self._build_simulator(data)
        self.recovery_ = self._ppo().fit(self.simulator_)
        return self

    def _build_simulator(self, data: Dataset) -> None:
        """The recovery simulator of Definition 6 on ``data``, and its two distance measures."""
        self.simulator_ = RecoverySimulator.from_data(
            data,
            self.variables,
            self.transition_,
            distance=self.distance,
            zeta_d=self.zeta_d,
            zeta_mu=self.zeta_mu,
            quantile_d=self.quantile_d,
            quantile_mu=self.quantile_mu,
            max_steps=self.sim_max_steps,
            timeout_reward=self.timeout_reward,
            seed=self.seed,
        )
        self.data_measure_ = self.simulator_.data_measure
        self.action_measure_ = self.simulator_.action_measure

    # ----------------------------------------------------------------- acting
    def decide_batch(self, states) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their sources (``IMITATION``, ``RECOVERY``, ``FALLBACK``) for ``(n, k)`` states."""
        self._check_fitted("recovery_")
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        actions = self.imitation_.act_batch(s)
        sources = np.full(len(s), IMITATION, dtype=np.int64)
        far = np.flatnonzero(~self.data_measure_.near(s))
        if len(far):
            ok = self.recovery_.recoverable(s[far])
            rec = far[ok]
            if len(rec):
                actions[rec] = self.recovery_.act_batch(s[rec])
            sources[rec] = RECOVERY
            sources[far[~ok]] = FALLBACK
        return actions, sources

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]

    def explain(self, state) -> str:
        """Why the agent acts as it does in ``state``, in words."""
        s = np.asarray(state, dtype=np.float64)[None, :]
        _, src = self.decide_batch(s)
        score = float(self.data_measure_.score(s)[0])
        thr = float(self.data_measure_.thresholds(None, 1)[0])
        what = "d(s, D)" if self.distance == "l1" else "-log p(s)"
        zeta = "zeta_D" if self.distance == "l1" else f"the {self.quantile_d} quantile"
        if src[0] == IMITATION:
            return f"imitation ({what} = {score:.3g} < {zeta} = {thr:.3g})"
        v = float(self.recovery_.value(s)[0])
        if src[0] == RECOVERY:
            return f"recovery ({what} = {score:.3g}; recoverable, value {v:.3g} > 0)"
        return f"imitation as fallback ({what} = {score:.3g}; not recoverable, value {v:.3g} <= 0)"

    # ----------------------------------------------------------- persistence
    def save(self, folder: str | os.PathLike) -> Path:
        """Write the fitted agent to a folder: ``agent.json``, ``networks.npz``, ``recovery.zip``.

        The distance measures are refit from ``data.npz`` (the training data,
        saved too) on :meth:`load`, deterministically.
        """
        from factored_reco._io import atomic_write, atomic_write_text

        self._check_fitted("recovery_")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {
            **{f"imitation_{k}": v for k, v in self.imitation_.weights_.items()},
            **self.transition_.to_arrays(),
            "data_states": self.data_states_,
            "data_actions": self.data_actions_,
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        atomic_write(folder / "networks.npz", write)
        self.recovery_.save(folder / "recovery.zip")
        meta = {
            "kind": "ContinuousReco",
            "version": _FORMAT_VERSION,
            "model": self.model.name,
            "model_hash": self.model.content_hash,
            "abstraction": list(self.variables),
            **self._params(),
        }
        atomic_write_text(folder / "agent.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return folder

    @classmethod
    def load(
        cls, folder: str | os.PathLike, model: FactoredModel | str | None = None
    ) -> ContinuousReco:
        """Read an agent written by :meth:`save` (``model`` defaults to the bundled one it names)."""
        folder = Path(folder)
        meta_path = folder / "agent.json"
        if not meta_path.is_file():
            raise PersistenceError(f"{folder}: no agent.json; not a saved ContinuousReco folder")
        meta = json.loads(meta_path.read_text())
        if meta.get("kind") != "ContinuousReco" or meta.get("version") != _FORMAT_VERSION:
            raise PersistenceError(
                f"{meta_path}: kind {meta.get('kind')!r} version {meta.get('version')} "
                f"(expected ContinuousReco version {_FORMAT_VERSION})"
            )
        model = load_model(model if model is not None else meta["model"])
        if model.content_hash != meta["model_hash"]:
            raise PersistenceError(
                f"{meta_path}: saved for another version of model {meta['model']!r} "
                "(content hash differs); refit the agent"
            )
        params = {k: meta[k] for k in cls(model, meta["abstraction"])._params()}
        obj = cls(model, meta["abstraction"], **params)
        with np.load(folder / "networks.npz", allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        obj.imitation_ = ContinuousImitation(obj.hidden, obj.imitation_epochs, seed=obj.seed)
        obj.imitation_.weights_ = {k: arrays[f"imitation_{k}"] for k in ("w1", "b1", "w2", "b2")}
        obj.imitation_.lows_, obj.imitation_.highs_ = model.lows, model.highs
        obj.imitation_.n_actions_ = model.n_actions
        obj.transition_ = AbstractTransition.from_arrays(arrays)
        states, actions = arrays["data_states"], arrays["data_actions"]
        data = Dataset(model, states, actions, states, source=str(folder / "networks.npz"))
        obj._build_simulator(data)
        obj.data_states_, obj.data_actions_ = states, actions
        obj.recovery_ = PPORecovery.load(
            folder / "recovery.zip",
            total_timesteps=obj.ppo_timesteps,
            gamma=obj.gamma,
            seed=obj.seed,
            **obj.ppo_kwargs,
        )
        return obj

    def __repr__(self) -> str:
        return (
            f"ContinuousReco(model={self.model.name!r}, abstraction={list(self.variables)}, "
            f"distance={self.distance!r}, zeta_d={self.zeta_d}, zeta_mu={self.zeta_mu})"
        )
