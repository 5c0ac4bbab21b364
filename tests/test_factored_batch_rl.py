"""Factored Batch RL: DBN parameters fitted on data, against gymnasium's Taxi-v4, pgmpy and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, OptimalExpert, collect, load_model
from factored_reco.baselines.factored_batch_rl import MAX_TRANSITION_ENTRIES, FactoredBatchRL
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.exceptions import ConfigError, DatasetError, ModelFileError, NotFittedError
from factored_reco.model.space import FactoredSpace, radix_multipliers
from factored_reco.recovery.mdp import REQUEST


def random_action_data(model, dynamics, n: int, seed: int) -> Dataset:
    """``n`` transitions from uniformly random states with uniformly random actions."""
    rng = np.random.default_rng(seed)
    s = rng.integers(0, dynamics.n_states, size=n)
    a = rng.integers(0, dynamics.n_actions, size=n)
    s2, r, term = dynamics.step(s, a, rng)
    space = FactoredSpace(model.sizes)
    return Dataset(
        model,
        space.decode(s),
        a,
        space.decode(s2),
        r,
        term,
        np.arange(n),
        source="<random actions>",
    )


def config_ids(model, parents, states) -> np.ndarray:
    idx = [model.variable_index(p) for p in parents]
    if not idx:
        return np.zeros(len(states), dtype=np.int64)
    return np.asarray(states)[:, idx] @ radix_multipliers(model.sizes[idx])


@pytest.fixture(scope="module")
def covering_taxi_data(taxi_model):
    """Expert trajectories from uniform starts plus random actions: every parent configuration seen."""
    expert = collect(taxi_model, 200, seed=7, start="uniform")
    random = random_action_data(taxi_model, taxi_dynamics(), 40_000, seed=8)
    return Dataset.concatenate([expert, random])


# ------------------------------------------------------------ true taxi dynamics
def test_full_coverage_recovers_taxi_dynamics_and_optimal_policy(taxi_model, covering_taxi_data):
    dyn = taxi_dynamics()
    fbrl = FactoredBatchRL(taxi_model).fit(covering_taxi_data)
    assert not fbrl.unseen_.any()
    true_P = dyn.transition_matrices(absorbing_terminal=True)
    for a in range(taxi_model.n_actions):
        assert fbrl.transitions_[a].shape == (500, 500)
        assert (fbrl.transitions_[a] != true_P[a]).nnz == 0, taxi_model.actions[a]
    np.testing.assert_array_equal(fbrl.rewards_, dyn.expected_rewards().T)
    # terminal node: P(terminated | s, a) is gymnasium's flag of the (single) outcome
    t_cfg = config_ids(
        taxi_model, taxi_model.dbn.terminal_parents(), FactoredSpace(taxi_model.sizes).all_states()
    )
    np.testing.assert_array_equal(fbrl.terminal_[:, t_cfg], dyn.terminated[:, :, 0].T.astype(float))
    expert = OptimalExpert(dyn)
    np.testing.assert_allclose(fbrl.values_, expert.values_, atol=1e-8, rtol=0)
    np.testing.assert_array_equal(fbrl.actions_, expert.actions_)


def test_full_coverage_cpds_are_gymnasium_next_values(taxi_model, covering_taxi_data):
    """Every CPD row is the one-hot next value of gymnasium's P, for every state and action."""
    dyn = taxi_dynamics()
    fbrl = FactoredBatchRL(taxi_model).fit(covering_taxi_data)
    space = FactoredSpace(taxi_model.sizes)
    states = space.all_states()
    for a, action in enumerate(taxi_model.actions):
        nxt = space.decode(dyn.next_states[:, a, 0])
        for v, name in enumerate(taxi_model.variable_names):
            cfg = config_ids(taxi_model, taxi_model.dbn.parents(name, action), states)
            table = fbrl.cpds_[action][name]
            assert table.shape[1] == taxi_model.sizes[v]
            np.testing.assert_array_equal(table[cfg, nxt[:, v]], 1.0)


def test_rainy_taxi_cpds_converge_to_true_marginals(rainy_model):
    """Slippery moves: every fitted P(v' | parents, a) is near gymnasium's marginal of v'."""
    dyn = taxi_dynamics(is_rainy=True)
    data = random_action_data(rainy_model, dyn, 150_000, seed=3)
    fbrl = FactoredBatchRL(rainy_model).fit(data)
    space = FactoredSpace(rainy_model.sizes)
    states = space.all_states()
    worst = 0.0
    for a, action in enumerate(rainy_model.actions):
        outcome_values = space.decode(dyn.next_states[:, a, :])  # (S, K, k)
        for v, name in enumerate(rainy_model.variable_names):
            true = np.zeros((dyn.n_states, rainy_model.sizes[v]))
            for kk in range(dyn.n_outcomes):
                np.add.at(
                    true, (np.arange(dyn.n_states), outcome_values[:, kk, v]), dyn.probs[:, a, kk]
                )
            cfg = config_ids(rainy_model, rainy_model.dbn.parents(name, action), states)
            worst = max(worst, float(np.abs(fbrl.cpds_[action][name][cfg] - true).max()))
    # each (y, x) configuration pools >= 1000 samples: 5 standard deviations is < 0.07
    assert worst < 0.07
    assert worst > 0.0  # estimated, not copied
    # rewards and ends of rainy taxi depend on (s, a) only: recovered exactly
    np.testing.assert_allclose(fbrl.rewards_, dyn.expected_rewards().T, atol=1e-12)


# ----------------------------------------------------------------- pgmpy
@pytest.mark.parametrize("unseen", ["pessimistic", "prior"])
@pytest.mark.parametrize("name", ["taxi", "taxi_rainy"])
def test_counts_give_pgmpy_cpds(name, unseen):
    model = load_model(name)
    dyn = taxi_dynamics(is_rainy=name == "taxi_rainy")
    data = Dataset.concatenate(
        [collect(model, 15, seed=2), random_action_data(model, dyn, 300, seed=4)]
    )
    fast = FactoredBatchRL(model, unseen=unseen, prior=0.5, estimator="counts").fit(data)
    ref = FactoredBatchRL(model, unseen=unseen, prior=0.5, estimator="pgmpy").fit(data)
    assert fast.unseen_.any()  # the data leaves configurations unseen
    for action in model.actions:
        for v in model.variable_names:
            np.testing.assert_allclose(
                fast.cpds_[action][v], ref.cpds_[action][v], atol=1e-12, rtol=0
            )
        np.testing.assert_allclose(
            fast.reward_cpds_[action], ref.reward_cpds_[action], atol=1e-12, rtol=0
        )
        np.testing.assert_allclose(
            fast.terminal_cpds_[action], ref.terminal_cpds_[action], atol=1e-12, rtol=0
        )
    np.testing.assert_allclose(fast.reward_, ref.reward_, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fast.terminal_, ref.terminal_, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fast.values_, ref.values_, atol=1e-9, rtol=0)


def random_dbn_domain(seed: int):
    """A random tabular model with random per-action parents, random true CPDs and sampled data."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 4))
    sizes = [int(s) for s in rng.integers(2, 4, size=k)]
    names = [f"v{i}" for i in range(k)]
    n_actions = int(rng.integers(2, 4))
    actions = [f"a{i}" for i in range(n_actions)]

    def parents():
        return [n for n in names if rng.random() < 0.5]

    overrides = {a: {n: parents() for n in names} for a in actions[1:]}
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": s} for n, s in zip(names, sizes)},
            "actions": {"names": actions},
            "dbn": {
                "default": {n: parents() for n in names},
                "action": overrides,
                "reward": parents(),
                "terminal": parents(),
            },
        }
    )
    T = int(rng.integers(5, 60))
    states = np.stack([rng.integers(0, s, size=T) for s in sizes], axis=1)
    acts = rng.integers(0, n_actions, size=T)
    nxt = np.stack([rng.integers(0, s, size=T) for s in sizes], axis=1)
    rewards = rng.choice([-1.0, 0.0, 2.5], size=T)
    term = rng.random(T) < 0.2
    return model, Dataset(model, states, acts, nxt, rewards, term)


def brute_force_ground_mdp(fbrl: FactoredBatchRL, data: Dataset):
    """P(s' | s, a) and R(s, a) of the fitted model, state by state (Notes of FactoredBatchRL)."""
    model = fbrl.model
    sizes = model.sizes
    S = int(np.prod(sizes))
    A = model.n_actions
    P = np.zeros((A, S, S))
    R = np.zeros((A, S))
    all_states = list(itertools.product(*[range(int(n)) for n in sizes]))
    pessimistic = fbrl.unseen == "pessimistic"
    for a, action in enumerate(model.actions):
        rows = data.actions == a
        for i, s in enumerate(all_states):
            unseen = False
            for name in model.variable_names:
                ps = [model.variable_index(p) for p in model.dbn.parents(name, action)]
                seen = (
                    np.all(data.states[rows][:, ps] == np.array([s[p] for p in ps]), axis=1).any()
                    if rows.any()
                    else False
                )
                unseen |= not seen

            def node_seen(parents, rows=rows, s=s):
                ps = [model.variable_index(p) for p in parents]
                return bool(
                    rows.any()
                    and np.all(
                        data.states[rows][:, ps] == np.array([s[p] for p in ps]), axis=1
                    ).any()
                )

            r_cfg = config_ids(model, model.dbn.reward_parents(), [s])[0]
            t_cfg = config_ids(model, model.dbn.terminal_parents(), [s])[0]
            r = fbrl.reward_[a, r_cfg]
            pt = fbrl.terminal_[a, t_cfg]
            if pessimistic:
                if not node_seen(model.dbn.reward_parents()):
                    r = fbrl.r_min_
                if not node_seen(model.dbn.terminal_parents()):
                    pt = 0.0
                if unseen:
                    R[a, i] = fbrl.r_min_ / (1 - fbrl.gamma)
                    continue
            R[a, i] = r
            for j, s2 in enumerate(all_states):
                p = 1.0 - pt
                for v, name in enumerate(model.variable_names):
                    cfg = config_ids(model, model.dbn.parents(name, action), [s])[0]
                    p *= fbrl.cpds_[action][name][cfg, s2[v]]
                P[a, i, j] = p
    return P, R


def dense_value_iteration(P, R, gamma, n_iter=5000):
    V = np.zeros(P.shape[1])
    for _ in range(n_iter):
        V = np.max(R + gamma * P @ V, axis=0)
    return V


@pytest.mark.parametrize("unseen", ["pessimistic", "prior"])
@pytest.mark.parametrize("seed", range(4))
def test_random_domains_against_pgmpy_and_brute_force(seed, unseen):
    model, data = random_dbn_domain(seed)
    fbrl = FactoredBatchRL(model, gamma=0.9, unseen=unseen).fit(data)
    ref = FactoredBatchRL(model, gamma=0.9, unseen=unseen, estimator="pgmpy").fit(data)
    for action in model.actions:
        for v in model.variable_names:
            np.testing.assert_allclose(
                fbrl.cpds_[action][v], ref.cpds_[action][v], atol=1e-12, rtol=0
            )
    P, R = brute_force_ground_mdp(fbrl, data)
    for a in range(model.n_actions):
        np.testing.assert_allclose(fbrl.transitions_[a].toarray(), P[a], atol=1e-12)
    np.testing.assert_allclose(fbrl.rewards_, R, atol=1e-12)
    np.testing.assert_allclose(fbrl.values_, dense_value_iteration(P, R, 0.9), atol=1e-8)
    # rows hold the continuing mass: 1 - P(terminated), or nothing for pessimistic pairs
    sums = np.stack([np.asarray(M.sum(axis=1)).ravel() for M in fbrl.transitions_])
    assert np.all(sums <= 1 + 1e-12)
    if unseen == "pessimistic":
        assert np.all(sums[fbrl.unseen_] == 0)


# ------------------------------------------------------------ unseen handling
def handmade_taxi_data(model):
    """East twice in context (R, G); once in context (Y, B); a terminal dropoff."""
    return Dataset(
        model,
        states=[[0, 0, 0, 1], [0, 1, 0, 1], [0, 1, 2, 3], [0, 4, 4, 1]],
        actions=[2, 2, 2, 5],
        next_states=[[0, 1, 0, 1], [0, 2, 0, 1], [0, 2, 2, 3], [0, 4, 1, 1]],
        rewards=[-1.0, -1.0, -1.0, 20.0],
        terminated=[False, False, False, True],
    )


def test_pessimistic_unseen_configuration_is_an_absorbing_worst_state(taxi_model):
    data = handmade_taxi_data(taxi_model)
    fbrl = FactoredBatchRL(taxi_model, gamma=0.9).fit(data)
    space = fbrl.space_
    east, south, dropoff = 2, 0, 5
    s = int(space.encode([0, 0, 0, 1]))
    # south never seen from y = 0: absorbing, r_min = -1 forever
    assert fbrl.unseen_[south, s]
    assert fbrl.transitions_[south][s].nnz == 0
    assert fbrl.rewards_[south, s] == pytest.approx(-1.0 / (1 - 0.9))
    # a seen (s, a): its one outcome, its reward
    assert not fbrl.unseen_[east, s]
    assert fbrl.transitions_[east][s, int(space.encode([0, 1, 0, 1]))] == 1.0
    assert fbrl.rewards_[east, s] == -1.0
    # (0, 0, Y, G) east: every next-state configuration seen (y=0; (y, x)=(0, 0); passenger Y; destination G),
    # but never this reward configuration: the step pays r_min and the episode goes on
    s_new = int(space.encode([0, 0, 2, 1]))
    assert not fbrl.unseen_[east, s_new]
    assert fbrl.rewards_[east, s_new] == fbrl.r_min_ == -1.0
    assert fbrl.transitions_[east][s_new, int(space.encode([0, 1, 2, 1]))] == 1.0
    # the terminal dropoff leaves the MDP: an empty row, the reward of 20
    s_drop = int(space.encode([0, 4, 4, 1]))
    assert fbrl.transitions_[dropoff][s_drop].nnz == 0
    assert fbrl.rewards_[dropoff, s_drop] == 20.0
    assert fbrl.values_[s_drop] == 20.0
    # the MLE tables keep pgmpy's convention for unseen configurations: uniform
    np.testing.assert_array_equal(fbrl.cpds_["south"]["y"][0], np.full(5, 0.2))


def test_prior_smooths_every_node(taxi_model):
    data = handmade_taxi_data(taxi_model)
    fbrl = FactoredBatchRL(taxi_model, gamma=0.9, unseen="prior", prior=0.5).fit(data)
    space = fbrl.space_
    # x' | (y=0, x=0) under east: seen once going to 1 -> (1 + 0.5) / (1 + 2.5) there, 0.5 / 3.5 elsewhere
    np.testing.assert_allclose(
        fbrl.cpds_["east"]["x"][0], [0.5 / 3.5, 1.5 / 3.5, 0.5 / 3.5, 0.5 / 3.5, 0.5 / 3.5]
    )
    # unseen configurations: uniform, and nothing is treated apart
    np.testing.assert_allclose(fbrl.cpds_["south"]["y"][0], np.full(5, 0.2))
    assert fbrl.transitions_[0].nnz == 500 * 500 and not np.any(fbrl.rewards_ < -20)
    # reward node: the Dirichlet mean over the distinct rewards (-1, 20); unseen: their plain mean
    assert list(fbrl.reward_values_) == [-1.0, 20.0]
    s = int(space.encode([0, 0, 0, 1]))
    assert fbrl.rewards_[2, s] == pytest.approx((1.5 * -1 + 0.5 * 20) / 2.0)
    assert fbrl.rewards_[0, s] == pytest.approx(9.5)
    # terminal node: 1/2 where unseen; rows carry the continuing mass 1 - P(terminated)
    assert fbrl.terminal_[0, 0] == 0.5
    sums = np.stack([np.asarray(M.sum(axis=1)).ravel() for M in fbrl.transitions_])
    t_cfg = config_ids(taxi_model, taxi_model.dbn.terminal_parents(), space.all_states())
    np.testing.assert_allclose(sums, 1.0 - fbrl.terminal_[:, t_cfg], atol=1e-12)
    s_drop = int(space.encode([0, 4, 4, 1]))
    assert fbrl.terminal_[5, t_cfg[s_drop]] == pytest.approx(1.5 / 2.0)


@pytest.mark.parametrize("n", [1, 20, 150])
def test_pessimistic_is_optimal_on_the_expert_data(taxi_model, n):
    """Expert data of deterministic taxi: on S_D, FBRL's values and actions are the expert's.

    The fitted outcomes of seen configurations are the true ones and unknown
    rewards are pessimistic, so no action looks better than it is, and the
    expert's own path from a state of the data is fully known.
    """
    data = collect(taxi_model, n, seed=11)
    fbrl = FactoredBatchRL(taxi_model).fit(data)
    expert = OptimalExpert(taxi_dynamics())
    visited = data.visited_ids
    np.testing.assert_allclose(fbrl.values_[visited], expert.values_[visited], atol=1e-8, rtol=0)
    np.testing.assert_array_equal(fbrl.act_ids(visited), expert.act_ids(visited))
    assert np.all(fbrl.values_ <= expert.values_ + 1e-8)


def test_warm_started_planning_equals_plain_value_iteration(taxi_model, rainy_model):
    """Fits whose model loops (slow plain sweeps) are warm-started by policy evaluation; same answer."""
    from factored_reco.solvers import greedy_actions, value_iteration

    warm = 0
    for model in (taxi_model, rainy_model):
        for seed in range(6):
            fbrl = FactoredBatchRL(model).fit(collect(model, 5, seed=seed))
            warm += fbrl.plan_evaluations_ > 0
            plain = value_iteration(fbrl.transitions_, fbrl.rewards_, fbrl.gamma, tol=1e-10)
            assert plain.converged
            np.testing.assert_allclose(fbrl.values_, plain.values, atol=1e-8, rtol=0)
            acts, _ = greedy_actions(
                fbrl.transitions_, plain.values, fbrl.gamma, fbrl.rewards_, tie_tol=1e-9
            )
            np.testing.assert_array_equal(fbrl.actions_, acts)
    assert warm >= 2  # the warm start was exercised


# ----------------------------------------------------------------- export
def test_to_pgmpy_gives_checked_networks_with_the_fitted_cpds(taxi_model, taxi_data):
    from pgmpy.inference import VariableElimination
    from pgmpy.models import DynamicBayesianNetwork

    fbrl = FactoredBatchRL(taxi_model).fit(taxi_data)
    nets = fbrl.to_pgmpy()
    assert list(nets) == list(taxi_model.actions)
    for action, dbn in nets.items():
        assert isinstance(dbn, DynamicBayesianNetwork)
        assert dbn.check_model()
        cpd = dbn.get_cpds(("x", 1))
        assert [tuple(v) for v in cpd.variables[1:]] == [
            (p, 0) for p in taxi_model.dbn.parents("x", action)
        ]
        np.testing.assert_array_equal(cpd.get_values(), fbrl.cpds_[action]["x"].T)
        assert cpd.state_names[("x", 1)] == list(taxi_model.variables[1].values)
    # pgmpy answers queries on it: P(x' | y=2, x=1) under east, a configuration of the data
    rows = (taxi_data.actions == 2) & (taxi_data.states[:, 0] == 2) & (taxi_data.states[:, 1] == 1)
    assert rows.any()
    bn = nets["east"].get_constant_bn()
    q = VariableElimination(bn).query(["x_1"], evidence={"y_0": 2, "x_0": 1}, show_progress=False)
    np.testing.assert_allclose(q.values, fbrl.cpds_["east"]["x"][2 * 5 + 1])
    reward = nets["pickup"].get_cpds(("reward", 1))
    assert reward.state_names[("reward", 1)] == fbrl.reward_values_.tolist()


def test_to_pgmpy_renames_nodes_that_clash_with_variables():
    # "reward" is reserved for a data set column (model.py); "terminal" is not
    model = FactoredModel.from_dict(
        {
            "variables": {"level": {"size": 2}, "terminal": {"size": 2}},
            "actions": {"names": ["stay", "flip"]},
            "dbn": {"default": {"level": ["level"], "terminal": ["terminal"]}},
        }
    )
    data = Dataset(model, [[0, 0], [1, 1]], [0, 1], [[0, 0], [0, 0]], rewards=[0.0, 1.0])
    nets = FactoredBatchRL(model).fit(data).to_pgmpy()
    assert nets["flip"].check_model()
    assert nets["flip"].get_cpds(("terminal_", 1)) is not None


# ------------------------------------------------------------------ protocol
def test_acts_on_factored_states_and_ids_never_requests(taxi_model, taxi_data):
    fbrl = FactoredBatchRL(taxi_model).fit(taxi_data)
    states = FactoredSpace(taxi_model.sizes).all_states()
    acts = fbrl.act_batch(states)
    np.testing.assert_array_equal(acts, fbrl.act_ids(np.arange(500)))
    np.testing.assert_array_equal(acts, fbrl.actions_)
    assert np.all(acts != REQUEST) and acts.min() >= 0 and acts.max() < 6
    assert fbrl.act(states[17]) == acts[17]
    again = FactoredBatchRL(taxi_model).fit(taxi_data)
    np.testing.assert_array_equal(again.actions_, fbrl.actions_)
    np.testing.assert_array_equal(again.values_, fbrl.values_)


def test_not_fitted_and_bad_parameters(taxi_model, taxi_data):
    with pytest.raises(NotFittedError, match="not fitted yet; call fit"):
        FactoredBatchRL(taxi_model).act([0, 0, 0, 0])
    with pytest.raises(
        ConfigError,
        match="unseen parameter of FactoredBatchRL must be one of 'pessimistic', 'prior'. Got 'hopeful'",
    ):
        FactoredBatchRL(taxi_model, unseen="hopeful")
    with pytest.raises(ConfigError, match="estimator parameter .* 'counts', 'pgmpy'. Got 'em'"):
        FactoredBatchRL(taxi_model, estimator="em")
    with pytest.raises(ConfigError, match=r"gamma parameter .* a number in \[0, 1\)\. Got 1.0"):
        FactoredBatchRL(taxi_model, gamma=1.0)
    with pytest.raises(ConfigError, match="prior parameter .* > 0 with unseen='prior'. Got 0"):
        FactoredBatchRL(taxi_model, unseen="prior", prior=0)
    no_rewards = Dataset(taxi_model, taxi_data.states, taxi_data.actions, taxi_data.next_states)
    with pytest.raises(
        DatasetError, match="needs rewards to plan; the data set has no 'rewards' array"
    ):
        FactoredBatchRL(taxi_model).fit(no_rewards)
    with pytest.raises(DatasetError, match="needs at least one transition"):
        FactoredBatchRL(taxi_model).fit(taxi_data.select(np.zeros(len(taxi_data), dtype=bool)))
    with pytest.raises(DatasetError, match="belongs to model 'taxi', not 'taxi_rainy'"):
        FactoredBatchRL("taxi_rainy").fit(taxi_data)


def test_continuous_model_is_refused():
    model = FactoredModel.from_dict(
        {
            "variables": {"px": {"low": 0.0, "high": 1.0}},
            "actions": {"names": ["left", "right"]},
            "dbn": {"default": {"px": ["px"]}},
        }
    )
    with pytest.raises(ModelFileError, match="FactoredBatchRL needs a tabular model"):
        FactoredBatchRL(model)


def four_variables_of_ten():
    """A model of 10**4 states and 2 actions (too large for dense prior rows), one transition."""
    names = [f"v{i}" for i in range(4)]
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": 10} for n in names},
            "actions": {"names": ["a", "b"]},
            "dbn": {"default": {n: [n] for n in names}},
        }
    )
    return model, Dataset(model, [[0, 0, 0, 0]], [0], [[1, 1, 1, 1]], rewards=[1.0])


def test_refuses_ground_tables_that_do_not_fit():
    model, data = four_variables_of_ten()
    # pessimistic: only the seen rows are built
    assert FactoredBatchRL(model).fit(data).transitions_[0].nnz == 1
    # prior: 10**4 dense rows per action = 2 * 10**8 entries
    assert 2 * 10**8 > MAX_TRANSITION_ENTRIES
    with pytest.raises(
        ConfigError,
        match=r"2e\+08 entries for 10000 states and 2 actions; at most 2e\+07 fit \(unseen='prior'",
    ):
        FactoredBatchRL(model, unseen="prior").fit(data)


def _plan_by_the_public_solvers(fbrl):
    """The planning of the docstring with value_iteration, greedy_actions and evaluate_policy."""
    from factored_reco.baselines.factored_batch_rl import _MAX_EVALUATIONS, _SWEEPS
    from factored_reco.solvers import evaluate_policy, greedy_actions, value_iteration

    P, R, g = fbrl.transitions_, fbrl.rewards_, fbrl.gamma
    res = value_iteration(P, R, g, tol=fbrl.tol, max_iter=_SWEEPS)
    sweeps, evaluations = res.iterations, 0
    while not res.converged and evaluations < _MAX_EVALUATIONS:
        v0 = evaluate_policy(P, R, g, greedy_actions(P, res.values, g, R, tie_tol=0.0)[0])
        evaluations += 1
        last = evaluations == _MAX_EVALUATIONS
        res = value_iteration(P, R, g, v0=v0, tol=fbrl.tol, max_iter=10**6 if last else _SWEEPS)
        sweeps += res.iterations
    return res.values, greedy_actions(P, res.values, g, R, tie_tol=1e-9)[0], sweeps, evaluations


@pytest.mark.parametrize(
    ("name", "n", "seed", "unseen"),
    [
        ("taxi", 3, 0, "pessimistic"),
        ("taxi", 60, 1, "pessimistic"),
        ("taxi", 20, 2, "prior"),
        ("taxi_rainy", 40, 3, "pessimistic"),
        ("hazard_grid", 10, 4, "pessimistic"),
    ],
    ids=["taxi-3", "taxi-60", "taxi-prior", "rainy", "hazard"],
)
@pytest.mark.parametrize("path", ["numpy", "compiled"])
def test_planning_on_the_stacked_matrices_is_the_public_solvers_bit_for_bit(
    monkeypatch, name, n, seed, unseen, path
):
    """The stacked tables and sweeps, numpy's or compiled, change no bit of the values, actions or sweeps."""
    if path == "compiled":
        pytest.importorskip("numba")  # loaded: the planning runs compiled
        monkeypatch.setenv("FACTORED_RECO_NO_JIT", "0")
    else:
        monkeypatch.setenv("FACTORED_RECO_NO_JIT", "1")
    model = load_model(name)
    fbrl = FactoredBatchRL(model, unseen=unseen).fit(collect(model, n, seed=seed))
    values, actions, sweeps, evaluations = _plan_by_the_public_solvers(fbrl)
    assert (values == fbrl.values_).all() and (actions == fbrl.actions_).all()
    assert (sweeps, evaluations) == (fbrl.plan_iterations_, fbrl.plan_evaluations_)
    if name == "taxi_rainy":
        assert evaluations >= 1  # the warm start from an exact policy evaluation ran


@pytest.mark.parametrize(
    ("name", "unseen"),
    [
        ("taxi", "pessimistic"),
        ("taxi_rainy", "pessimistic"),
        ("hazard_grid", "pessimistic"),
        ("hazard_grid", "prior"),
    ],
)
def test_fitting_many_data_sets_at_once_is_fitting_each(name, unseen):
    """fit_many gives every data set what fit gives it: tables, matrices, values and actions, bit for bit."""
    model = load_model(name)
    data = [collect(model, n, seed=s, warn=False) for s, n in enumerate((1, 4, 12, 30))]
    many = FactoredBatchRL(model, unseen=unseen).fit_many(data)
    for d, m in zip(data, many):
        one = FactoredBatchRL(model, unseen=unseen).fit(d)
        for a in model.actions:
            for v in model.variable_names:
                assert np.array_equal(m.cpds_[a][v], one.cpds_[a][v]), (a, v)
            assert np.array_equal(m.reward_cpds_[a], one.reward_cpds_[a])
        for attr in ("rewards_", "unseen_", "values_", "actions_", "terminal_", "reward_"):
            x, y = getattr(m, attr), getattr(one, attr)
            assert x.dtype == y.dtype and np.array_equal(x, y), attr
        assert (m.plan_iterations_, m.plan_evaluations_) == (
            one.plan_iterations_,
            one.plan_evaluations_,
        )
        for P, Q in zip(m.transitions_, one.transitions_):
            assert np.array_equal(P.indptr, Q.indptr) and np.array_equal(P.indices, Q.indices)
            assert np.array_equal(P.data, Q.data)


def test_fitting_many_refuses_what_one_fit_refuses():
    model, data = four_variables_of_ten()
    assert len(FactoredBatchRL(model).fit_many([data, data])) == 2
    with pytest.raises(ConfigError, match=r"2e\+08 entries for 10000 states and 2 actions"):
        FactoredBatchRL(model, unseen="prior").fit_many([data, data])
