"""The optimal expert and expert data collection, against gymnasium's Taxi-v4 itself."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from factored_reco.baselines.expert import OptimalExpert, collect, dynamics_for
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.space import FactoredSpace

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


@pytest.mark.parametrize("start", ["reset", "uniform"])
def test_collect_follows_the_expert_and_the_true_dynamics(start):
    dyn = taxi_dynamics()
    expert = OptimalExpert(dyn)
    data = collect("taxi", 60, seed=3, start=start)
    space = FactoredSpace([5, 5, 5, 4])
    s, s2 = space.encode(data.states), space.encode(data.next_states)
    assert data.n_episodes == 60
    np.testing.assert_array_equal(data.actions, expert.actions_[s])
    np.testing.assert_array_equal(s2, dyn.next_states[s, data.actions, 0])
    np.testing.assert_array_equal(data.rewards, dyn.rewards[s, data.actions, 0])
    # every episode runs to its end, and each one's first state is a start state
    ends = np.flatnonzero(np.r_[data.episode[1:] != data.episode[:-1], True])
    assert data.terminated[ends].all() and data.terminated.sum() == 60
    firsts = s[np.r_[0, ends[:-1] + 1]]
    if start == "reset":
        assert (dyn.initial[firsts] > 0).all()
    else:
        assert (dyn.initial[firsts] == 0).any()  # e.g. passenger already in the taxi


def test_collect_is_reproducible():
    a, b = collect("taxi", 20, seed=5), collect("taxi", 20, seed=5)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.states[:10], collect("taxi", 20, seed=6).states[:10])


def test_dynamics_for_reads_the_models_environment():
    rainy = dynamics_for("taxi_rainy")
    assert not rainy.deterministic
    np.testing.assert_array_equal(rainy.probs, taxi_dynamics(True).probs)
