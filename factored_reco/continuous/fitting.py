"""How continuous RECO is fitted: the distances and thresholds, and one recovery part per abstraction.

:class:`RecoveryFitting` is the fitting half of
:class:`~factored_reco.continuous.agent.ContinuousReco` (the acting half and
the persistence live with the agent and in
:mod:`~factored_reco.continuous.agent_archive`): ``d(s, D)`` with its
threshold ``zeta_D`` (:meth:`RecoveryFitting._fit_measures`), and per
abstraction the transition model ``phi_T``, the abstract distance with
``zeta_mu`` and the recovery simulator PPO trains on
(:meth:`RecoveryFitting._build_part`).
"""

from __future__ import annotations

import warnings

import numpy as np

from factored_reco.continuous.distances import (
    WeightedL1,
    heldout_nn_distances,
    make_measure,
    scaled_weights,
)
from factored_reco.continuous.simulator import RecoverySimulator
from factored_reco.data.dataset import Dataset

__all__ = ["RecoveryFitting", "ThresholdWarning"]

_UNIFORM_PROBES = 2000  # uniform states drawn to report how much of the box is "in distribution"


class ThresholdWarning(UserWarning):
    """The distance thresholds put (nearly) every state in distribution, or (nearly) none."""


class RecoveryFitting:
    """The fitting methods of continuous RECO (a mixin of ``ContinuousReco``)."""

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
