"""``check_policy``: every bundled agent keeps the policy protocol, and each broken clause is caught."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import (
    REQUEST,
    DynamicReco,
    FactoredBatchRL,
    ImitationPolicy,
    NavigationExpert,
    NearestNeighborPolicy,
    OptimalExpert,
    PolicyCheckError,
    RecoAgent,
    SupervisedPolicy,
    Supervisor,
    check_policy,
    load_model,
)
from factored_reco._validation import as_states
from factored_reco.agents.checks import POLICY_CHECKS
from factored_reco.base import BasePolicy
from factored_reco.data.collection import collect
from factored_reco.envs import dynamics_for
from factored_reco.exceptions import ParameterError


def _expert(model):
    return OptimalExpert(dynamics_for(model)).bind(model)


TABULAR = {
    "imitation": lambda m, d: ImitationPolicy(seed=1).fit(d),
    "imitation_greedy": lambda m, d: ImitationPolicy(greedy=True).fit(d),
    "reco": lambda m, d: RecoAgent(m, d, abstractions=[next(iter(m.abstractions))], seed=2),
    "reco_dynamic": lambda m, d: DynamicReco(m, d, seed=3),
    "reco_safe": lambda m, d: RecoAgent(m, d, abstractions="safe", seed=4),
    "nearest_neighbor": lambda m, d: NearestNeighborPolicy(m, seed=5).fit(d),
    "factored_batch_rl": lambda m, d: FactoredBatchRL(m).fit(d),
    "expert": lambda m, d: _expert(m),
    "supervised_reco": lambda m, d: SupervisedPolicy(
        RecoAgent(m, d, seed=6), Supervisor(_expert(m))
    ),
}


@pytest.fixture(scope="module", params=["taxi", "hazard_grid"])
def domain(request):
    model = load_model(request.param)
    return model, collect(model, 20, seed=0)


@pytest.mark.parametrize("name", sorted(TABULAR))
def test_every_tabular_agent_passes(domain, name):
    model, data = domain
    results = check_policy(TABULAR[name](model, data), model, draws=800)
    assert [r.name for r in results] == list(POLICY_CHECKS)
    statuses = {r.name: r.status for r in results}
    # the toolkit's own policies reject out-of-domain states; none is skipped for want of a feature
    assert statuses["out_of_domain_rejected"] == "passed"
    assert set(statuses.values()) <= {"passed", "skipped"}


def test_the_navigation_expert_passes():
    model = load_model("navigation")
    results = check_policy(NavigationExpert(), model, n_states=64)
    assert {r.name: r.status for r in results}["actions"] == "passed"


def test_a_users_expert_function_and_object_pass():
    model = load_model("taxi")

    def expert(state):  # a scripted policy on the value-index vector
        return 1 if state[0] > 0 else 0

    class Batched:
        def act_batch(self, states):
            return np.where(np.asarray(states)[:, 1] > 2, 3, 2)

    for policy in (expert, Batched()):
        statuses = {r.name: r.status for r in check_policy(policy, model)}
        assert statuses["out_of_domain_rejected"] == "skipped"
        assert statuses["deterministic_under_seed"] == "passed"


class _Broken(BasePolicy):
    """A tabular policy with one clause broken on purpose (``how``)."""

    def __init__(self, model, how: str):
        self.model = model
        self.how = how
        self.stochastic = (
            how == "global_rng"
        )  # it says it samples, and samples from the global stream

    def _state_model(self):
        return None if self.how == "no_validation" else self.model

    def act(self, state):
        if self.how == "act_differs":
            return 1
        return super().act(state)

    def act_batch(self, states):
        if self.how != "no_validation":
            as_states(self.model, states)  # what the toolkit's policies do at the boundary
        states = np.asarray(states)
        n = len(states)
        if self.how == "out_of_range":
            return np.full(n, self.model.n_actions)
        if self.how == "global_rng":
            return np.random.randint(0, self.model.n_actions, size=n)  # noqa: NPY002
        if self.how == "mutates":
            states[:, 0] = 0
        if self.how == "order":  # rows past the 64th answer by their position in the batch
            return np.where(np.arange(n) < 64, 0, np.arange(n) % self.model.n_actions)
        if self.how == "empty" and n == 0:
            return np.zeros((0, 1))
        return np.zeros(n, dtype=np.int64)

    def action_probabilities(self, states):
        if self.how == "global_rng":
            probs = np.zeros((len(np.atleast_2d(states)), self.model.n_actions + 1))
            probs[:, :-1] = 1.0 / self.model.n_actions
            return probs
        probs = super().action_probabilities(states)
        if self.how == "probabilities":
            probs[:, REQUEST] += 0.5
        return probs


@pytest.mark.parametrize(
    "how, clause",
    [
        ("out_of_range", "actions"),
        ("empty", "empty_batch"),
        ("act_differs", "act_agrees_with_act_batch"),
        ("probabilities", "probabilities"),
        ("order", "batch_order"),
        ("mutates", "input_unchanged"),
        ("no_validation", "out_of_domain_rejected"),
        ("global_rng", "deterministic_under_seed"),
    ],
)
def test_each_broken_clause_is_caught(how, clause):
    model = load_model("taxi")
    with pytest.raises(PolicyCheckError, match=rf"check_policy\(_Broken\): {clause}: "):
        check_policy(_Broken(model, how), model)


def test_a_stochastic_policy_that_lies_about_its_distribution_is_caught():
    model = load_model("taxi")

    class Lying(BasePolicy):
        stochastic = True

        def __init__(self):
            self.rng = np.random.default_rng(0)

        def _state_model(self):
            return model

        def act_batch(self, states):
            return self.rng.integers(0, 2, size=len(np.atleast_2d(states)))

        def action_probabilities(self, states):
            p = np.zeros((len(np.atleast_2d(states)), model.n_actions + 1))
            p[:, 0] = 0.8  # it draws 0 and 1 evenly
            p[:, 1] = 0.2
            return p

    with pytest.raises(PolicyCheckError, match="probabilities_match_actions: state"):
        check_policy(Lying(), model, draws=2000)


@pytest.mark.parametrize(
    "policy, match",
    [
        (lambda s: None, r"returned nan .*\(None or NaN\)"),
        (lambda s: 1.7, "returned 1.7 "),
        (lambda s: [1, 2], r"shape \(256, 2\)"),
        (lambda s: "east", "values; expected integer actions"),
        (object(), "is not a policy"),
    ],
    ids=["none", "fraction", "pair", "name", "not_a_policy"],
)
def test_what_a_users_expert_returns_is_checked(policy, match):
    with pytest.raises(PolicyCheckError, match=match):
        check_policy(policy, load_model("taxi"))


def test_arguments_are_checked():
    model = load_model("taxi")
    with pytest.raises(ParameterError, match=r"states must be a non-empty \(n, 4\) array"):
        check_policy(lambda s: 0, model, states=[[0, 0]])
    with pytest.raises(ParameterError, match=r"n_states must be an integer in 1\.\.1000000"):
        check_policy(lambda s: 0, model, n_states=0)


def test_the_global_random_state_is_left_as_it_was():
    model = load_model("taxi")
    np.random.seed(7)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    check_policy(lambda s: 0, model)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002


def test_the_continuous_agents_pass():
    from factored_reco import NavigationExpert
    from factored_reco.continuous.agent import ContinuousImitationAgent, ContinuousReco
    from factored_reco.data.collection import collect_navigation

    demos = collect_navigation(NavigationExpert(), 10, seed=0)
    model = demos.model
    small = dict(
        ppo_timesteps=256,
        ppo_kwargs={"n_envs": 2, "n_steps": 64, "batch_size": 64},
        imitation_epochs=30,
        transition_epochs=30,
        seed=0,
        warn=False,
    )
    for agent in (
        ContinuousImitationAgent(epochs=30).fit(demos),
        ContinuousReco(model, next(iter(model.abstractions)), **small).fit(demos),
    ):
        statuses = {r.name: r.status for r in check_policy(agent, model, n_states=64)}
        assert statuses["out_of_domain_rejected"] == "passed", type(agent).__name__
