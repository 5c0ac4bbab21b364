"""Continuous RECO (Definition 7) and Dynamic continuous RECO (Algorithm 1 in continuous form).

:class:`ContinuousReco` fits, on one data set ``D`` and one abstraction
``mu``: the imitation classifier ``pi_D``, the out-of-distribution measures
``d`` (on ``D``) and ``d_a`` (on ``D_bar``, per action), the abstract
transition model ``phi_T``, the recovery simulator, and PPO on it. Then

- ``d(s, D) < zeta_D``: act with ``pi_D`` (source :data:`IMITATION`);
- else, if ``s`` is in ``S_P`` (PPO's critic is positive): act with ``pi_O``
  (source :data:`RECOVERY`);
- else: act with ``pi_D`` anyway (source :data:`FALLBACK`).

:class:`DynamicContinuousReco` does the same with several abstractions at
once: out of distribution, it follows the recovery policy of the *coarsest*
abstraction (the one keeping the most variables; ties: declaration order)
whose simulated value at the state is positive, else falls back to ``pi_D``.

Thresholds are data-relative by default (``zeta_d="auto"``,
``zeta_mu="auto"``): the ``1 - quantile_d`` quantile of the distances from
every demonstration state to the nearest state of *other* episodes
(:func:`~factored_reco.continuous.distances.heldout_nn_distances`), under
the model's weights applied per unit of each variable's range
(``scale="range"``), so that they need no tuning for a change of units. The
values used are reported in ``thresholds_``; a :class:`ThresholdWarning` says
when they put (nearly) every state in distribution, or (nearly) none of the
held-out demonstrations.

:class:`ContinuousImitationAgent` is the paper's Imitation baseline: ``pi_D``
everywhere. All answer ``act``/``act_batch``/``decide_batch``. A fitted agent
saves to one archive (the project's pickle-free format: arrays plus JSON,
PPO's policy as its ``state_dict``) that also holds its model file, so
:meth:`ContinuousReco.load` needs nothing else.

Examples
--------
>>> from factored_reco.data.collection import collect_navigation
>>> from factored_reco.experts import NavigationExpert
>>> data = collect_navigation(NavigationExpert(), n_trajectories=10, seed=0)
>>> agent = ContinuousReco("navigation", ppo_timesteps=2048, imitation_epochs=100,
...                        transition_epochs=100, seed=0, warn=False).fit(data)
>>> actions, sources = agent.decide_batch(data.states[:4])
>>> sources.tolist()                        # states of D: the imitation policy
[0, 0, 0, 0]
>>> agent.explain(data.states[0])
'imitation (d(s, D) = 0 < zeta_D = ...)'
>>> agent.thresholds_["zeta_d_source"]
'auto: 0.98 quantile of held-out nearest-neighbour distances in D'
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from factored_reco._validation import as_states
from factored_reco.base import BasePolicy
from factored_reco.continuous._archive import read_archive, write_archive
from factored_reco.continuous.distances import (
    MEASURES,
    SCALES,
    EnsembleDisagreement,
    WeightedL1,
    heldout_nn_distances,
    make_measure,
    scaled_weights,
)
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery
from factored_reco.continuous.simulator import RecoverySimulator
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, FactoredRecoError, PersistenceError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model

__all__ = [
    "ContinuousReco",
    "DynamicContinuousReco",
    "ContinuousImitationAgent",
    "ThresholdWarning",
    "IMITATION",
    "RECOVERY",
    "FALLBACK",
    "SOURCE_NAMES",
]

#: Decision sources of :meth:`ContinuousReco.decide_batch`: ``pi_D`` in
#: distribution, ``pi_O`` in ``S_P``, and ``pi_D`` as the fallback elsewhere.
IMITATION, RECOVERY, FALLBACK = 0, 1, 2
#: Names of the decision sources, indexed by source.
SOURCE_NAMES = ("imitation", "recovery", "fallback")

_KIND = "continuous_reco"
_UNIFORM_PROBES = 2000  # uniform states drawn to report how much of the box is "in distribution"


class ThresholdWarning(UserWarning):
    """The distance thresholds put (nearly) every state in distribution, or (nearly) none."""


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
        self.model_ = data.model
        return self

    def _state_model(self):
        return getattr(self, "model_", None)

    def decide_batch(self, states):
        self._check_fitted("imitation_")
        a = self.imitation_.act_batch(as_states(self.model_, states))
        return a, np.full(len(a), IMITATION, dtype=np.int64)

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]


def _check_threshold(name: str, value) -> float | str:
    if isinstance(value, str):
        if value != "auto":
            raise ConfigError(
                f"ContinuousReco: {name} must be 'auto' or a number > 0; got {value!r}"
            )
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"ContinuousReco: {name} must be 'auto' or a number > 0; got {value!r}")
    if not (np.isfinite(value) and value > 0):
        raise ConfigError(f"ContinuousReco: {name} must be 'auto' or a number > 0; got {value!r}")
    return float(value)


class ContinuousReco(BasePolicy):
    """Continuous RECO with one abstraction (Definitions 6 and 7).

    Parameters
    ----------
    model : FactoredModel or str
        A model with continuous variables (bounds and weights are used).
    abstraction : str or list of str, optional
        Declared name or variables; default: the model's only declared abstraction.
    distance : {"l1", "density", "ensemble"}
        Out-of-distribution measure: weighted L1 with thresholds ``zeta_d``,
        ``zeta_mu`` (the paper); a pomegranate mixture density, or the
        disagreement of an ensemble of networks, with thresholds at the
        quantiles ``quantile_d``, ``quantile_mu`` of the data's scores.
    zeta_d, zeta_mu : float or "auto"
        Thresholds of ``d(s, D)`` and ``d_a`` for ``distance="l1"``, in
        the weighted units of ``scale``. ``"auto"`` (default): the
        ``1 - quantile`` quantile of the held-out nearest-neighbour distances
        within ``D`` (``D_bar`` per action for ``zeta_mu``); when the
        abstraction keeps every weighted variable (the whole state),
        ``zeta_mu`` is at least ``2 * zeta_d``, since otherwise the
        simulator's "keep going" reward can never occur. The paper used 10
        and 6 with ``scale="raw"``.
    quantile_d, quantile_mu : float
        Share of (held-out) data states counted as out of distribution.
    scale : {"range", "raw"}
        How the model's weights apply: per unit of a variable's range
        (default; unit-free) or per unit of the variable (the paper).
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
    measure_kwargs : dict, optional
        More parameters of the distance measure (e.g. ``n_members`` of the ensemble).
    seed : int
        Seeds every learner.
    warn : bool
        Issue a :class:`ThresholdWarning` for thresholds that put nearly
        every state in distribution or nearly none.

    Attributes
    ----------
    imitation_ : ContinuousImitation
    data_measure_ : distance measure of ``d(s, D)``
    thresholds_ : dict
        The thresholds used and how they were chosen: ``zeta_d``, ``zeta_mu``
        (per abstraction), their ``*_source``, ``scale``, and the shares of
        uniformly drawn and of held-out demonstration states in distribution.
    recoveries_ : list of dict
        Per abstraction: ``variables``, ``transition`` (``phi_T``),
        ``action_measure``, ``simulator`` and ``recovery`` (PPO).
    transition_, simulator_, recovery_, action_measure_
        Those of the (first) abstraction.

    References
    ----------
    Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from
    Expert Demonstrations." ICAPS 2021, Definitions 6 and 7.
    """

    #: Constructor arguments a saved agent does not record as tuning parameters
    #: (the model and abstractions are stored on their own; ``warn`` is not saved).
    _NOT_SAVED = ("model", "abstraction", "abstractions", "warn")

    def __init__(
        self,
        model: FactoredModel | str,
        abstraction=None,
        distance: str = "l1",
        zeta_d: float | str = "auto",
        zeta_mu: float | str = "auto",
        quantile_d: float = 0.02,
        quantile_mu: float = 0.02,
        scale: str = "range",
        gamma: float = 0.99,
        ppo_timesteps: int = 30_000,
        sim_max_steps: int = 50,
        timeout_reward: float = -1.0,
        hidden: int = 100,
        imitation_epochs: int = 1000,
        transition_epochs: int = 1000,
        ppo_kwargs: dict | None = None,
        measure_kwargs: dict | None = None,
        seed: int = 0,
        warn: bool = True,
    ):
        self.model = load_model(model)
        self.abstraction = abstraction
        self._set_params(
            distance=distance,
            zeta_d=zeta_d,
            zeta_mu=zeta_mu,
            quantile_d=quantile_d,
            quantile_mu=quantile_mu,
            scale=scale,
            gamma=gamma,
            ppo_timesteps=ppo_timesteps,
            sim_max_steps=sim_max_steps,
            timeout_reward=timeout_reward,
            hidden=hidden,
            imitation_epochs=imitation_epochs,
            transition_epochs=transition_epochs,
            ppo_kwargs=ppo_kwargs,
            measure_kwargs=measure_kwargs,
            seed=seed,
        )
        self.warn = warn
        self.abstractions_ = self._resolve_abstractions()
        self.variables = self.abstractions_[0]

    def _set_params(self, **p) -> None:
        if p["distance"] not in MEASURES:
            raise ConfigError(
                f"ContinuousReco: unknown distance {p['distance']!r} (allowed: {', '.join(MEASURES)})"
            )
        if p["scale"] not in SCALES:
            raise ConfigError(
                f"ContinuousReco: unknown scale {p['scale']!r} (allowed: {', '.join(SCALES)})"
            )
        p["zeta_d"] = _check_threshold("zeta_d", p["zeta_d"])
        p["zeta_mu"] = _check_threshold("zeta_mu", p["zeta_mu"])
        for q in ("quantile_d", "quantile_mu"):
            if not (isinstance(p[q], (int, float)) and 0.0 < p[q] < 1.0):
                raise ConfigError(f"ContinuousReco: {q} must satisfy 0 < {q} < 1; got {p[q]!r}")
        if not (isinstance(p["gamma"], (int, float)) and 0.0 < p["gamma"] < 1.0):
            raise ConfigError(
                f"ContinuousReco: gamma must satisfy 0 < gamma < 1; got {p['gamma']!r}"
            )
        p["ppo_kwargs"] = dict(p["ppo_kwargs"] or {})
        p["measure_kwargs"] = dict(p["measure_kwargs"] or {})
        for k, v in p.items():
            setattr(self, k, v)

    def _resolve_abstractions(self) -> list[tuple[str, ...]]:
        spec = self.abstraction
        if spec is None:
            if len(self.model.abstractions) != 1:
                raise ConfigError(
                    f"{self.model.source}: ContinuousReco needs one abstraction; the model declares "
                    f"{len(self.model.abstractions)} ({', '.join(self.model.abstractions) or 'none'}); "
                    "pass abstraction= (or use DynamicContinuousReco for several)"
                )
            spec = next(iter(self.model.abstractions))
        return [self.model.abstraction(spec)]

    @classmethod
    def _saved_param_names(cls) -> list[str]:
        """The tuning parameters a saved agent records: the constructor's (introspected), less ``_NOT_SAVED``."""
        return [k for k in cls._param_names() if k not in cls._NOT_SAVED]

    def _params(self) -> dict:
        return {k: getattr(self, k) for k in self._saved_param_names()}

    @property
    def abstraction_names(self) -> list[str]:
        """Declared names (or ``+``-joined variables) of the abstractions, in order."""
        return [self.model.abstraction_name(v) for v in self.abstractions_]

    def _ppo(self) -> PPORecovery:
        return PPORecovery(
            total_timesteps=self.ppo_timesteps, gamma=self.gamma, seed=self.seed, **self.ppo_kwargs
        )

    # ------------------------------------------------------------------- fit
    def fit(
        self,
        data: Dataset,
        *,
        imitation: ContinuousImitation | None = None,
        transition=None,
    ) -> ContinuousReco:
        """Fit ``pi_D``, the measures, ``phi_T``, the simulators and PPO on ``data``; returns self.

        ``imitation`` and ``transition`` (an ``AbstractTransition``, or a dict
        from variable tuples to them), when given, are used as they are
        (already fit on ``data``), so that agents that differ only in their
        distance measure share them.
        """
        if not isinstance(data, Dataset):
            raise ConfigError(f"ContinuousReco.fit needs a Dataset; got {type(data).__name__}")
        require_same_model(data.model, self.model, where=data.source, what="the data")
        if len(data) == 0:
            raise ConfigError(f"{data.source}: the data set has no transitions to fit on")
        # the parameters as they are now (set_params may have changed them since __init__)
        self._set_params(**{k: getattr(self, k) for k in self._saved_param_names()})
        self.abstractions_ = self._resolve_abstractions()
        self.variables = self.abstractions_[0]
        self.data_states_ = np.array(data.states)
        self.data_actions_ = np.array(data.actions)
        self.data_episodes_ = np.array(data.episode)
        self.data_next_states_ = np.array(data.next_states)
        if imitation is None:
            imitation = ContinuousImitation(self.hidden, self.imitation_epochs, seed=self.seed).fit(
                data
            )
        self.imitation_ = imitation
        transitions = {}
        if isinstance(transition, AbstractTransition):
            transitions[tuple(transition.variables_)] = transition
        elif isinstance(transition, dict):
            transitions.update({tuple(k): v for k, v in transition.items()})
        self._fit_measures(data)
        self.recoveries_ = []
        for vs in self.abstractions_:
            phi = transitions.get(tuple(vs))
            if phi is None:
                phi = AbstractTransition(
                    list(vs), self.hidden, self.transition_epochs, seed=self.seed
                ).fit(data)
            part = self._build_part(data, vs, phi)
            part["recovery"] = self._ppo().fit(part["simulator"])
            self.recoveries_.append(part)
        self._alias_first()
        if self.warn:
            self._warn_thresholds()
        return self

    def _weights(self) -> np.ndarray:
        m = self.model
        return scaled_weights(m.weights, m.lows, m.highs, self.scale)

    def _measure_kwargs(self) -> dict:
        kw = dict(self.measure_kwargs)
        if self.distance == "ensemble":
            kw.setdefault("hidden", self.hidden)
            kw.setdefault("epochs", max(1, self.imitation_epochs // 2))
        return kw

    def _fit_measures(
        self, data: Dataset, stored_zeta_d: float | None = None, measure=None
    ) -> None:
        """``d(s, D)`` with its threshold, and the threshold report (``thresholds_``)."""
        w = self._weights()
        report = {"scale": self.scale, "distance": self.distance}
        heldout = None
        if self.distance == "l1":
            heldout = heldout_nn_distances(data.states, w, data.episode)
            if stored_zeta_d is not None:
                zeta, src = stored_zeta_d, "saved"
            elif self.zeta_d == "auto":
                finite = heldout[np.isfinite(heldout)]
                zeta = float(np.quantile(finite, 1.0 - self.quantile_d)) if len(finite) else 0.0
                if not zeta > 0:
                    zeta = float(np.finfo(float).tiny)
                src = f"auto: {1.0 - self.quantile_d:g} quantile of held-out nearest-neighbour distances in D"
            else:
                zeta, src = float(self.zeta_d), "given"
            self.data_measure_ = WeightedL1(w, zeta).fit(data.states)
            report.update(zeta_d=zeta, zeta_d_source=src)
        else:
            self.data_measure_ = (
                measure
                if measure is not None
                else make_measure(
                    self.distance,
                    w,
                    threshold=1.0,
                    quantile=self.quantile_d,
                    seed=self.seed,
                    **self._measure_kwargs(),
                ).fit_dataset(data)
            )
            report.update(
                zeta_d=float(self.data_measure_.thresholds(None, 1)[0]),
                zeta_d_source=f"{1.0 - self.quantile_d:g} quantile of the data's own {self.distance} scores",
            )
        rng = np.random.default_rng(int(self.seed))
        m = self.model
        probes = m.lows + rng.random((_UNIFORM_PROBES, m.n_variables)) * (m.highs - m.lows)
        report["uniform_in_distribution"] = float(np.mean(self.data_measure_.near(probes)))
        if heldout is not None:
            report["heldout_in_distribution"] = float(np.mean(heldout < report["zeta_d"]))
        else:
            report["heldout_in_distribution"] = None
        report["zeta_mu"] = {}
        report["zeta_mu_source"] = {}
        self.thresholds_ = report

    def _build_part(
        self, data: Dataset, vs, phi, stored_zeta_mu: float | None = None, measure=None
    ) -> dict:
        m = self.model
        cols = np.array([m.variable_index(v) for v in vs], dtype=np.int64)
        w = self._weights()[cols]
        name = m.abstraction_name(tuple(vs))
        if self.distance == "l1":
            if stored_zeta_mu is not None:
                zeta, src = stored_zeta_mu, "saved"
            elif self.zeta_mu == "auto":
                d = np.concatenate(
                    [
                        heldout_nn_distances(
                            data.states[data.actions == a][:, cols],
                            w,
                            data.episode[data.actions == a],
                        )
                        for a in range(m.n_actions)
                        if np.any(data.actions == a)
                    ]
                )
                finite = d[np.isfinite(d)]
                zeta = float(np.quantile(finite, 1.0 - self.quantile_mu)) if len(finite) else 0.0
                src = f"auto: {1.0 - self.quantile_mu:g} quantile of held-out nearest-neighbour distances in D_bar per action"
                whole = set(np.flatnonzero(self._weights() > 0)) <= set(cols.tolist())
                if whole and zeta < 2.0 * self.thresholds_["zeta_d"]:
                    zeta = 2.0 * self.thresholds_["zeta_d"]
                    src += "; raised to 2 * zeta_d (the abstraction keeps the whole state)"
                if not zeta > 0:
                    zeta = float(np.finfo(float).tiny)
            else:
                zeta, src = float(self.zeta_mu), "given"
            action_measure = WeightedL1(w, zeta).fit(
                data.states[:, cols], actions=data.actions, n_actions=m.n_actions
            )
        else:
            action_measure = (
                measure
                if measure is not None
                else make_measure(
                    self.distance,
                    w,
                    threshold=1.0,
                    quantile=self.quantile_mu,
                    seed=self.seed,
                    **self._measure_kwargs(),
                ).fit_dataset(data, cols, per_action=True)
            )
            taken = np.unique(data.actions)
            zeta = float(np.median(action_measure.thresholds(taken, len(taken))))
            src = f"{1.0 - self.quantile_mu:g} quantile of the data's own {self.distance} scores per action (median shown)"
        self.thresholds_["zeta_mu"][name] = zeta
        self.thresholds_["zeta_mu_source"][name] = src
        simulator = RecoverySimulator.from_data(
            data,
            list(vs),
            phi,
            max_steps=self.sim_max_steps,
            timeout_reward=self.timeout_reward,
            data_measure=self.data_measure_,
            action_measure=action_measure,
        )
        return {
            "variables": tuple(vs),
            "name": name,
            "transition": phi,
            "action_measure": action_measure,
            "simulator": simulator,
        }

    def _alias_first(self) -> None:
        first = self.recoveries_[0]
        self.transition_ = first["transition"]
        self.action_measure_ = first["action_measure"]
        self.simulator_ = first["simulator"]
        self.recovery_ = first["recovery"]

    def _warn_thresholds(self) -> None:
        t = self.thresholds_
        what = "d(s, D)" if self.distance == "l1" else f"the {self.distance} score"
        if t["uniform_in_distribution"] >= 0.95:
            warnings.warn(
                f"{self.model.source}: zeta_D = {t['zeta_d']:.4g} ({t['zeta_d_source']}) puts "
                f"{t['uniform_in_distribution']:.0%} of the states drawn uniformly within the bounds in "
                f"distribution ({what} < zeta_D): RECO will act as imitation almost everywhere; lower "
                "zeta_d (or quantile_d), or check the variables' weights and bounds",
                ThresholdWarning,
                stacklevel=3,
            )
        held = t.get("heldout_in_distribution")
        if held is not None and held <= 0.05:
            warnings.warn(
                f"{self.model.source}: zeta_D = {t['zeta_d']:.4g} ({t['zeta_d_source']}) puts only "
                f"{held:.0%} of held-out demonstration states in distribution: even a new demonstration "
                "of the expert would count as out of distribution; raise zeta_d or use zeta_d='auto'",
                ThresholdWarning,
                stacklevel=3,
            )

    # ----------------------------------------------------------------- acting
    def _order(self) -> list[int]:
        """Abstractions from the coarsest (most variables) to the finest; ties: given order."""
        return sorted(range(len(self.abstractions_)), key=lambda i: -len(self.abstractions_[i]))

    def _state_model(self):
        return self.model

    def decide_details(self, states) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actions, sources and the abstraction that chose each recovery action (-1: none)."""
        self._check_fitted("recoveries_")
        s = as_states(self.model, states)
        actions = self.imitation_.act_batch(s)
        sources = np.full(len(s), IMITATION, dtype=np.int64)
        which = np.full(len(s), -1, dtype=np.int64)
        todo = np.flatnonzero(~self.data_measure_.near(s))
        sources[todo] = FALLBACK
        for i in self._order():
            if not len(todo):
                break
            rec = self.recoveries_[i]["recovery"]
            ok = rec.recoverable(s[todo])
            hit = todo[ok]
            if len(hit):
                actions[hit] = rec.act_batch(s[hit])
                sources[hit] = RECOVERY
                which[hit] = i
            todo = todo[~ok]
        return actions, sources, which

    def decide_batch(self, states) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their sources (:data:`IMITATION`, :data:`RECOVERY`, :data:`FALLBACK`) for ``(n, k)`` states."""
        a, src, _ = self.decide_details(states)
        return a, src

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]

    def explain(self, state) -> str:
        """Why the agent acts as it does in ``state``, in words."""
        s = np.asarray(state, dtype=np.float64).reshape(1, -1)
        _, src, which = self.decide_details(s)
        score = float(self.data_measure_.score(s)[0])
        thr = float(self.data_measure_.thresholds(None, 1)[0])
        what = {"l1": "d(s, D)", "density": "-log p(s)", "ensemble": "disagreement(s)"}[
            self.distance
        ]
        zeta = "zeta_D" if self.distance == "l1" else f"the {1.0 - self.quantile_d:g} quantile"
        if src[0] == IMITATION:
            return f"imitation ({what} = {score:.3g} < {zeta} = {thr:.3g})"
        values = {i: float(self.recoveries_[i]["recovery"].value(s)[0]) for i in self._order()}
        many = len(self.recoveries_) > 1

        def label(i):
            return f"'{self.recoveries_[i]['name']}'"

        if src[0] == RECOVERY:
            i = int(which[0])
            if not many:
                return f"recovery ({what} = {score:.3g} >= {zeta} = {thr:.3g}; recoverable, value {values[i]:.3g} > 0)"
            coarser = [
                j
                for j in self._order()
                if j != i and self._order().index(j) < self._order().index(i)
            ]
            skipped = "; ".join(
                f"{label(j)} not recoverable (value {values[j]:.3g} <= 0)" for j in coarser
            )
            return (
                f"recovery with abstraction {label(i)} ({', '.join(self.recoveries_[i]['variables'])}): "
                f"{what} = {score:.3g} >= {zeta} = {thr:.3g}; the coarsest abstraction with a positive "
                f"value ({values[i]:.3g})" + (f"; {skipped}" if skipped else "")
            )
        if not many:
            v = next(iter(values.values()))
            return f"imitation as fallback ({what} = {score:.3g} >= {zeta} = {thr:.3g}; not recoverable, value {v:.3g} <= 0)"
        vals = ", ".join(f"{label(i)} {values[i]:.3g}" for i in self._order())
        return (
            f"imitation as fallback ({what} = {score:.3g} >= {zeta} = {thr:.3g}; no abstraction "
            f"recovers: values {vals}, none > 0)"
        )

    # ----------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write the fitted agent to one archive file (conventionally ``.npz``).

        The archive (the project's format, :mod:`factored_reco.agents.persistence`;
        no pickle) holds the model file, the parameters and thresholds, the
        training data, ``pi_D``, every ``phi_T`` and every PPO policy (its
        ``state_dict`` as arrays). The L1 and density measures are refit from
        the saved data on :meth:`load`, deterministically; the ensemble's
        members are saved.
        """

        self._check_fitted("recoveries_")
        path = Path(path)
        if path.is_dir():
            raise PersistenceError(
                f"{path}: is a folder; ContinuousReco.save writes one archive file, e.g. {path / 'agent.npz'}"
            )
        imeta, arrays = self.imitation_.to_archive("imitation.")
        parts = []
        for i, part in enumerate(self.recoveries_):
            tmeta, tarr = part["transition"].to_archive(f"transition{i}.")
            rmeta, rarr = part["recovery"].to_archive(f"recovery{i}.")
            arrays.update(tarr)
            arrays.update(rarr)
            pm = {"variables": list(part["variables"]), "transition": tmeta, "recovery": rmeta}
            if self.distance == "ensemble":
                pm["measure"], marr = _ensemble_to_archive(part["action_measure"], f"measure{i}.")
                arrays.update(marr)
            parts.append(pm)
        if self.distance == "ensemble":
            dm, darr = _ensemble_to_archive(self.data_measure_, "data_measure.")
            arrays.update(darr)
        else:
            dm = None
        arrays.update(
            {
                "data.states": self.data_states_,
                "data.actions": self.data_actions_,
                "data.episode": self.data_episodes_,
                "data.next_states": self.data_next_states_,
            }
        )
        params = self._params()
        meta = {
            "class": type(self).__name__,
            "abstractions": [list(v) for v in self.abstractions_],
            "params": params,
            "thresholds": self.thresholds_,
            "model_toml": self.model.to_toml(),
            "imitation": imeta,
            "parts": parts,
            "data_measure": dm,
        }
        return write_archive(path, _KIND, self.model, meta, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, model: FactoredModel | str | None = None):
        """Read an agent written by :meth:`save`.

        The model file is stored in the archive; ``model``, when given, must
        be the same model (same content hash). Returns a
        :class:`ContinuousReco` or :class:`DynamicContinuousReco`.
        """
        import tomllib

        path = Path(path)
        if path.is_dir():
            if (path / "agent.json").is_file():
                raise PersistenceError(
                    f"{path}: a ContinuousReco folder of an earlier version (PPO in stable-baselines3's zip "
                    "format, which cannot be read without unpickling); refit the agent and save it again"
                )
            raise PersistenceError(
                f"{path}: is a folder; give the archive file ContinuousReco.save wrote"
            )
        reader = read_archive(path, _KIND)
        meta = reader.meta
        text = reader.get("model_toml", str)
        try:
            stored = FactoredModel.from_dict(tomllib.loads(text), source=f"{path} (stored model)")
        except (tomllib.TOMLDecodeError, FactoredRecoError) as exc:
            raise reader.fail(f"the stored model file is not valid: {exc}") from None
        reader.ar.check_model(stored)
        if model is not None:
            model = load_model(model)
            reader.ar.check_model(model)
        else:
            model = stored
        klass = {
            "ContinuousReco": ContinuousReco,
            "DynamicContinuousReco": DynamicContinuousReco,
        }.get(reader.get("class", str))
        if klass is None:
            raise reader.fail(
                f"metadata {_KIND}.class is {meta.get('class')!r}; expected ContinuousReco or DynamicContinuousReco"
            )
        abstractions = reader.get("abstractions", list)
        params = reader.get("params", dict)
        unknown = sorted(set(params) - set(klass._saved_param_names()))
        missing = sorted(set(klass._saved_param_names()) - set(params))
        if unknown or missing:
            raise reader.fail(
                f"metadata {_KIND}.params: unknown keys {unknown}, missing keys {missing}"
            )
        try:
            if klass is DynamicContinuousReco:
                obj = klass(
                    model, abstractions=[list(a) for a in abstractions], warn=False, **params
                )
            else:
                if len(abstractions) != 1:
                    raise ConfigError("a ContinuousReco has exactly one abstraction")
                obj = klass(model, list(abstractions[0]), warn=False, **params)
        except (FactoredRecoError, TypeError) as exc:
            raise reader.fail(
                f"metadata {_KIND} does not fit model {model.name!r}: {exc}"
            ) from None
        k = model.n_variables
        states = reader.floats("data.states", ndim=2)
        n = len(states)
        try:
            data = Dataset(
                model,
                states,
                reader.ints("data.actions", 0, model.n_actions - 1, shape=(n,)),
                reader.floats("data.next_states", shape=(n, k)),
                episode=reader.ints("data.episode", -(2**62), 2**62, shape=(n,)),
                source=f"{path} (saved data)",
            )
        except FactoredRecoError as exc:
            if isinstance(exc, PersistenceError):
                raise
            raise reader.fail(
                f"the saved data set does not fit model {model.name!r}: {exc}"
            ) from None
        if n == 0:
            raise reader.fail("the saved data set is empty")
        obj.data_states_ = np.array(data.states)
        obj.data_actions_ = np.array(data.actions)
        obj.data_episodes_ = np.array(data.episode)
        obj.data_next_states_ = np.array(data.next_states)
        obj.imitation_ = ContinuousImitation.from_archive(
            reader, reader.get("imitation", dict), "imitation."
        )
        if obj.imitation_.n_actions_ != model.n_actions or len(obj.imitation_.lows_) != k:
            raise reader.fail(
                "the imitation network does not fit the model's variables and actions"
            )
        thresholds = reader.get("thresholds", dict)
        zeta_d = reader.get("zeta_d", float, thresholds, "thresholds")
        zeta_mu = reader.get("zeta_mu", dict, thresholds, "thresholds")
        parts = reader.get("parts", list)
        if len(parts) != len(obj.abstractions_):
            raise reader.fail(f"metadata {_KIND}.parts must list one part per abstraction")
        restored = None
        if obj.distance == "ensemble":
            restored = _ensemble_from_archive(
                reader, meta.get("data_measure"), "data_measure.", obj._weights(), "data_measure"
            )
        obj._fit_measures(
            data, stored_zeta_d=zeta_d if obj.distance == "l1" else None, measure=restored
        )
        obj.recoveries_ = []
        for i, (vs, pm) in enumerate(zip(obj.abstractions_, parts)):
            where = f"parts[{i}]"
            if not isinstance(pm, dict) or list(pm.get("variables", [])) != list(vs):
                raise reader.fail(f"metadata {where}.variables does not match the abstractions")
            phi = AbstractTransition.from_archive(
                reader, pm.get("transition"), f"transition{i}.", f"{where}.transition", n_columns=k
            )
            cols = [model.variable_index(v) for v in vs]
            if (
                tuple(phi.variables_) != tuple(vs)
                or phi.columns_.tolist() != cols
                or phi.n_actions_ != model.n_actions
            ):
                raise reader.fail(
                    f"{where}.transition does not fit abstraction {list(vs)} of the model"
                )
            name = model.abstraction_name(tuple(vs))
            if obj.distance == "ensemble":
                am = _ensemble_from_archive(
                    reader,
                    pm.get("measure"),
                    f"measure{i}.",
                    obj._weights()[cols],
                    f"{where}.measure",
                )
                part = obj._build_part(data, vs, phi, measure=am)
            else:
                stored = zeta_mu.get(name) if obj.distance == "l1" else None
                if obj.distance == "l1" and not (
                    isinstance(stored, (int, float)) and np.isfinite(stored) and stored > 0
                ):
                    raise reader.fail(
                        f"metadata thresholds.zeta_mu has no positive value for {name!r}"
                    )
                part = obj._build_part(data, vs, phi, stored_zeta_mu=stored)
            rec = PPORecovery.from_archive(
                reader, pm.get("recovery"), f"recovery{i}.", f"{where}.recovery"
            )
            if len(rec.lows_) != k or rec.n_actions_ != model.n_actions:
                raise reader.fail(
                    f"{where}.recovery does not fit the model's variables and actions"
                )
            part["recovery"] = rec
            obj.recoveries_.append(part)
        obj._alias_first()
        for key in ("zeta_d_source", "zeta_mu_source"):  # how the saved thresholds were chosen
            if isinstance(thresholds.get(key), (str, dict)):
                obj.thresholds_[key] = thresholds[key]
        return obj

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(model={self.model.name!r}, abstractions={self.abstraction_names}, "
            f"distance={self.distance!r}, zeta_d={self.zeta_d!r}, zeta_mu={self.zeta_mu!r}, scale={self.scale!r})"
        )


class DynamicContinuousReco(ContinuousReco):
    """Dynamic continuous RECO: several abstractions, Algorithm 1's rule in continuous form.

    In distribution (``d(s, D) < zeta_D``) it imitates; otherwise it follows
    the recovery policy of the coarsest abstraction (the most variables; ties:
    the given order) whose PPO critic is positive at the state, and falls
    back to ``pi_D`` when none is. One ``phi_T``, simulator and PPO are fit
    per abstraction; ``pi_D`` and ``d(s, D)`` are shared.

    Parameters
    ----------
    model : FactoredModel or str
    abstractions : list or {"declared", "safe"}, optional
        Declared names or variable lists; default (or ``"declared"``): every
        declared abstraction. ``"safe"``: the declared abstractions that
        :func:`~factored_reco.continuous.consistency.check_continuous_consistency`
        calls *safe* on the data the agent is fitted on (DBN, data, context and
        episode-end consistent), in the declared order; when none is, the
        whole state (which drops nothing, so it is always safe). The two
        words take precedence over abstraction names; pass ``["safe"]`` for
        an abstraction called that.
    **kwargs
        As :class:`ContinuousReco`.

    Attributes
    ----------
    checks_ : dict of str to ContinuousAbstractionCheck
        With ``"safe"``: the check of every declared abstraction (why it is safe or not).
    fallback_ : bool
        With ``"safe"``: no declared abstraction is safe, so the agent recovers with the whole state.

    Examples
    --------
    >>> from factored_reco.data.collection import collect_navigation
    >>> from factored_reco.experts import NavigationExpert
    >>> data = collect_navigation(NavigationExpert(), n_trajectories=10, seed=0)
    >>> agent = DynamicContinuousReco("navigation", [["x", "y"], "xyv"], ppo_timesteps=1024,
    ...                               imitation_epochs=50, transition_epochs=50, seed=0,
    ...                               warn=False).fit(data)
    >>> agent.abstraction_names
    ['x+y', 'xyv']
    >>> [agent.abstraction_names[i] for i in agent._order()]    # coarsest first
    ['xyv', 'x+y']
    """

    #: The parent's ``abstraction`` is fixed (None): ``abstractions`` replaces it.
    _not_params = ("abstraction",)

    def __init__(self, model: FactoredModel | str, abstractions=None, **kwargs):
        self.abstractions = abstractions
        self._safe_abstractions = None
        super().__init__(model, None, **kwargs)

    def fit(self, data: Dataset, **kwargs) -> DynamicContinuousReco:
        """As :meth:`ContinuousReco.fit`; with ``abstractions="safe"``, check the declared ones on ``data`` first."""
        self._safe_abstractions = None
        if (
            isinstance(data, Dataset)
            and isinstance(self.abstractions, str)
            and self.abstractions == "safe"
        ):
            from factored_reco.continuous.consistency import check_continuous_consistency

            require_same_model(data.model, self.model, where=data.source, what="the data")
            report = check_continuous_consistency(
                self.model, data, list(self.model.abstractions), warn=False
            )
            self.checks_ = dict(report.checks)
            safe = [self.model.abstraction(name) for name in report.safe]
            self.fallback_ = not safe
            self._safe_abstractions = safe or [tuple(self.model.variable_names)]
        return super().fit(data, **kwargs)

    def _resolve_abstractions(self) -> list[tuple[str, ...]]:
        if self._safe_abstractions is not None:
            return list(self._safe_abstractions)
        specs = self.abstractions
        if isinstance(specs, str) and specs in ("declared", "safe"):
            specs = None
        if specs is None:
            specs = list(self.model.abstractions)
            if not specs:
                raise ConfigError(
                    f"{self.model.source}: DynamicContinuousReco needs abstractions; the model declares none"
                )
        elif isinstance(specs, str):
            specs = [specs]
        out: list[tuple[str, ...]] = []
        for spec in specs:
            vs = self.model.abstraction(spec)
            if vs not in out:
                out.append(vs)
        if not out:
            raise ConfigError("DynamicContinuousReco: give at least one abstraction")
        return out

    def fit_from(self, first: ContinuousReco, singles: list) -> DynamicContinuousReco:
        """Assemble from single-abstraction agents fit on the same data (one per abstraction, in order).

        Their ``pi_D``, ``d(s, D)``, ``phi_T``, simulators and PPO policies are
        shared, so Dynamic RECO costs no training beyond theirs; returns self.
        """
        if len(singles) != len(self.abstractions_) or any(
            tuple(a.abstractions_[0]) != tuple(vs) for a, vs in zip(singles, self.abstractions_)
        ):
            raise ConfigError("fit_from needs one fitted ContinuousReco per abstraction, in order")
        for a in singles:
            a._check_fitted("recoveries_")
            if a.imitation_ is not first.imitation_ or a.distance != self.distance:
                raise ConfigError("fit_from: the agents must share pi_D and the distance measure")
        for k in (
            "data_states_",
            "data_actions_",
            "data_episodes_",
            "data_next_states_",
            "imitation_",
            "data_measure_",
        ):
            setattr(self, k, getattr(first, k))
        self.thresholds_ = {**first.thresholds_, "zeta_mu": {}, "zeta_mu_source": {}}
        for a in singles:
            self.thresholds_["zeta_mu"].update(a.thresholds_["zeta_mu"])
            self.thresholds_["zeta_mu_source"].update(a.thresholds_["zeta_mu_source"])
        self.recoveries_ = [a.recoveries_[0] for a in singles]
        self._alias_first()
        return self


def _ensemble_to_archive(measure, prefix: str) -> tuple[dict, dict]:
    meta = {
        "kind": "EnsembleDisagreement",
        "per_action": bool(measure.per_action_),
        "n_members": len(measure.members_),
        "quantile": float(measure.quantile),
        "hidden": int(measure.hidden),
        "columns": [int(c) for c in measure.columns_],
        "n_actions": int(measure.n_actions_),
    }
    arrays = {f"{prefix}thresholds": np.asarray(measure.thresholds_, dtype=np.float64)}
    arrays[f"{prefix}lows"] = np.asarray(measure.lows_, dtype=np.float64)
    arrays[f"{prefix}highs"] = np.asarray(measure.highs_, dtype=np.float64)
    if measure.per_action_:
        arrays[f"{prefix}target_scale"] = np.asarray(measure.target_scale_, dtype=np.float64)
    for m, net in enumerate(measure.members_):
        for k, v in net.items():
            arrays[f"{prefix}member{m}.{k}"] = v
    return meta, arrays


def _ensemble_from_archive(reader, meta, prefix: str, weights, where: str):
    if not isinstance(meta, dict) or meta.get("kind") != "EnsembleDisagreement":
        raise reader.fail(f"metadata {where} is not an EnsembleDisagreement table")
    per_action = reader.get("per_action", bool, meta, where)
    n_members = reader.positive_int("n_members", meta, where)
    h = reader.positive_int("hidden", meta, where)
    a = reader.positive_int("n_actions", meta, where)
    cols = reader.get("columns", list, meta, where)
    d = len(cols)
    obj = EnsembleDisagreement(
        weights, quantile=reader.get("quantile", float, meta, where), n_members=n_members, hidden=h
    )
    if len(np.atleast_1d(weights)) != d:
        raise reader.fail(f"metadata {where}.columns does not fit the abstraction")
    obj.per_action_ = per_action
    obj.columns_ = np.asarray(cols, dtype=np.int64)
    obj.n_actions_ = a
    obj.lows_ = reader.floats(prefix + "lows", shape=(d,)).astype(np.float64)
    obj.highs_ = reader.floats(prefix + "highs", shape=(d,)).astype(np.float64)
    d_in = d + (a if per_action else 0)
    d_out = d if per_action else a
    if per_action:
        obj.target_scale_ = reader.floats(prefix + "target_scale", shape=(d,)).astype(np.float64)
    thr = reader.ar.arrays.get(prefix + "thresholds")
    if (
        thr is None
        or thr.dtype.kind != "f"
        or thr.shape != ((a,) if per_action else (1,))
        or np.any(np.isnan(thr))
    ):
        raise reader.fail(f"array {prefix}thresholds is missing or does not fit the measure")
    obj.thresholds_ = thr.astype(np.float64)
    obj.members_ = [
        reader.mlp_weights(f"{prefix}member{m}.", d_in, h, d_out) for m in range(n_members)
    ]
    obj.parts_ = obj.members_
    obj.n_points_ = 0
    return obj
