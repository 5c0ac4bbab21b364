"""The navigation environment: hand-computed steps, walls, goals, penalties, starts, check_env, the expert."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from factored_reco import load_model
from factored_reco.envs.navigation import (
    ACTIONS,
    OUTCOME_CRASH,
    OUTCOME_GOAL,
    OUTCOME_RUNNING,
    OUTCOME_TIMEOUT,
    NavigationEnv,
    NavigationLayout,
    NavigationParams,
    navigation_step,
    sample_starts,
)
from factored_reco.exceptions import ConfigError

N, S, W, E = (ACTIONS.index(a) for a in ("north", "south", "west", "east"))
PARAMS = NavigationParams()
GOAL = (45.0, 48.0)  # a goal far from the hand-computed moves


def state(x, y, dx=0.0, dy=0.0, goal=GOAL):
    return np.array([[x, y, dx, dy, goal[0], goal[1]]])


def test_acceleration_and_decay_by_hand():
    """dx' = 0.5 dx + 2 (east), x' = x + dx'; the other axis decays."""
    s = state(10.0, 10.0)
    expected = [
        ((12.0, 10.0), (2.0, 0.0)),
        ((15.0, 10.0), (3.0, 0.0)),
        ((16.5, 12.0), (1.5, 2.0)),
        ((17.25, 11.0), (0.75, -1.0)),
        ((15.625, 10.5), (-1.625, -0.5)),
    ]
    for a, (pos, vel) in zip((E, E, N, S, W), expected):
        s, r, out = navigation_step(PARAMS, s, [a])
        np.testing.assert_allclose(s[0, :2], pos)
        np.testing.assert_allclose(s[0, 2:4], vel)
        assert r[0] == -1.0 and out[0] == OUTCOME_RUNNING
        assert tuple(s[0, 4:]) == GOAL


def test_speed_stays_below_bound():
    """|dx|, |dy| < accel / (1 - decay) = 4 from rest under any actions (the model file's bounds)."""
    rng = np.random.default_rng(0)
    s = np.repeat(state(30.0, 30.0), 200, axis=0)
    model = load_model("navigation")
    for _ in range(30):
        s[:, :2] = 30.0  # keep the point in the open to watch the velocity alone
        s, _, _ = navigation_step(PARAMS, s, rng.integers(4, size=len(s)))
        assert np.all(np.abs(s[:, 2:4]) < PARAMS.max_speed)
    np.testing.assert_array_equal(model.lows, PARAMS.lows)
    np.testing.assert_array_equal(model.highs, PARAMS.highs)
    np.testing.assert_array_equal(model.weights, [1.0, 1.0, 0.1, 0.1, 10.0, 10.0])


def test_wall_stops_the_move_where_it_enters():
    """Left bar is [6, 24] x [28, 32]: from y = 25 at dy = 4 north, dy' = 4 reaches 29 -> crash at y = 28."""
    nxt, r, out = navigation_step(PARAMS, state(20.0, 25.0, 0.0, 4.0), [N])
    assert out[0] == OUTCOME_CRASH and r[0] == PARAMS.crash_reward == -100.0
    np.testing.assert_allclose(nxt[0, :2], [20.0, 28.0])
    # a move that passes through the corner region diagonally is caught too (segment test, not end point)
    nxt, r, out = navigation_step(PARAMS, state(4.5, 26.5, 3.0, 3.0), [E])
    assert out[0] == OUTCOME_CRASH


def test_border_is_a_wall():
    nxt, r, out = navigation_step(PARAMS, state(1.0, 5.0, -4.0, 0.0), [W])
    assert out[0] == OUTCOME_CRASH and r[0] == -100.0
    np.testing.assert_allclose(nxt[0, :2], [0.0, 5.0])
    nxt, _, out = navigation_step(PARAMS, state(30.0, 58.0, 0.0, 4.0), [N])
    assert out[0] == OUTCOME_CRASH and nxt[0, 1] == 60.0


def test_goal_reached_when_the_move_passes_within_the_radius():
    goal = PARAMS.layout.goals[1]  # (15, 12), radius 2
    nxt, r, out = navigation_step(PARAMS, state(10.0, 12.0, 4.0, 0.0, goal), [E])
    assert out[0] == OUTCOME_GOAL and r[0] == 100.0
    # passing by at distance 2.5 is not reaching it
    _, r, out = navigation_step(PARAMS, state(10.0, 14.5, 4.0, 0.0, goal), [E])
    assert out[0] == OUTCOME_RUNNING and r[0] == -1.0
    # a move that jumps over the goal (start before, end after) still reaches it
    _, r, out = navigation_step(PARAMS, state(12.0, 12.0, 4.0, 0.0, goal), [E])
    assert out[0] == OUTCOME_GOAL


def test_whichever_comes_first_goal_or_wall():
    layout = NavigationLayout(
        width=40.0,
        height=40.0,
        walls=((20.0, 0.0, 22.0, 40.0),),
        goals=((17.0, 10.0), (25.0, 10.0)),
    )
    p = NavigationParams(layout=layout, accel=4.0, decay=0.5)  # speed up to 8
    _, r, out = navigation_step(p, state(12.0, 10.0, 8.0, 0.0, (17.0, 10.0)), [E])
    assert out[0] == OUTCOME_GOAL and r[0] == 100.0  # goal at t = 3/8, wall at t = 1
    nxt, r, out = navigation_step(p, state(14.0, 10.0, 8.0, 0.0, (25.0, 10.0)), [E])
    assert out[0] == OUTCOME_CRASH and nxt[0, 0] == 20.0  # the wall hides the goal behind it


def test_env_step_limit_gives_the_timeout_penalty():
    p = NavigationParams(max_steps=3)
    env = NavigationEnv(p)
    env.reset(seed=0, options={"state": [30.0, 45.0, 0.0, 0.0, 15.0, 12.0]})
    rewards, ends = [], []
    for a in (N, S, N):
        _, r, term, trunc, info = env.step(a)
        rewards.append(r)
        ends.append((term, trunc, info["outcome"]))
    assert rewards == [-1.0, -1.0, -100.0]
    assert ends[-1] == (False, True, OUTCOME_TIMEOUT)
    assert ends[0] == (False, False, OUTCOME_RUNNING)


def test_env_agrees_with_vectorized_step(rng):
    env = NavigationEnv(start="anywhere")
    obs, _ = env.reset(seed=3)
    s = obs[None, :].copy()
    for _ in range(40):
        a = int(rng.integers(4))
        obs, r, term, trunc, info = env.step(a)
        s2, r2, out = navigation_step(env.params, s, [a])
        np.testing.assert_array_equal(obs, s2[0])
        assert r == r2[0] and term == (out[0] != OUTCOME_RUNNING)
        if term or trunc:
            break
        s = s2


@pytest.mark.parametrize("start", ["anywhere", "goal_half"], ids=["anywhere", "goal_half"])
def test_check_env(start):
    check_env(NavigationEnv(start=start), skip_render_check=True)


def test_starts_on_the_goals_half_and_in_free_space():
    s = sample_starts(PARAMS, 2000, seed=0, start="goal_half")
    half = PARAMS.layout.width / 2
    assert np.all((s[:, 0] < half) == (s[:, 4] < half))
    assert PARAMS.layout.free(s[:, :2], PARAMS.start_margin).all()
    assert np.all(s[:, 2:4] == 0.0)
    goals = PARAMS.layout.goal_array
    counts = np.array([np.sum(np.all(s[:, 4:] == g, axis=1)) for g in goals])
    assert counts.sum() == 2000 and counts.min() > 400  # uniform over the 4 goals
    anywhere = sample_starts(PARAMS, 2000, seed=0, start="anywhere")
    wrong = (anywhere[:, 0] < half) != (anywhere[:, 4] < half)
    assert 0.4 < wrong.mean() < 0.6  # test starts put half the episodes on the undemonstrated side
    north_south = sample_starts(PARAMS, 2000, seed=0, start="goal_half_y")
    mid = PARAMS.layout.height / 2
    assert np.all((north_south[:, 1] < mid) == (north_south[:, 5] < mid))
    assert PARAMS.layout.free(north_south[:, :2], PARAMS.start_margin).all()
    with pytest.raises(ConfigError, match="start must be one of anywhere, goal_half, goal_half_y"):
        sample_starts(PARAMS, 1, start="left")


def test_bad_layouts_are_rejected():
    with pytest.raises(ConfigError, match="must lie in free space"):
        NavigationLayout(goals=((15.0, 30.0),))  # inside the left bar
    with pytest.raises(ConfigError, match="x0 < x1"):
        NavigationLayout(walls=((5.0, 5.0, 1.0, 9.0),))
    with pytest.raises(ConfigError, match="decay must be in"):
        NavigationParams(decay=1.0)
