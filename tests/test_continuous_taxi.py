"""The continuous taxi task (gymnasium's Taxi map), its expert, starts and collect."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import factored_reco.envs  # noqa: F401  (registers the ids)
from factored_reco import load_model
from factored_reco.cli import main
from factored_reco.continuous.collect import collect_continuous
from factored_reco.envs.continuous_taxi import (
    CONTINUOUS_TAXI_ID,
    ContinuousTaxiEnv,
    taxi_layout,
)
from factored_reco.exceptions import ConfigError
from factored_reco.experts import ContinuousTaxiExpert

EXPERT = "factored_reco.experts:ContinuousTaxiExpert"


def _crosses_wall(layout, a, b, n=200) -> bool:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return not layout.free(a + t * (np.asarray(b) - a)).all()


def test_the_layout_has_the_walls_and_stands_of_gymnasium_taxi():
    """Every east move of Taxi-v4 is blocked exactly where the segment between two cell centers meets a wall."""
    taxi = gym.make("Taxi-v4").unwrapped
    layout = taxi_layout()
    cell = layout.width / 5
    center = lambda r, c: np.array([(c + 0.5) * cell, (4 - r + 0.5) * cell])  # noqa: E731
    for (r, c), goal in zip(taxi.locs, layout.goals):
        np.testing.assert_allclose(center(r, c), goal)
    blocked = 0
    for r in range(5):
        for c in range(4):
            s = taxi.encode(r, c, 0, 1)
            _, nxt, _, _ = taxi.P[s][2][0]  # Taxi's action 2 is east
            stays = taxi.decode(nxt)[1] == c
            assert stays == _crosses_wall(layout, center(r, c), center(r, c + 1)), (r, c)
            blocked += stays
        for c in range(5):  # no wall between rows
            assert not _crosses_wall(layout, center(r, c), center(min(r + 1, 4), c))
    assert blocked == 6  # three walls, two rows each


def test_gymnasium_check_env_and_the_start_distributions():
    env = gym.make(CONTINUOUS_TAXI_ID)
    check_env(env.unwrapped, skip_render_check=True)
    mid = taxi_layout().height / 2
    same, anywhere = [], []
    for seed in range(200):
        obs, _ = env.reset(seed=seed)
        same.append((obs[1] < mid) == (obs[5] < mid))
        obs, _ = env.reset(seed=seed, options={"start": "anywhere"})
        anywhere.append((obs[1] < mid) == (obs[5] < mid))
    assert all(same)  # demonstrations: on the destination's north/south half
    assert 0.3 < np.mean(anywhere) < 0.7  # tests: anywhere
    with pytest.raises(ConfigError, match="options\\['start'\\] must be one of"):
        env.reset(seed=0, options={"start": "nowhere"})
    with pytest.raises(ConfigError, match="start must be one of"):
        ContinuousTaxiEnv(start="nowhere")


def test_collect_with_reset_options_and_the_cli(tmp_path, capsys):
    model = load_model("continuous_taxi")
    data, summary = collect_continuous(model, ContinuousTaxiExpert(), 6, seed=0)
    firsts = data.states[np.r_[True, data.episode[1:] != data.episode[:-1]]]
    assert np.all((firsts[:, 1] < 50) == (firsts[:, 5] < 50))
    assert summary.terminated == 6 and np.all(data.rewards[data.terminated] == 100.0)
    far, _ = collect_continuous(
        model, ContinuousTaxiExpert(), 40, seed=0, reset_options={"start": "anywhere"}
    )
    f0 = far.states[np.r_[True, far.episode[1:] != far.episode[:-1]]]
    assert not np.all((f0[:, 1] < 50) == (f0[:, 5] < 50))
    with pytest.raises(ConfigError, match="refuses the reset options"):
        collect_continuous(model, ContinuousTaxiExpert(), 1, reset_options={"start": "nowhere"})
    out = tmp_path / "taxi.npz"
    argv = ["collect", "continuous_taxi", "--expert", EXPERT, "--trajectories", "3"]
    assert main([*argv, "--reset-option", "start=anywhere", "-o", str(out)]) == 0
    assert "collected 3 trajectories" in capsys.readouterr().out and out.stat().st_size > 0
    assert main([*argv, "--reset-option", "start", "-o", str(out)]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert (
        main(["collect", "taxi", "--trajectories", "1", "--reset-option", "a=1", "-o", str(out)])
        == 2
    )
    assert "--reset-option is for models with continuous variables" in capsys.readouterr().err
