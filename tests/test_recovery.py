"""Recovery MDPs against the brute-force ground MDP of Definition 1 (tests/reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, RecoveryMDP, load_model
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model.space import FactoredSpace
from factored_reco.recovery.mdp import REQUEST
from tests.reference import bfs_distances, dense_recovery_mdp, dense_value_iteration, ground_states


def random_domain(seed: int, stochastic: bool):
    """A random tabular model, an abstraction and random expert-like data."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 5))
    sizes = rng.integers(2, 5, size=k)
    n_actions = int(rng.integers(2, 5))
    names = [f"v{i}" for i in range(k)]
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": int(s)} for n, s in zip(names, sizes)},
            "actions": {"names": [f"a{i}" for i in range(n_actions)]},
            "dbn": {"default": {n: [n] for n in names}},
        }
    )
    keep = sorted(rng.choice(k, size=int(rng.integers(1, k)), replace=False).tolist())
    T = int(rng.integers(1, 3 * int(np.prod(sizes[keep])) + 2))
    states = np.stack([rng.integers(0, s, size=T) for s in sizes], axis=1)
    actions = rng.integers(0, n_actions, size=T)
    next_states = states.copy()
    # abstract dynamics: a random function of (s_bar, a) (deterministic), or a
    # random choice among a few outcomes (stochastic); other variables random too
    table = {}
    for t in range(T):
        key = (tuple(states[t, keep]), int(actions[t]))
        if key not in table or stochastic:
            options = table.setdefault(key, [])
            if not options or (stochastic and rng.random() < 0.5):
                options.append(tuple(int(rng.integers(0, sizes[i])) for i in keep))
        choice = table[key][int(rng.integers(len(table[key])))] if stochastic else table[key][0]
        next_states[t, keep] = choice
    rest = [i for i in range(k) if i not in keep]
    for i in rest:
        next_states[:, i] = rng.integers(0, sizes[i], size=T)
    data = Dataset(model, states, actions, next_states)
    return model, [names[i] for i in keep], keep, data


def brute_force(model, data, keep, gamma):
    P, R, goal = dense_recovery_mdp(
        model.sizes, model.n_actions, keep, data.states, data.actions, data.next_states
    )
    V = dense_value_iteration(P, R, gamma)[:-1]
    return P, V, goal


def ground_order(sol, model):
    """Values/distances/policy indexed by ground id (itertools order = mixed radix)."""
    states = np.array(ground_states(model.sizes))
    return (
        states,
        sol.value(states),
        sol.steps_to_data(states),
        sol.policy(states),
        sol.recoverable(states),
    )


@pytest.mark.parametrize("stochastic", [False, True], ids=["deterministic", "stochastic"])
@pytest.mark.parametrize("seed", range(25))
def test_random_domains_match_brute_force(seed, stochastic):
    model, names, keep, data = random_domain(seed, stochastic)
    gamma = 0.9
    mdp = RecoveryMDP.build(model, data, names)
    sol = mdp.solve(gamma)
    P, V_ref, goal = brute_force(model, data, keep, gamma)
    states, V, dist, pol, rec = ground_order(sol, model)
    np.testing.assert_allclose(V, V_ref, atol=1e-9, rtol=0)
    d_ref = bfs_distances(P, goal)
    np.testing.assert_array_equal(dist, d_ref)
    np.testing.assert_array_equal(rec, (d_ref > 0))
    assert ((V_ref > 1e-300) == (d_ref >= 0)).all()
    # the policy is greedy w.r.t. the reference values on S_P
    Q = 0.9 * np.einsum("aij,j->ai", P[:, :-1, :], np.append(V_ref, 0.0))
    on_sp = np.flatnonzero(rec)
    np.testing.assert_allclose(Q[pol[on_sp], on_sp], V_ref[on_sp], atol=1e-9)
    assert (pol[~rec] == REQUEST).all()


@pytest.mark.parametrize("seed", range(10))
def test_deterministic_values_are_gamma_to_the_distance(seed):
    model, names, keep, data = random_domain(seed, stochastic=False)
    sol = RecoveryMDP.build(model, data, names).solve(0.95)
    assert sol.method == "bfs"
    P, R, goal = dense_recovery_mdp(
        model.sizes, model.n_actions, keep, data.states, data.actions, data.next_states
    )
    d = bfs_distances(P, goal)
    states = np.array(ground_states(model.sizes))
    expected = np.where(d >= 0, 0.95 ** np.maximum(d, 0), 0.0)
    np.testing.assert_allclose(sol.value(states), expected, rtol=1e-12, atol=0)
    # value iteration on the same MDP agrees with the exact BFS solution
    vi = RecoveryMDP.build(model, data, names).solve(0.95, method="vi")
    np.testing.assert_allclose(vi.value(states), expected, atol=1e-9)
    np.testing.assert_array_equal(vi.policy(states), sol.policy(states))


@pytest.mark.parametrize("abstraction", ["y", "xy", "xyp"])
def test_taxi_matches_brute_force(taxi_model, taxi_data, abstraction):
    keep = [taxi_model.variable_index(v) for v in taxi_model.abstraction(abstraction)]
    sol = RecoveryMDP.build(taxi_model, taxi_data, abstraction).solve(0.95)
    P, V_ref, goal = brute_force(taxi_model, taxi_data, keep, 0.95)
    states, V, dist, _, rec = ground_order(sol, taxi_model)
    np.testing.assert_allclose(V, V_ref, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(rec, bfs_distances(P, goal) > 0)


@pytest.mark.parametrize("abstraction", ["xy", "xyp"])
def test_rainy_taxi_matches_brute_force(rainy_model, rainy_data, abstraction):
    keep = [rainy_model.variable_index(v) for v in rainy_model.abstraction(abstraction)]
    mdp = RecoveryMDP.build(rainy_model, rainy_data, abstraction)
    assert not mdp.deterministic
    sol = mdp.solve(0.95)
    assert sol.method == "vi"
    P, V_ref, goal = brute_force(rainy_model, rainy_data, keep, 0.95)
    _, V, dist, _, rec = ground_order(sol, rainy_model)
    np.testing.assert_allclose(V, V_ref, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(rec, bfs_distances(P, goal) > 0)


def test_probabilities_are_pooled_maximum_likelihood(taxi_model):
    # (y=0, x=0) east seen 3 times in two contexts: twice to x=1, once to x=0
    s = [[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 2, 3]]
    s2 = [[0, 1, 0, 1], [0, 0, 0, 1], [0, 1, 2, 3]]
    mdp = RecoveryMDP.build(taxi_model, Dataset(taxi_model, s, [2, 2, 2], s2), "xy")
    P = mdp.transitions[2].toarray()
    assert P[0, 1] == pytest.approx(2 / 3) and P[0, 0] == pytest.approx(1 / 3)
    np.testing.assert_allclose(P.sum(axis=1)[[0]], [1.0])
    assert P.sum() == pytest.approx(1.0)  # rows of unseen (s_bar, a) are empty: they lead to z
    assert not mdp.deterministic


def test_rows_are_stochastic_or_empty(rainy_model, rainy_data):
    mdp = RecoveryMDP.build(rainy_model, rainy_data, "xyp")
    for P in mdp.transitions:
        sums = np.asarray(P.sum(axis=1)).ravel()
        assert np.all((np.abs(sums - 1) < 1e-12) | (sums == 0))


def recovery_reaches_data_in_gymnasium(model, data, abstraction, is_rainy):
    """Follow pi_O from every state of S_P in gymnasium's own Taxi and check S_D is reached.

    Deterministic taxi: the real environment must reach S_D, step by step. Rainy taxi:
    S_D must be reachable with positive probability under pi_O in the true P.
    """
    import gymnasium as gym

    env = gym.make("Taxi-v4", is_rainy=is_rainy).unwrapped
    space = FactoredSpace(model.sizes)
    sol = RecoveryMDP.build(model, data, abstraction).solve(0.95)
    all_ids = np.arange(space.n)
    states = space.decode(all_ids)
    in_sp = sol.recoverable(states)
    in_sd = data.contains_ids(all_ids)
    policy = sol.policy(states)
    assert in_sp.any()
    if not is_rainy:
        for s0 in np.flatnonzero(in_sp):
            s, steps = int(s0), 0
            while not in_sd[s]:
                a = int(policy[s])
                assert a != REQUEST, f"left S_P at {model.format_state(space.decode(s))}"
                ((p, s, _r, _t),) = env.P[s][a]
                steps += 1
                assert steps <= sol.steps_to_data(states[s0])[0]
        return
    # rainy: positive-probability reachability of S_D under pi_O in the true dynamics
    reach = in_sd.copy()
    changed = True
    while changed:
        changed = False
        for s in np.flatnonzero(in_sp & ~reach):
            if any(reach[s2] for p, s2, _r, _t in env.P[int(s)][int(policy[s])] if p > 0):
                reach[s] = True
                changed = True
    assert reach[in_sp].all()


@pytest.mark.parametrize("abstraction", ["y", "xy", "xyp"])
def test_recoverable_states_reach_the_data_in_gymnasium_taxi(taxi_model, taxi_data, abstraction):
    recovery_reaches_data_in_gymnasium(taxi_model, taxi_data, abstraction, is_rainy=False)


@pytest.mark.parametrize("abstraction", ["xy", "xyp"])
def test_recoverable_states_reach_the_data_in_rainy_taxi(rainy_model, rainy_data, abstraction):
    recovery_reaches_data_in_gymnasium(rainy_model, rainy_data, abstraction, is_rainy=True)


def test_policy_ties_prefer_the_expert_action(taxi_model):
    # from (y=1, x=1) both north and west lead one step from data states; the
    # expert took west from (1, 1) more often, so recovery prefers west
    s = [[0, 1, 0, 1], [1, 0, 0, 1], [1, 1, 2, 2], [1, 1, 2, 2], [1, 1, 3, 3]]
    a = [0, 2, 3, 3, 1]
    s2 = [[1, 1, 0, 1], [1, 1, 0, 1], [1, 0, 2, 2], [1, 0, 2, 2], [0, 1, 3, 3]]
    data = Dataset(taxi_model, s, a, s2)
    sol = RecoveryMDP.build(taxi_model, data, "xy").solve()
    # context (passenger R, destination G): (0,1) and (1,0) are data states
    assert sol.policy([[1, 1, 0, 1]])[0] == taxi_model.action_index("west")
    # with counts tied, the lowest action index wins (north=1 < west=3)
    data2 = Dataset(
        taxi_model, s[:2] + s[2:3] + s[4:], a[:2] + a[2:3] + a[4:], s2[:2] + s2[2:3] + s2[4:]
    )
    sol2 = RecoveryMDP.build(taxi_model, data2, "xy").solve()
    assert sol2.policy([[1, 1, 0, 1]])[0] == taxi_model.action_index("north")


def test_solution_tables_by_ground_id(taxi_model, taxi_data):
    sol = RecoveryMDP.build(taxi_model, taxi_data, "xy").solve()
    space = FactoredSpace(taxi_model.sizes)
    np.testing.assert_array_equal(sol.by_ground_id("values"), sol.value(space.all_states()))
    assert sol.n_recoverable + sol.n_unrecoverable + taxi_data.n_visited == taxi_model.n_states


def test_relevant_actions_of_xy_are_the_moves(taxi_model, taxi_data):
    mdp = RecoveryMDP.build(taxi_model, taxi_data, "xy")
    assert [taxi_model.actions[a] for a in mdp.relevant_actions()] == [
        "south",
        "north",
        "east",
        "west",
    ]


def test_bad_arguments(taxi_model, taxi_data, rainy_data):
    mdp = RecoveryMDP.build(taxi_model, taxi_data, "xy")
    with pytest.raises(ConfigError, match=r"gamma must be a number in \(0, 1\); got float 1.0"):
        mdp.solve(1.0)
    with pytest.raises(ConfigError, match="method must be one of auto, bfs, vi; got 'fast'"):
        mdp.solve(method="fast")
    with pytest.raises(ConfigError, match="needs deterministic abstract data"):
        RecoveryMDP.build(load_model("taxi_rainy"), rainy_data, "xy").solve(method="bfs")
    with pytest.raises(DatasetError, match="belongs to model 'taxi_rainy'"):
        RecoveryMDP.build(taxi_model, rainy_data, "xy")
