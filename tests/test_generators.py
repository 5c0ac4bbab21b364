"""Generated model files: write_grid_taxi's model file and data, read back by grid_taxi_from_model."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from factored_reco import Dataset, collect, load_model
from factored_reco.data.generators import grid_taxi_from_model, write_grid_taxi
from factored_reco.envs.grid_taxi import GRID_TAXI_ID


def test_model_file_round_trip_and_gymnasium_env(tmp_path):
    taxi = write_grid_taxi(
        tmp_path / "gt.toml", 6, 4, n_locations=3, slip=0.0, seed=7, trajectories=10
    )
    model = load_model(tmp_path / "gt.toml")
    assert model.content_hash == taxi.model().content_hash
    assert model.abstractions == {"xy": ("y", "x"), "xyp": ("y", "x", "passenger")}
    data = Dataset.load(tmp_path / "gt.npz", model)
    assert data.n_episodes == 10
    again = grid_taxi_from_model(model)
    assert np.array_equal(again.wall_east, taxi.wall_east) and again.locations == taxi.locations
    # the model names a registered gymnasium environment: the CLI's `collect` path works
    env = gym.make(model.env, **model.env_kwargs)
    assert env.unwrapped.taxi.n_states == taxi.n_states and GRID_TAXI_ID in model.env
    obs, _ = env.reset(seed=0)
    obs2, r, term, trunc, _ = env.step(0)
    assert 0 <= obs2 < taxi.n_states and r == -1.0
    expert_data = collect(model, 5, seed=0)  # OptimalExpert on the environment's P table
    assert int(expert_data.terminated.sum()) == 5
