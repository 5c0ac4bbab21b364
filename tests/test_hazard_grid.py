"""The bundled hazard grid: its environment against a hand-written reference, and why `safe` exists."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import factored_reco.envs  # noqa: F401  (registers the id)
from factored_reco import load_model
from factored_reco.envs import dynamics_for
from factored_reco.envs.hazard_grid import ACTIONS, DEFAULT_LAYOUT, HAZARD_GRID_ID, HazardGrid
from factored_reco.exceptions import ConfigError


def reference_step(layout: str, row: int, col: int, goal: int, action: str):
    """One step by hand: (row', col', reward, terminated)."""
    grid = [list(r) for r in layout.split("/")]
    goals = sorted({c for r in grid for c in r} - set(".SH"))
    dr, dc = {"down": (1, 0), "up": (-1, 0), "right": (0, 1), "left": (0, -1)}[action]
    r2 = min(max(row + dr, 0), len(grid) - 1)
    c2 = min(max(col + dc, 0), len(grid[0]) - 1)
    if grid[r2][c2] == goals[goal]:
        return r2, c2, 20.0, True
    if grid[r2][c2] == "H":
        return r2, c2, -20.0, True
    return r2, c2, -1.0, False


@pytest.mark.parametrize("layout", [DEFAULT_LAYOUT, "S.H/.HA/B.C"], ids=["bundled", "three-goals"])
def test_P_equals_the_reference_in_every_state(layout):
    env = gym.make(HAZARD_GRID_ID, layout=layout)
    u = env.unwrapped
    grid = u.grid
    assert len(u.P) == grid.n_states
    for s in range(grid.n_states):
        r, c, g = grid.decode(s)
        for a, name in enumerate(ACTIONS):
            r2, c2, rew, term = reference_step(layout, r, c, g, name)
            assert u.P[s][a] == [(1.0, int(grid.encode(r2, c2, g)), rew, term)], (s, name)
    starts = [
        s
        for s in range(grid.n_states)
        if layout.split("/")[grid.decode(s)[0]][grid.decode(s)[1]] == "S"
    ]
    np.testing.assert_allclose(u.initial_state_distrib[starts], 1.0 / len(starts))
    assert u.initial_state_distrib.sum() == pytest.approx(1.0)


def test_env_passes_gymnasiums_checker_and_steps_like_P():
    env = gym.make(HAZARD_GRID_ID)
    check_env(env.unwrapped, skip_render_check=True)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    P = env.unwrapped.P
    for _ in range(200):
        a = int(rng.integers(4))
        ((_, s2, r, term),) = P[obs][a]
        obs, reward, terminated, truncated, _ = env.step(a)
        assert (obs, reward, terminated) == (s2, r, term)
        if terminated or truncated:
            obs, _ = env.reset()


def test_the_model_file_matches_the_environment():
    model = load_model("hazard_grid")
    dyn = dynamics_for(model)
    grid = HazardGrid()
    assert list(model.sizes) == [grid.height, grid.width, len(grid.goals)]
    assert model.actions == ACTIONS and model.variables[2].values == grid.goals
    assert dyn.max_episode_steps == 50
    # the DBN is right: row' and col' depend on row and col alone, whatever the goal
    r, c, g = grid.decode(np.arange(grid.n_states))
    r2, c2, _ = grid.decode(dyn.next_states[..., 0])
    for a in range(4):
        for var, nxt in (("row", r2[:, a]), ("col", c2[:, a])):
            parents = model.dbn.parents(var, model.actions[a])
            key = np.stack([{"row": r, "col": c, "goal": g}[p] for p in parents], axis=1)
            _, inverse = np.unique(key, axis=0, return_inverse=True)
            # one next value per parent assignment
            assert all(len(set(nxt[inverse.ravel() == k])) == 1 for k in range(inverse.max() + 1))


@pytest.mark.parametrize(
    ("layout", "match"),
    [
        ("SA/.", "must all have the same length"),
        ("S.x/..A", "unknown cell 'x'"),
        ("S../...", "no goal cell"),
        ("...A", "no start cell"),
        ("SA/.A", "goal 'A' must appear exactly once"),
    ],
    ids=["ragged", "cell", "no-goal", "no-start", "twice"],
)
def test_bad_layouts_are_refused(layout, match):
    with pytest.raises(ConfigError, match=match):
        HazardGrid(layout)
