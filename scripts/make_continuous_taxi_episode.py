"""Draw docs/img/continuous_taxi_episode.png: one test episode of RECO on the continuous taxi.

Usage (from the repository root)::

    .venv/bin/python scripts/make_continuous_taxi_episode.py [N_TRAJECTORIES] [TRIAL]

It refits trial ``TRIAL`` (default 0) at ``N_TRAJECTORIES`` (default 200) of
the configuration documented in docs/continuous_taxi.md (the same data and
learner seeds as ``factored-reco experiment continuous_taxi ...``, through
:func:`factored_reco.experiments.continuous.fit_task`), runs RECO and
Imitation from 300 starts anywhere on the map, and draws the episode that
shows recovery best (RECO reaches the stand where Imitation, from the same
start, does not; the most recovery steps) over the demonstrations. About a
minute on one core.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from factored_reco.continuous.agent import RECOVERY
from factored_reco.data.collection import rollout_navigation
from factored_reco.envs.continuous_taxi import taxi_params
from factored_reco.envs.navigation import OUTCOME_GOAL, sample_starts
from factored_reco.experiments.continuous import ContinuousConfig, fit_task
from factored_reco.experiments.navigation import episode_record, plot_episode

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "img" / "continuous_taxi_episode.png"

CONFIG = ContinuousConfig(
    model="continuous_taxi",
    expert="factored_reco.experts:ContinuousTaxiExpert",
    test_start="reset",
    test_reset_options="start=anywhere",
    abstractions=("xyv",),
)


def main(n: int = 200, trial: int = 0) -> Path:
    fit = fit_task(CONFIG.validate().to_dict(), n, trial)
    data, reco, imitation = fit["data"], fit["agents"]["reco_xyv"], fit["agents"]["imitation"]
    params = taxi_params()
    starts = sample_starts(params, 300, seed=12345, start="anywhere")
    batch = rollout_navigation(params, reco, starts)
    imit_all = rollout_navigation(params, imitation, starts)
    n_rec = np.bincount(batch.episode[batch.sources == RECOVERY], minlength=len(starts))
    win = (batch.outcomes == OUTCOME_GOAL) & (imit_all.outcomes != OUTCOME_GOAL)
    score = 4.0 * (win & (n_rec > 0)) + n_rec / (n_rec.max() + 1.0)
    e = int(np.argmax(score))
    imit = rollout_navigation(params, imitation, starts[e : e + 1])
    print(
        f"{n} trajectories, trial {trial}: RECO reaches the stand from {np.mean(batch.outcomes == OUTCOME_GOAL):.0%} "
        f"of 300 starts anywhere, Imitation from {np.mean(imit_all.outcomes == OUTCOME_GOAL):.0%}; "
        f"episode {e}: {int(n_rec[e])} recovery steps"
    )
    trace = episode_record("reco_xyv", n, trial, e, data, batch, imit, params.layout)
    trace["split"] = "y"
    return plot_episode(trace, OUT)


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:]]
    print(f"wrote {main(*args)}")
