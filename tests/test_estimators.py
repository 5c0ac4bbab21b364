"""scikit-learn's estimator contract for every fitted object (factored_reco.base.BaseEstimator).

``__init__`` stores the parameters, ``get_params`` reads them by the signature
of ``__init__`` (so ``type(est)(**est.get_params())`` makes the same
estimator), ``fit`` returns ``self`` and every public attribute it adds ends in
``_``. The data shortcuts of the constructors (``RecoAgent(model, data)``,
``OptimalExpert(dynamics)``) equal a ``fit``.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from factored_reco import (
    DynamicReco,
    FactoredBatchRL,
    ImitationPolicy,
    NearestNeighborPolicy,
    OptimalExpert,
    RecoAgent,
    load_model,
)
from factored_reco.base import BaseEstimator
from factored_reco.envs import dynamics_for
from factored_reco.exceptions import ParameterError


def _tabular(model):
    return {
        "imitation": (ImitationPolicy(greedy=True, seed=3), "data"),
        "reco": (RecoAgent(model, abstractions=["xy"], gamma=0.9, seed=1), "data"),
        "reco_safe": (RecoAgent(model, abstractions="safe", method="bfs"), "data"),
        "dynamic_reco": (DynamicReco(model, greedy=True), "data"),
        "nearest_neighbor": (NearestNeighborPolicy(model, "xy", seed=2), "data"),
        "factored_batch_rl": (FactoredBatchRL(model, gamma=0.9), "data"),
        "expert": (OptimalExpert(gamma=0.95), "dynamics"),
    }


def _continuous():
    pytest.importorskip("torch")
    from factored_reco.continuous.agent import (
        ContinuousImitationAgent,
        ContinuousReco,
        DynamicContinuousReco,
    )
    from factored_reco.continuous.distances import DensityScore, EnsembleDisagreement, WeightedL1
    from factored_reco.continuous.imitation import ContinuousImitation
    from factored_reco.continuous.recovery import PPORecovery
    from factored_reco.continuous.transition import AbstractTransition

    nav = load_model("navigation")
    return {
        "weighted_l1": WeightedL1(nav.weights, threshold=3.0),
        "density": DensityScore(nav.weights, quantile=0.05, n_components=2),
        "ensemble": EnsembleDisagreement(nav.weights, n_members=2, epochs=5),
        "transition": AbstractTransition(nav.abstraction(["x", "y"]), hidden=8, epochs=5),
        "imitation": ContinuousImitation(hidden=8, epochs=5, seed=1),
        "imitation_agent": ContinuousImitationAgent(hidden=8, epochs=5),
        "ppo": PPORecovery(total_timesteps=256, net_arch=(8,)),
        "reco": ContinuousReco(nav, ["x", "y"], distance="density", gamma=0.9, warn=False),
        "dynamic_reco": DynamicContinuousReco(
            nav, [["x", "y"], "xyv"], ppo_timesteps=512, warn=False
        ),
    }


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    return a is b or a == b


def _check_params(est: BaseEstimator):
    params = est.get_params()
    # __init__ stores the parameters and nothing else (no fitted attribute, no other public state)
    public = {a for a in vars(est) if not a.startswith("_") and not a.endswith("_")}
    assert public == set(params), (type(est).__name__, sorted(public ^ set(params)))
    sig = inspect.signature(type(est))
    sig.bind(**params)  # every parameter is a constructor argument
    again = type(est)(**params).get_params()
    assert list(again) == list(params)
    assert all(_same(again[k], params[k]) for k in params), type(est).__name__
    with pytest.raises(ParameterError, match="has no parameter 'nope'"):
        est.set_params(nope=1)


@pytest.mark.parametrize(
    "name",
    [
        "imitation",
        "reco",
        "reco_safe",
        "dynamic_reco",
        "nearest_neighbor",
        "factored_batch_rl",
        "expert",
    ],
)
def test_tabular_estimators_follow_the_contract(name, taxi_model, taxi_data):
    est, kind = _tabular(taxi_model)[name]
    _check_params(est)
    before = set(vars(est))
    fitted = est.fit(taxi_data if kind == "data" else dynamics_for(taxi_model))
    assert fitted is est
    added = set(vars(est)) - before
    # fitted attributes end in "_" (private caches, "_name", are the estimator's own business)
    assert added and all(a.endswith("_") or a.startswith("_") for a in added), sorted(added)
    _check_params(est)  # fitting changes no parameter


def test_the_data_shortcuts_equal_fit(taxi_model, taxi_data):
    states = taxi_data.states[:50]
    short = RecoAgent(taxi_model, taxi_data, abstractions=["xy", "y"], seed=0)
    long = RecoAgent(taxi_model, abstractions=["xy", "y"], seed=0).fit(taxi_data)
    np.testing.assert_array_equal(short.act_batch(states), long.act_batch(states))
    assert "data" not in short.get_params()
    dyn = dynamics_for(taxi_model)
    a, b = OptimalExpert(dyn).bind(taxi_model), OptimalExpert().fit(dyn).bind(taxi_model)
    np.testing.assert_array_equal(a.act_batch(states), b.act_batch(states))
    np.testing.assert_array_equal(a.values_, b.values_)


def test_get_params_keeps_what_was_given(taxi_model):
    """The abstractions as given (a word, names), not their resolution: a clone selects the same."""
    agent = RecoAgent(taxi_model, abstractions="safe", gamma=0.9)
    assert agent.get_params()["abstractions"] == "safe"
    assert repr(RecoAgent(**agent.get_params())) == repr(agent)


@pytest.mark.parametrize(
    "name",
    [
        "weighted_l1",
        "density",
        "ensemble",
        "transition",
        "imitation",
        "imitation_agent",
        "ppo",
        "reco",
        "dynamic_reco",
    ],
)
def test_continuous_estimators_follow_the_contract(name):
    _check_params(_continuous()[name])


def test_continuous_reco_saves_the_introspected_parameters():
    """No hand-kept list: the saved tuning parameters are the constructor's, less model/abstraction/warn."""
    pytest.importorskip("torch")
    from factored_reco.continuous.agent import ContinuousReco, DynamicContinuousReco

    names = [
        n
        for n in inspect.signature(ContinuousReco).parameters
        if n not in ("model", "abstraction", "warn")
    ]
    assert ContinuousReco._saved_param_names() == names
    assert DynamicContinuousReco._saved_param_names() == names
    agent = ContinuousReco("navigation", ["x", "y"], gamma=0.9, warn=False)
    assert agent._params()["gamma"] == 0.9 and set(agent._params()) == set(names)


def test_set_params_then_fit_equals_a_new_estimator(taxi_model, taxi_data):
    """A parameter set after construction counts at the next fit (nothing resolved stays stale)."""
    states = taxi_data.states[:80]
    for est, change in [
        (RecoAgent(taxi_model, abstractions=["xyp"], seed=0), {"abstractions": ["y"]}),
        (NearestNeighborPolicy(taxi_model, seed=1), {"abstraction": "xy"}),
    ]:
        fresh = type(est)(**{**est.get_params(), **change}).fit(taxi_data)
        est.set_params(**change).fit(taxi_data)
        np.testing.assert_array_equal(
            est.action_probabilities(states), fresh.action_probabilities(states)
        )
    agent = RecoAgent(taxi_model, abstractions=["xyp"]).set_params(abstractions=["y"])
    assert agent.fit(taxi_data).abstractions_ == [("y",)]


def test_continuous_set_params_is_checked_at_fit():
    pytest.importorskip("torch")
    from factored_reco.continuous.agent import ContinuousReco
    from factored_reco.data.collection import collect_navigation
    from factored_reco.exceptions import ConfigError
    from factored_reco.experts import NavigationExpert

    data = collect_navigation(NavigationExpert(), n_trajectories=2, seed=0)
    agent = ContinuousReco("navigation", warn=False).set_params(distance="nope")
    with pytest.raises(ConfigError, match="unknown distance 'nope'"):
        agent.fit(data)
