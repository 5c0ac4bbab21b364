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
from pathlib import Path

import numpy as np

from factored_reco._validation import FIELDS, as_states
from factored_reco.base import BasePolicy
from factored_reco.continuous.agent_archive import read_agent, write_agent
from factored_reco.continuous.distances import (
    MEASURES,
    SCALES,
)
from factored_reco.continuous.fitting import RecoveryFitting, ThresholdWarning
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery, check_ppo_params
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError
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


class ContinuousReco(RecoveryFitting, BasePolicy):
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

    @property
    def variables(self) -> tuple[str, ...]:
        """The variables of the (first) abstraction."""
        return self.abstractions_[0]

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
        for name in (
            "quantile_d",
            "quantile_mu",
            "gamma",
            "ppo_timesteps",
            "sim_max_steps",
            "timeout_reward",
            "hidden",
            "imitation_epochs",
            "transition_epochs",
        ):  # each by its one declaration (the experiments' fields of the same name)
            p[name] = FIELDS[name].check(f"ContinuousReco: {name}", p[name])
        p["seed"] = FIELDS["seed"].check("ContinuousReco: seed", p["seed"])
        for name in ("ppo_kwargs", "measure_kwargs"):
            if p[name] is not None and not isinstance(p[name], dict):
                raise ConfigError(
                    f"ContinuousReco: {name} must be a dict or None; got {type(p[name]).__name__}"
                )
        unknown = sorted(set(p["ppo_kwargs"] or {}) - set(PPORecovery().get_params()))
        if unknown:
            raise ConfigError(
                f"ContinuousReco: ppo_kwargs has unknown keys {unknown} (allowed: "
                f"{', '.join(sorted(PPORecovery().get_params()))})"
            )
        p["ppo_kwargs"] = check_ppo_params(dict(p["ppo_kwargs"] or {}))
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

        The archive (the project's format, :mod:`factored_reco.data.archive`;
        no pickle) holds the model file, the parameters and thresholds, the
        training data, ``pi_D``, every ``phi_T`` and every PPO policy (its
        ``state_dict`` as arrays). The L1 and density measures are refit from
        the saved data on :meth:`load`, deterministically; the ensemble's
        members are saved (:mod:`factored_reco.continuous.agent_archive`).
        """
        return write_agent(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, model: FactoredModel | str | None = None):
        """Read an agent written by :meth:`save`.

        The model file is stored in the archive; ``model``, when given, must
        be the same model (same content hash). Returns a
        :class:`ContinuousReco` or :class:`DynamicContinuousReco`.
        """
        classes = {"ContinuousReco": ContinuousReco, "DynamicContinuousReco": DynamicContinuousReco}
        return read_agent(path, model, classes)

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

    @property
    def abstraction(self):
        """None: a Dynamic agent has ``abstractions``."""
        return None

    @abstraction.setter
    def abstraction(self, value) -> None:
        if value is not None:
            raise ConfigError("DynamicContinuousReco takes abstractions=[...], not abstraction")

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
