"""The policy protocol (factored_reco.base): ``action_probabilities`` is the distribution ``act`` samples.

For every policy of the package the empirical action frequencies of
``act_batch`` over many independent draws equal ``action_probabilities``
(the request as the last column). With ``M`` draws per state an entry's
frequency has standard deviation ``sqrt(p (1 - p) / M)``; the tolerance is 5
of them (a false failure has probability below 6e-7 per entry, below 1e-3
over the few hundred entries checked), and a deterministic entry (``p`` 0
or 1) must match exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import (
    REQUEST,
    Dataset,
    DynamicReco,
    FactoredBatchRL,
    ImitationPolicy,
    NearestNeighborPolicy,
    OptimalExpert,
    Policy,
    RecoAgent,
    SupervisedPolicy,
    Supervisor,
    load_model,
)
from factored_reco.data.collection import collect
from factored_reco.envs import dynamics_for

DRAWS = 4000


def _mixed_data(model, n_trajectories, seed):
    """Expert data plus the same states with random actions: states where the imitation samples."""
    expert = collect(model, n_trajectories, seed=seed)
    rng = np.random.default_rng(seed)
    k = min(len(expert), 120)
    noisy = Dataset(
        model,
        expert.states[:k],
        rng.integers(0, model.n_actions, size=k),
        expert.next_states[:k],
        rewards=expert.rewards[:k],
        terminated=expert.terminated[:k],
        source="<noisy>",
    )
    return Dataset.concatenate([expert, noisy])


def _states(model, data, n, seed):
    """States of the data and states outside it (requests, recoveries)."""
    rng = np.random.default_rng(seed)
    inside = data.states[rng.choice(len(data), size=n // 2, replace=False)]
    outside = np.stack([rng.integers(0, s, size=n - n // 2) for s in model.sizes], axis=1)
    return np.concatenate([inside, outside])


def _expert(model):
    return OptimalExpert(dynamics_for(model)).bind(model)


FACTORIES = {
    "imitation": lambda m, d: ImitationPolicy(seed=1).fit(d),
    "imitation_greedy": lambda m, d: ImitationPolicy(greedy=True).fit(d),
    "reco": lambda m, d: RecoAgent(m, d, abstractions=[next(iter(m.abstractions))], seed=2),
    "dynamic_reco": lambda m, d: DynamicReco(m, d, seed=3),
    "nearest_neighbor": lambda m, d: NearestNeighborPolicy(m, seed=4).fit(d),
    "factored_batch_rl": lambda m, d: FactoredBatchRL(m).fit(d),
    "expert": lambda m, d: _expert(m),
    "supervised_reco": lambda m, d: SupervisedPolicy(
        RecoAgent(m, d, seed=5), Supervisor(_expert(m))
    ),
}


@pytest.fixture(scope="module", params=["taxi", "hazard_grid"])
def domain(request):
    model = load_model(request.param)
    data = _mixed_data(model, 30, seed=0)
    return model, data, _states(model, data, 40, seed=1)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_action_probabilities_are_the_frequencies_of_act(domain, name):
    model, data, states = domain
    policy = FACTORIES[name](model, data)
    assert isinstance(policy, Policy)
    probs = policy.action_probabilities(states)
    assert probs.shape == (len(states), model.n_actions + 1)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-12)
    assert (probs >= 0).all()
    draws = policy.act_batch(np.repeat(states, DRAWS, axis=0)).reshape(len(states), DRAWS)
    cols = np.where(draws == REQUEST, model.n_actions, draws)
    freq = np.stack([np.bincount(r, minlength=model.n_actions + 1) for r in cols]) / DRAWS
    tol = 5 * np.sqrt(probs * (1 - probs) / DRAWS)
    assert (np.abs(freq - probs) <= tol + 1e-12).all(), name
    # single states answer as the batch does: one row of the same distribution
    one = policy.action_probabilities(states[0])
    np.testing.assert_allclose(one, probs[:1])
    if name in ("imitation", "reco", "dynamic_reco", "nearest_neighbor"):
        assert ((probs > 0) & (probs < 1)).any(), "the mixed data should make it sample"


def test_reco_agrees_with_its_decisions(domain):
    """Outside S_D the distribution is the recovery action (Definition 3), else REQUEST."""
    model, data, states = domain
    agent = DynamicReco(model, data, seed=0)
    probs = agent.action_probabilities(states)
    actions, sources = agent.decide_batch(states)
    out = sources != RecoAgent.IMITATION
    np.testing.assert_array_equal(
        probs[out].argmax(axis=1) % (model.n_actions + 1),
        np.where(actions[out] == REQUEST, model.n_actions, actions[out]),
    )
    np.testing.assert_array_equal(probs[out].max(axis=1), 1.0)
    imitation = ImitationPolicy(seed=0).fit(data).action_probabilities(states)
    np.testing.assert_array_equal(probs[~out], imitation[~out])


def test_supervised_policy_needs_a_scripted_supervisor(taxi_model, taxi_data):
    from factored_reco.agents.supervisors import RecordedSupervisor
    from factored_reco.exceptions import ConfigError

    answers = Dataset(
        taxi_model,
        taxi_data.states[:1],
        taxi_data.actions[:1],
        taxi_data.next_states[:1],
        supervised=[True],
    )
    policy = SupervisedPolicy(RecoAgent(taxi_model, taxi_data), RecordedSupervisor(answers))
    with pytest.raises(ConfigError, match="needs a Supervisor"):
        policy.action_probabilities(taxi_data.states[:2])


def test_nearest_neighbor_default_projects_on_every_variable():
    """No taxi default: the projection is the model's full state unless an abstraction is given."""
    model = load_model("hazard_grid")
    nn = NearestNeighborPolicy(model)
    assert nn.variables == tuple(model.variable_names)
    assert nn.get_params()["abstraction"] is None


def test_the_scripted_experts_answer_the_protocol():
    """Deterministic experts: all the mass on ``act_batch``'s action, nothing on REQUEST."""
    from factored_reco.data.collection import collect_navigation
    from factored_reco.envs.grid_taxi import GridTaxi
    from factored_reco.experts import NavigationExpert, ShortestPathExpert

    taxi = GridTaxi.standard()
    nav = NavigationExpert()
    cases = [
        (ShortestPathExpert(taxi), taxi.sample_initial(50, 0)),
        (nav, collect_navigation(nav, n_trajectories=2, seed=0).states[:50]),
    ]
    for expert, states in cases:
        probs = expert.action_probabilities(states)
        actions = expert.act_batch(states)
        assert probs.shape[1] == probs[:, :REQUEST].shape[1] + 1
        np.testing.assert_array_equal(probs[np.arange(len(states)), actions], 1.0)
        np.testing.assert_array_equal(probs.sum(axis=1), 1.0)
