"""The experts (factored_reco.experts) against gymnasium's environments and brute-force references."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from factored_reco import NavigationExpert, OptimalExpert
from factored_reco.data.collection import collect_grid_taxi, rollout_navigation
from factored_reco.envs.continuous_taxi import taxi_params
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.navigation import OUTCOME_GOAL, NavigationParams, sample_starts
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.experts import ContinuousTaxiExpert, ShortestPathExpert

PARAMS = NavigationParams()

RAINY = [pytest.param(False, id="deterministic"), pytest.param(True, id="rainy")]


def dense_optimal_values(P: dict, n_states: int, n_actions: int, gamma: float, tol: float = 1e-13):
    """Value iteration on gymnasium's P dict as dense arrays (terminal outcomes end the episode)."""
    T = np.zeros((n_actions, n_states, n_states))
    R = np.zeros((n_actions, n_states))
    for s in range(n_states):
        for a in range(n_actions):
            for p, s2, r, done in P[s][a]:
                R[a, s] += p * r
                if not done:
                    T[a, s, s2] += p
    V = np.zeros(n_states)
    while True:
        Q = R + gamma * T @ V
        new = Q.max(axis=0)
        if np.max(np.abs(new - V)) < tol:
            return new, R + gamma * T @ new
        V = new


@pytest.mark.parametrize("is_rainy", RAINY)
def test_optimal_values_match_dense_value_iteration(is_rainy):
    env = gym.make("Taxi-v4", is_rainy=is_rainy)
    V, Q = dense_optimal_values(env.unwrapped.P, 500, 6, 0.99)
    expert = OptimalExpert(taxi_dynamics(is_rainy), gamma=0.99)
    np.testing.assert_allclose(expert.values_, V, atol=1e-7)
    # the greedy action is optimal in every state
    chosen = Q[expert.actions_, np.arange(500)]
    np.testing.assert_allclose(chosen, Q.max(axis=0), atol=1e-7)


def test_expert_reaches_the_goal_from_every_state_within_200_steps():
    """Played through gymnasium's env.step from each of the 500 states, the expert delivers."""
    expert = OptimalExpert(taxi_dynamics())
    env = gym.make("Taxi-v4")
    returns = np.zeros(500)
    for s0 in range(500):
        env.reset(seed=s0)
        env.unwrapped.s = s0
        s, total = s0, 0.0
        while True:
            s, r, term, trunc, _ = env.step(int(expert.actions_[s]))
            total += r
            if term or trunc:
                break
        assert term and r == 20, s0
        returns[s0] = total
    # mean optimal return over gymnasium's reset distribution (300 start states, uniform)
    initial = env.unwrapped.initial_state_distrib
    assert np.count_nonzero(initial) == 300
    assert float(returns @ initial) == pytest.approx(7.93, abs=1e-9)
    # undiscounted optimality too: its episode length (21 - return) is the
    # fewest steps to a successful dropoff, found by BFS over gymnasium's P
    P = env.unwrapped.P
    dist = {}
    frontier = [s for s in range(500) for a in range(6) if P[s][a][0][3]]
    for s in frontier:
        dist[s] = 1
    depth = 1
    while frontier:
        depth += 1
        nxt = []
        for s in range(500):
            if s not in dist and any(
                P[s][a][0][1] in frontier and not P[s][a][0][3] for a in range(6)
            ):
                dist[s] = depth
                nxt.append(s)
        frontier = set(nxt)
    assert [21 - returns[s] for s in range(500)] == [dist[s] for s in range(500)]


def test_mean_reset_return_matches_gymnasium_episodes():
    """Episodes started by env.reset(seed=...) average to the exact expectation 7.93."""
    expert = OptimalExpert(taxi_dynamics())
    env = gym.make("Taxi-v4")
    totals = []
    for seed in range(400):
        s, _ = env.reset(seed=seed)
        total = 0.0
        while True:
            s, r, term, trunc, _ = env.step(int(expert.actions_[s]))
            total += r
            if term or trunc:
                break
        totals.append(total)
    totals = np.array(totals)
    assert abs(totals.mean() - 7.93) < 4 * totals.std() / np.sqrt(len(totals))


def test_shortest_path_expert_is_optimal_in_taxi():
    expert = OptimalExpert(taxi_dynamics())  # value iteration on gymnasium's P, gamma 0.99
    ours = ShortestPathExpert(GridTaxi.standard()).act_ids(np.arange(500))
    np.testing.assert_array_equal(ours, expert.actions_)


def test_expert_delivers_on_shortest_paths():
    taxi = GridTaxi.random(12, 9, 6, 4, wall_density=0.4, seed=5)
    data = collect_grid_taxi(taxi, 40, seed=1)
    assert data.n_episodes == 40 and int(data.terminated.sum()) == 40
    assert (data.rewards[data.terminated] == 20).all()
    assert not (data.rewards == -10).any()  # never a wrong pickup or drop-off
    first = data.states[np.r_[0, np.flatnonzero(np.diff(data.episode)) + 1]]
    dist = taxi.location_distances
    cell = first[:, 0] * taxi.width + first[:, 1]
    shortest = dist[first[:, 2], cell] + dist[first[:, 3], taxi.location_cells[first[:, 2]]] + 2
    np.testing.assert_array_equal(np.bincount(data.episode), shortest)
    again = collect_grid_taxi(taxi, 40, seed=1)
    assert np.array_equal(again.states, data.states) and np.array_equal(again.actions, data.actions)


def test_expert_solves_the_task_from_anywhere():
    """The planner reaches the goal from every one of 500 random starts (both halves)."""
    expert = NavigationExpert()
    batch = rollout_navigation(
        PARAMS, expert, sample_starts(PARAMS, 500, seed=11, start="anywhere")
    )
    assert batch.success_rate == 1.0
    assert batch.returns.min() > 50.0  # well under 50 steps everywhere


def test_the_expert_reaches_the_destination_from_anywhere():
    params = taxi_params()
    batch = rollout_navigation(
        params, ContinuousTaxiExpert(), sample_starts(params, 300, 7, "anywhere")
    )
    assert np.all(batch.outcomes == OUTCOME_GOAL)
    assert ContinuousTaxiExpert()(sample_starts(params, 1, 0)[0]) in range(4)


def test_every_expert_reports_its_parameters():
    """``get_params`` (read from ``__init__``'s signature) works on every expert class."""
    dyn = taxi_dynamics()
    assert OptimalExpert(dyn, gamma=0.9, tol=1e-8).get_params() == {
        "dynamics": dyn,
        "gamma": 0.9,
        "tol": 1e-8,
    }
    taxi = GridTaxi.standard()
    assert ShortestPathExpert(taxi).get_params() == {"taxi": taxi}
    nav = NavigationExpert(PARAMS, depth=2).get_params()
    assert nav["depth"] == 2 and nav["params"] is PARAMS
