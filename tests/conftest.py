"""Shared fixtures: the bundled taxi models and expert data from gymnasium's Taxi-v4."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def taxi_model():
    from factored_reco import load_model

    return load_model("taxi")


@pytest.fixture(scope="session")
def rainy_model():
    from factored_reco import load_model

    return load_model("taxi_rainy")


@pytest.fixture(scope="session")
def taxi_data(taxi_model):
    """50 expert trajectories of gymnasium's Taxi-v4, seed 0."""
    from factored_reco import collect

    return collect(taxi_model, 50, seed=0)


@pytest.fixture(scope="session")
def rainy_data(rainy_model):
    """80 expert trajectories of Taxi-v4 with is_rainy=True, seed 0."""
    from factored_reco import collect

    return collect(rainy_model, 80, seed=0)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def saved_archives(taxi_model, taxi_data, rainy_model, rainy_data, tmp_path_factory):
    """A BFS solution (taxi, ``xy``), a value-iteration one (rainy taxi) and a RECO agent, saved."""
    from factored_reco import RecoAgent, RecoveryMDP
    from factored_reco.agents.persistence import save_agent, save_solution

    folder = tmp_path_factory.mktemp("saved")
    sol = RecoveryMDP.build(taxi_model, taxi_data, "xy").solve(0.95)
    vi = RecoveryMDP.build(rainy_model, rainy_data, "xy").solve(0.95)
    agent = RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=0)
    return {
        "sol": save_solution(sol, folder / "sol.npz"),
        "vi": save_solution(vi, folder / "vi.npz"),
        "agent": save_agent(agent, folder / "agent.npz"),
        "solution": sol,
    }
