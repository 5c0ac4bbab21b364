"""The taxi adapter and the vectorized rollouts against gymnasium's own Taxi-v4.

References are gymnasium's ``P`` table, ``decode`` and ``env.step`` (with its
``TimeLimit`` of 200 steps).
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from factored_reco import OptimalExpert
from factored_reco.envs.taxi import FactoredObservation, make_taxi, taxi_dynamics
from factored_reco.experiments.rollouts import (
    PolicyTable,
    counter_uniforms,
    episode_keys,
    rollout_tables,
)

RAINY = [pytest.param(False, id="deterministic"), pytest.param(True, id="rainy")]


@pytest.mark.parametrize("is_rainy", RAINY)
def test_tables_equal_gymnasium_P(is_rainy):
    env = gym.make("Taxi-v4", is_rainy=is_rainy)
    P = env.unwrapped.P
    dyn = taxi_dynamics(is_rainy)
    assert (dyn.n_states, dyn.n_actions) == (500, 6)
    for s in range(500):
        for a in range(6):
            outcomes = P[s][a]
            k = len(outcomes)
            assert dyn.probs[s, a, :k].tolist() == [o[0] for o in outcomes]
            assert dyn.next_states[s, a, :k].tolist() == [o[1] for o in outcomes]
            assert dyn.rewards[s, a, :k].tolist() == [o[2] for o in outcomes]
            assert dyn.terminated[s, a, :k].tolist() == [o[3] for o in outcomes]
            assert np.all(dyn.probs[s, a, k:] == 0.0)
    np.testing.assert_array_equal(dyn.initial, env.unwrapped.initial_state_distrib)
    assert dyn.deterministic is (not is_rainy)


def test_factored_observation_decodes_like_gymnasium():
    env = make_taxi()
    unwrapped = env.unwrapped
    for s in range(500):
        assert env.observation(s).tolist() == list(unwrapped.decode(s))


@pytest.mark.parametrize("is_rainy", RAINY)
def test_factored_observation_passes_check_env(is_rainy):
    env = make_taxi(is_rainy=is_rainy)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)


def test_factored_observation_refuses_another_state_count():
    with pytest.raises(ValueError, match="has 500 states"):
        FactoredObservation(gym.make("FrozenLake-v1"), "taxi")


def _gym_rollout(env, table: PolicyTable, start: int, actions_for=None):
    """Play one episode with env.step from ``start``; returns (return, requests, steps, terminated)."""
    env.reset(seed=0)
    env.unwrapped.s = int(start)
    s, total, requests, steps = int(start), 0.0, 0, 0
    while True:
        a = int(np.argmax(table.probs[s])) if actions_for is None else actions_for(s, steps)
        requests += bool(table.request[s])
        s, r, term, trunc, _ = env.step(a)
        total += r
        steps += 1
        if term or trunc:
            return total, requests, steps, term


def _random_deterministic_table(rng, expert_actions, p_random=0.3, p_request=0.2):
    """Mostly the expert, some random actions (so some episodes hit the cap), some requests."""
    acts = expert_actions.copy()
    rand = rng.random(500) < p_random
    acts[rand] = rng.integers(0, 6, size=rand.sum())
    request = rng.random(500) < p_request
    acts[request] = expert_actions[request]  # a request is answered by the expert
    return PolicyTable.from_actions(acts, 6, request)


def test_rollouts_equal_env_step_deterministic(rng):
    """Same policies, same starts: returns, request counts, lengths and ends equal env.step's."""
    dyn = taxi_dynamics()
    expert = OptimalExpert(dyn)
    tables = [PolicyTable.from_actions(expert.actions_, 6)] + [
        _random_deterministic_table(rng, expert.actions_) for _ in range(3)
    ]
    starts = np.tile(np.arange(0, 500, 7), len(tables))
    tix = np.repeat(np.arange(len(tables)), len(starts) // len(tables))
    out = rollout_tables(dyn, tables, starts, table_index=tix, keys=episode_keys(1, len(starts)))
    env = gym.make("Taxi-v4")  # TimeLimit(200)
    truncated = 0
    for i, (s0, t) in enumerate(zip(starts, tix)):
        ret, req, steps, term = _gym_rollout(env, tables[t], s0)
        assert (out.returns[i], out.requests[i], out.steps[i], out.terminated[i]) == (
            ret,
            req,
            steps,
            term,
        ), i
        truncated += not term
    assert truncated > 0  # the cap was exercised


def test_rollouts_follow_sampled_actions_like_env_step(rng):
    """A stochastic agent: replay the rollout's own counter-based action draws through env.step."""
    dyn = taxi_dynamics()
    probs = rng.dirichlet(np.ones(6) * 0.3, size=500)
    det = rng.random(500) < 0.5
    probs[det] = np.eye(6)[OptimalExpert(dyn).actions_][det]
    table = PolicyTable(probs, rng.random(500) < 0.1)
    starts = rng.integers(0, 500, size=40)
    keys = episode_keys(7, len(starts))
    out = rollout_tables(dyn, [table], starts, keys=keys, max_steps=200)
    cdf = np.cumsum(probs, axis=1)
    cdf /= cdf[:, -1:]
    env = gym.make("Taxi-v4")
    for i, s0 in enumerate(starts):

        def act(s, t, key=keys[i : i + 1]):
            if probs[s].max() >= 1.0:
                return int(np.argmax(probs[s]))
            u = counter_uniforms(key, t, 0)[0]
            return int(np.argmax(cdf[s] > u))

        assert (out.returns[i], out.requests[i], out.steps[i]) == _gym_rollout(env, table, s0, act)[
            :3
        ]


def test_rainy_rollout_replays_env_step_with_the_same_generator():
    """Rainy taxi: a one-episode rollout driven by a copy of the env's generator takes the same slips."""
    dyn = taxi_dynamics(is_rainy=True)
    expert = OptimalExpert(dyn)
    table = PolicyTable.from_actions(expert.actions_, 6)
    env = gym.make("Taxi-v4", is_rainy=True)
    lengths = set()
    for seed in range(40):
        s0, _ = env.reset(seed=seed)
        rng = copy.deepcopy(env.unwrapped.np_random)
        out = rollout_tables(dyn, [table], [s0], rng=rng)
        s, total, steps = s0, 0.0, 0
        while True:
            s, r, term, trunc, _ = env.step(int(expert.actions_[s]))
            total += r
            steps += 1
            if term or trunc:
                break
        assert (out.returns[0], out.steps[0], out.terminated[0]) == (total, steps, term), seed
        lengths.add(steps)
    assert len(lengths) > 3  # slips made the episodes differ


def test_rainy_rollout_distribution_matches_env_step():
    """Counter-based rainy rollouts: the mean return matches env.step's within 4 standard errors."""
    dyn = taxi_dynamics(is_rainy=True)
    expert = OptimalExpert(dyn)
    table = PolicyTable.from_actions(expert.actions_, 6)
    start = 123
    ours = rollout_tables(
        dyn, [table], np.full(20_000, start), keys=episode_keys(3, 20_000)
    ).returns
    env = gym.make("Taxi-v4", is_rainy=True)
    theirs = []
    env.reset(seed=11)
    for _ in range(2000):
        env.reset()
        env.unwrapped.s = start
        s, total = start, 0.0
        while True:
            s, r, term, trunc, _ = env.step(int(expert.actions_[s]))
            total += r
            if term or trunc:
                break
        theirs.append(total)
    theirs = np.array(theirs)
    se = np.sqrt(ours.var() / len(ours) + theirs.var() / len(theirs))
    assert abs(ours.mean() - theirs.mean()) < 4 * se
    assert ours.std() > 0


def test_counter_uniforms_look_uniform_and_independent():
    keys = episode_keys(0, 100_000)
    u0, u1, v0 = (
        counter_uniforms(keys, 0, 0),
        counter_uniforms(keys, 0, 1),
        counter_uniforms(keys, 1, 0),
    )
    for u in (u0, u1, v0):
        assert 0.0 <= u.min() and u.max() < 1.0
        counts = np.bincount((u * 10).astype(int), minlength=10)
        chi2 = ((counts - 10_000) ** 2 / 10_000).sum()
        assert chi2 < 40  # 9 degrees of freedom: p < 1e-5
    assert abs(np.corrcoef(u0, u1)[0, 1]) < 0.02 and abs(np.corrcoef(u0, v0)[0, 1]) < 0.02


def test_rollout_needs_one_source_of_randomness():
    dyn = taxi_dynamics()
    table = PolicyTable.from_actions(np.zeros(500, dtype=int), 6)
    with pytest.raises(ValueError, match="exactly one source"):
        rollout_tables(dyn, [table], [0])
    with pytest.raises(ValueError, match="REQUEST"):
        PolicyTable.from_actions(np.full(500, -1), 6)
