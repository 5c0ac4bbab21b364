"""Benchmark: the full taxi grid (Figure 4) against a plain gymnasium ``env.step`` loop.

Measures, on this machine:

1. the wall time of the full default grid of ``factored-reco experiment taxi``
   (8 agents x 10 data sizes x 200 trials x 100 test episodes) with
   ``--n-jobs`` workers (default 2), through the vectorized rollouts;
2. the same work done the plain way: for every cell, the agents are fitted
   (the same core objects) and every test episode is played with
   ``env.step`` and per-state ``agent.act`` calls, requests answered by a
   :class:`~factored_reco.agents.supervisors.Supervisor`. This loop is timed on a subset
   (one trial per data size, ``--loop-episodes`` episodes per agent) and
   extrapolated linearly to the full grid (fitting time x trials, episode time
   x trials x episodes / loop-episodes), on one core; the report divides it by
   the number of workers too, for a like-for-like ratio.

Run: ``.venv/bin/python benchmarks/bench_taxi.py [--n-jobs 2] [--trials 200]``
(``make bench`` calls it after ``bench_recovery.py``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from factored_reco.experiments import tabular as TB  # noqa: E402
from factored_reco.experiments import taxi as T  # noqa: E402
from factored_reco.experiments._tabular_agents import fbrl_class  # noqa: E402


def plain_loop_subset(cfg: T.TaxiConfig, episodes: int) -> tuple[float, float, int]:
    """Fit and play one trial per data size the plain way; returns (fit seconds, episode seconds, steps)."""
    from factored_reco.agents.imitation import ImitationPolicy
    from factored_reco.agents.reco import RecoAgent
    from factored_reco.agents.supervisors import SupervisedPolicy, Supervisor
    from factored_reco.baselines.nearest_neighbor import NearestNeighborPolicy

    model, dyn, expert, _, _ = TB._context(cfg.model)
    expert.bind(model)
    env = gym.make("Taxi-v4", **model.env_kwargs)
    fit_time = play_time = 0.0
    steps = 0
    for n in cfg.trajectories:
        data, starts, _ = T.cell_inputs(cfg, n, 0)
        t0 = time.perf_counter()
        agents = {
            "expert": expert,
            "imitation": ImitationPolicy(seed=0).fit(data),
            "nearest_neighbor": NearestNeighborPolicy(model, cfg.nn_abstraction, seed=0).fit(data),
        }
        if "factored_batch_rl" in cfg.agents:
            agents["factored_batch_rl"] = fbrl_class()(model).fit(data)
        for a in cfg.abstractions:
            agents[f"reco_{a}"] = RecoAgent(model, data, [a], gamma=cfg.gamma_o, seed=0)
        agents["reco_dynamic"] = RecoAgent(
            model, data, list(cfg.abstractions), gamma=cfg.gamma_o, seed=0
        )
        fit_time += time.perf_counter() - t0
        t0 = time.perf_counter()
        for agent in agents.values():
            policy = SupervisedPolicy(agent, Supervisor(expert))
            for e in range(episodes):
                obs, _ = env.reset(seed=int(starts[e]))
                env.unwrapped.s = int(starts[e])
                s = int(starts[e])
                while True:
                    a = int(policy.act_batch(data.space.decode(np.array([s])), episodes=e)[0])
                    s, _, term, trunc, _ = env.step(a)
                    steps += 1
                    if term or trunc:
                        break
        play_time += time.perf_counter() - t0
    return fit_time, play_time, steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-jobs", type=int, default=2)
    p.add_argument(
        "--trials", type=int, default=200, help="trials of the grid (default: the paper's 200)"
    )
    p.add_argument(
        "--loop-episodes",
        type=int,
        default=10,
        help="episodes per agent and size in the env.step subset",
    )
    args = p.parse_args(argv)

    cfg = T.TaxiConfig(trials=args.trials).validate()
    if importlib.util.find_spec("factored_reco.baselines.factored_batch_rl") is None:
        cfg = T.TaxiConfig(
            trials=args.trials, agents=tuple(a for a in cfg.agents if a != "factored_batch_rl")
        ).validate()
    cells = len(cfg.trajectories) * cfg.trials
    episodes = cells * len(cfg.agents) * cfg.episodes
    print(
        f"taxi grid: {len(cfg.agents)} agents x {len(cfg.trajectories)} sizes x {cfg.trials} trials x "
        f"{cfg.episodes} episodes = {episodes:,} test episodes; {os.cpu_count()} cores, n_jobs={args.n_jobs}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = T.run(cfg, tmp, n_jobs=args.n_jobs, progress=False)
        grid = time.perf_counter() - t0
    steps = sum(r["mean_steps"] * r["episodes"] for r in rows)
    print(
        f"vectorized grid (factored-reco experiment taxi): {grid:7.1f} s  "
        f"({steps:,.0f} env steps, {steps / grid / 1e6:.2f} M steps/s incl. fitting)"
    )

    fit, play, loop_steps = plain_loop_subset(cfg, args.loop_episodes)
    est_1core = fit * cfg.trials + play * cfg.trials * cfg.episodes / args.loop_episodes
    est = est_1core / max(args.n_jobs, 1)
    print(
        f"plain env.step loop, measured on 1 trial x {len(cfg.trajectories)} sizes x {len(cfg.agents)} agents x "
        f"{args.loop_episodes} episodes ({loop_steps:,} steps: fit {fit:.2f} s, play {play:.2f} s, "
        f"{play / max(loop_steps, 1) * 1e6:.0f} us/step)"
    )
    print(
        f"  extrapolated to the full grid: {est_1core:,.0f} s on 1 core, {est:,.0f} s on {args.n_jobs} "
        f"(linear in trials and episodes)"
    )
    print(
        f"speed-up of the vectorized grid over the env.step loop: {est / grid:,.0f}x "
        f"(target: full grid < 60 s on 2 cores: {'met' if grid < 60 else 'NOT met'})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
