"""Data-relative thresholds, Dynamic continuous RECO, the ensemble distance."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, NavigationExpert
from factored_reco.continuous.agent import (
    FALLBACK,
    IMITATION,
    RECOVERY,
    SOURCE_NAMES,
    ContinuousReco,
    DynamicContinuousReco,
    ThresholdWarning,
)
from factored_reco.continuous.distances import (
    EnsembleDisagreement,
    heldout_nn_distances,
    scaled_weights,
)
from factored_reco.data.collection import collect_navigation
from factored_reco.envs.navigation import NavigationParams, sample_starts

SMALL = dict(
    ppo_timesteps=512,
    ppo_kwargs={"n_envs": 4, "n_steps": 64, "batch_size": 64},
    imitation_epochs=60,
    transition_epochs=60,
    seed=0,
    warn=False,
)


@pytest.fixture(scope="module")
def demos():
    return collect_navigation(NavigationExpert(), 30, seed=0)


def test_heldout_distances_equal_brute_force(rng):
    pts = rng.normal(size=(120, 3))
    groups = rng.integers(0, 7, size=120)
    w = np.array([1.0, 0.5, 2.0])
    got = heldout_nn_distances(
        pts, w, groups, folds=20
    )  # 7 groups < 20 folds: leave one episode out
    ref = np.array([np.min(np.abs(pts[groups != groups[i]] - pts[i]) @ w) for i in range(120)])
    np.testing.assert_allclose(got, ref, rtol=1e-12)


def _rescaled(model: FactoredModel, var: str, factor: float) -> FactoredModel:
    d = model.to_dict()
    spec = d["variables"][var]
    spec["low"], spec["high"] = spec["low"] * factor, spec["high"] * factor
    d["model"]["name"] = model.name + "_rescaled"
    return FactoredModel.from_dict(d, source="<rescaled>")


def test_data_relative_thresholds_are_invariant_to_units(demos):
    """Multiplying a variable and its bounds by 1000 changes no threshold and no decision."""
    model = demos.model
    big = _rescaled(model, "x", 1000.0)
    f = np.ones(model.n_variables)
    f[model.variable_index("x")] = 1000.0
    data2 = Dataset(
        big, demos.states * f, demos.actions, demos.next_states * f, episode=demos.episode
    )
    a = ContinuousReco(model, "xyv", **SMALL).fit(demos)
    b = ContinuousReco(big, "xyv", **SMALL).fit(data2)
    ta, tb = a.thresholds_, b.thresholds_
    assert ta["zeta_d"] == pytest.approx(tb["zeta_d"], rel=1e-9)
    assert ta["zeta_mu"]["xyv"] == pytest.approx(tb["zeta_mu"]["xyv"], rel=1e-9)
    assert ta["uniform_in_distribution"] == tb["uniform_in_distribution"]
    s = sample_starts(NavigationParams(), 400, seed=3, start="anywhere")
    np.testing.assert_allclose(a.data_measure_.score(s), b.data_measure_.score(s * f), rtol=1e-9)
    act_a, src_a = a.decide_batch(s)
    act_b, src_b = b.decide_batch(s * f)
    np.testing.assert_array_equal(src_a, src_b)
    np.testing.assert_array_equal(act_a, act_b)
    # absolute thresholds in raw units are not invariant: the same zeta now means another region
    c = ContinuousReco(model, "xyv", zeta_d=10.0, zeta_mu=6.0, scale="raw", **SMALL).fit(demos)
    d = ContinuousReco(big, "xyv", zeta_d=10.0, zeta_mu=6.0, scale="raw", **SMALL).fit(data2)
    assert np.mean(c.data_measure_.near(s)) != np.mean(d.data_measure_.near(s * f))


def test_thresholds_warn_when_everything_or_nothing_is_in_distribution(demos):
    with pytest.warns(ThresholdWarning, match="drawn uniformly within the bounds in distribution"):
        ContinuousReco(demos.model, "xyv", zeta_d=1e6, zeta_mu=1e6, **{**SMALL, "warn": True}).fit(
            demos
        )
    with pytest.warns(ThresholdWarning, match="held-out demonstration states in distribution"):
        ContinuousReco(
            demos.model, "xyv", zeta_d=1e-6, zeta_mu=1e-6, **{**SMALL, "warn": True}
        ).fit(demos)


def test_whole_state_abstraction_gets_a_wider_support_threshold(demos):
    agent = ContinuousReco(demos.model, list(demos.model.variable_names), **SMALL).fit(demos)
    name = agent.abstraction_names[0]
    assert agent.thresholds_["zeta_mu"][name] >= 2 * agent.thresholds_["zeta_d"]
    assert "whole state" in agent.thresholds_["zeta_mu_source"][name]


class _Critic:
    """A recovery policy with a known value: ``value(s) = s[:, 0] - cut``, always ``action``."""

    def __init__(self, cut: float, action: int):
        self.cut, self.action = cut, action

    def value(self, s):
        return np.asarray(s, dtype=float)[:, 0] - self.cut

    def recoverable(self, s):
        return self.value(s) > 0

    def act_batch(self, s):
        return np.full(len(np.atleast_2d(s)), self.action, dtype=np.int64)


def test_dynamic_reco_follows_algorithm_1(demos):
    """In distribution: imitation; else the coarsest abstraction with a positive value; else fallback."""
    agent = DynamicContinuousReco(demos.model, [["x", "y"], "xyv"], **SMALL).fit(demos)
    assert agent.abstraction_names == ["x+y", "xyv"] and agent._order() == [1, 0]
    agent.recoveries_[1]["recovery"] = _Critic(cut=40.0, action=3)  # coarse: positive for x > 40
    agent.recoveries_[0]["recovery"] = _Critic(cut=20.0, action=2)  # fine: positive for x > 20
    far = np.array(
        [
            [50.0, 5.0, 0.0, 0.0, 15.0, 48.0],  # both positive: the coarse one (xyv) acts
            [30.0, 5.0, 0.0, 0.0, 15.0, 48.0],  # only the fine one
            [10.0, 5.0, 0.0, 0.0, 45.0, 48.0],  # none: fallback to pi_D
        ]
    )
    assert not agent.data_measure_.near(far).any()
    inside = demos.states[:2]
    acts, src, which = agent.decide_details(np.vstack([far, inside]))
    assert src.tolist() == [RECOVERY, RECOVERY, FALLBACK, IMITATION, IMITATION]
    assert which.tolist() == [1, 0, -1, -1, -1]
    pi_d = agent.imitation_.act_batch(np.vstack([far, inside]))
    assert acts.tolist() == [3, 2, *pi_d[2:].tolist()]
    assert SOURCE_NAMES[src[0]] == "recovery"
    assert agent.explain(far[0]).startswith("recovery with abstraction 'xyv' (x, y, dx, dy)")
    assert "'xyv' not recoverable (value -10 <= 0)" in agent.explain(far[1])
    assert agent.explain(far[2]).startswith(
        "imitation as fallback"
    ) and "none > 0" in agent.explain(far[2])


def test_ensemble_disagreement_orders_in_below_out_of_distribution(demos):
    model = demos.model
    w = scaled_weights(model.weights, model.lows, model.highs)
    d = EnsembleDisagreement(w, n_members=4, epochs=200, seed=0).fit_dataset(demos)
    fresh = collect_navigation(
        NavigationExpert(), 10, seed=7
    )  # new demonstrations, same distribution
    s = sample_starts(NavigationParams(), 2000, seed=8, start="anywhere")
    other_half = (s[:, 0] < 30) != (s[:, 4] < 30)  # positions no demonstration of that goal visited
    inside, outside = d.score(fresh.states), d.score(s[other_half])
    auc = np.mean(inside[:, None] < outside[None, :]) + 0.5 * np.mean(
        inside[:, None] == outside[None, :]
    )
    assert auc > 0.75, auc
    assert np.mean(d.near(fresh.states)) > 0.8
    # per action: the disagreement of phi_T, higher where an action was never taken nearby
    da = EnsembleDisagreement(w[:4], n_members=4, epochs=200, seed=0).fit_dataset(
        demos, [0, 1, 2, 3], per_action=True
    )
    a = fresh.actions
    assert np.median(da.score(fresh.states[:, :4], a)) < np.median(
        da.score(s[other_half][:, :4], 0)
    )


def test_safe_dynamic_continuous_reco_recovers_with_the_safe_abstractions_only():
    """``abstractions="safe"``: the check decides on the fit data; none safe -> the whole state."""
    from factored_reco.continuous.collect import collect_continuous
    from factored_reco.experts import mountain_car_expert

    data, _ = collect_continuous("mountain_car", mountain_car_expert, 8, seed=0, start="uniform")
    tiny = dict(ppo_timesteps=256, imitation_epochs=20, transition_epochs=20, seed=0, warn=False)
    agent = DynamicContinuousReco("mountain_car", "safe", **tiny).fit(data)
    # {velocity} drops position, a parent of velocity': inconsistent, so not safe
    assert not agent.checks_["velocity"].safe and agent.checks_["state"].safe
    assert agent.abstraction_names == ["state"] and not agent.fallback_
    assert agent.get_params()["abstractions"] == "safe"  # the parameter is kept as given
    # the same fit with the safe list given explicitly decides alike
    explicit = DynamicContinuousReco("mountain_car", ["state"], **tiny).fit(data)
    states = data.states[:50]
    assert np.array_equal(agent.decide_batch(states)[0], explicit.decide_batch(states)[0])
    # a model whose only abstraction is unsafe: the whole state, which drops nothing
    spec = agent.model.to_dict()
    spec["abstractions"] = {"velocity": ["velocity"]}
    only_unsafe = FactoredModel.from_dict(spec, source="mc_unsafe.toml")
    moved = Dataset(only_unsafe, data.states, data.actions, data.next_states,
                    rewards=data.rewards, terminated=data.terminated, episode=data.episode)  # fmt: skip
    fallback = DynamicContinuousReco(only_unsafe, "safe", **tiny).fit(moved)
    assert fallback.fallback_ and fallback.abstractions_ == [("position", "velocity")]
    assert set(fallback.checks_) == {"velocity"}
