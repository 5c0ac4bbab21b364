"""Benchmark: Figure 4 at the paper's scale, the whole command, against the target of 8 s on 2 cores.

Measures, on this machine:

1. the whole process ``factored-reco experiment taxi --n-jobs 2 --out TMP``
   (the paper's grid: 9 agents x 10 data sizes x 200 trials x 100 test
   episodes, 40 million steps): wall time and CPU seconds (the command and
   its workers, ``RUSAGE_CHILDREN``), best of ``--repeat`` runs, with the
   load average before each; the target is **<= 8 s wall**, and the script
   says whether it is met (and whether the machine was loaded: above 0.5
   before a run, other processes share the 2 cores and the figure is
   theirs too);
2. where the time goes, in one process (CPU seconds, best of three, on
   ``--part-trials`` trials of every size, scaled to the grid): the
   imports of the command, each agent's fitting, the consistency check of
   ``reco_safe``, the data collection, the rollouts and the outputs
   (``summary.md`` and ``figure.png``);
3. the same work done the plain way: for every cell, the agents are fitted
   (the same core objects) and every test episode is played with
   ``env.step`` and per-state ``agent.act`` calls, requests answered by a
   :class:`~factored_reco.agents.supervisors.Supervisor`; timed on one
   trial per data size and ``--loop-episodes`` episodes per agent,
   extrapolated linearly to the grid (``--no-loop`` skips it).

Run: ``.venv/bin/python benchmarks/bench_taxi.py [--n-jobs 2] [--repeat 3]``
(``make bench`` calls it last and writes ``benchmarks/results_taxi.txt``).
"""

from __future__ import annotations

import argparse
import collections
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TARGET = 8.0  # seconds, wall, 2 cores
QUIET = 0.5  # load average above which the machine counts as loaded


def whole_command(n_jobs: int, trials: int) -> dict:
    """One run of the command in a fresh process: wall, CPU of it and its workers, load before."""
    exe = Path(sys.executable).with_name("factored-reco")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "factored_reco"]
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as out:
        args = ["experiment", "taxi", "--n-jobs", str(n_jobs), "--no-progress", "--out", out]
        if trials != 200:
            args += ["--trials", str(trials)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd + args, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise SystemExit(f"the command failed:\n{proc.stderr}")
        rows = sum(1 for _ in open(Path(out) / "results.csv")) - 1
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall": wall, "cpu": cpu, "load": load, "rows": rows}


def import_seconds() -> float:
    """CPU seconds of ``import factored_reco.cli`` and the experiment's modules, in a fresh process."""
    code = (
        "import time; t = time.process_time(); import factored_reco.cli; "
        "import factored_reco.experiments.taxi; print(time.process_time() - t)"
    )
    best = min(
        float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout)
        for _ in range(3)
    )
    return best


def parts(trials: int) -> tuple[dict, float, int]:
    """CPU seconds of each part of the cells, in this process, for ``trials`` trials of every size."""
    from factored_reco.agents import imitation
    from factored_reco.baselines import factored_batch_rl, nearest_neighbor
    from factored_reco.experiments import _tabular_agents as agents
    from factored_reco.experiments import tabular
    from factored_reco.experiments import taxi as T
    from factored_reco.recovery import mdp

    cfg = T.TaxiConfig(trials=trials).validate()
    conf = cfg.to_dict()
    acc: collections.Counter = collections.Counter()
    depth = [0]

    def timed(owner, name: str, label: str):
        fn = getattr(owner, name, None)
        if fn is None:  # (a name an older version of the code does not have)
            return owner, name, None
        original = vars(owner).get(name, fn)  # a classmethod stays one when put back

        def wrapper(*a, **k):
            if depth[0]:
                return fn(*a, **k)
            depth[0] += 1
            t = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[label] += time.process_time() - t
                depth[0] -= 1

        setattr(owner, name, wrapper)
        return owner, name, original

    saved = [
        timed(tabular, "_cell_inputs", "data collection and test starts"),
        timed(factored_batch_rl.FactoredBatchRL, "fit", "factored_batch_rl: fit and plan"),
        timed(factored_batch_rl.FactoredBatchRL, "fit_many", "factored_batch_rl: fit and plan"),
        timed(agents, "safe_solutions", "reco_safe: consistency check"),
        timed(mdp.RecoveryMDP, "build", "reco_*: recovery MDPs built and solved"),
        timed(mdp.RecoveryMDP, "solve", "reco_*: recovery MDPs built and solved"),
        timed(nearest_neighbor.NearestNeighborPolicy, "fit", "nearest_neighbor: fit and table"),
        timed(
            nearest_neighbor.NearestNeighborPolicy,
            "action_probabilities",
            "nearest_neighbor: fit and table",
        ),
        timed(imitation.ImitationPolicy, "fit", "imitation: fit and table"),
        timed(imitation.ImitationPolicy, "action_probabilities", "imitation: fit and table"),
        timed(tabular, "rollout_tables", "rollouts (all agents)"),
        timed(tabular, "episode_keys_of", "episode keys"),
        timed(tabular, "episode_keys", "episode keys"),
        timed(tabular, "agent_seed", "episode keys"),
    ]
    tasks = [{"n_trajectories": 5, "trial_start": 0, "trial_stop": 1}]
    tabular._run_task(conf, tasks[0])  # first use: imports, compiled kernels, the context
    best_total, best = None, None
    for _ in range(3):
        acc.clear()
        t = time.process_time()
        rows = [
            r
            for n in cfg.trajectories
            for r in tabular._run_task(
                conf, {"n_trajectories": n, "trial_start": 0, "trial_stop": trials}
            )
        ]
        total = time.process_time() - t
        if best_total is None or total < best_total:
            best_total, best = total, dict(acc)
    for owner, name, fn in saved:
        if fn is not None:
            setattr(owner, name, fn)
    best["tables, rows and the rest of a task"] = best_total - sum(best.values())
    with tempfile.TemporaryDirectory() as out:
        t = time.process_time()
        tabular.write_outputs(rows * (200 // trials), out, cfg)
        outputs = time.process_time() - t
    return best, outputs, len(cfg.trajectories) * trials


def plain_loop_subset(episodes: int) -> tuple[float, float, int]:
    """Fit and play one trial per data size the plain way; returns (fit seconds, episode seconds, steps)."""
    import gymnasium as gym

    from factored_reco.agents.imitation import ImitationPolicy
    from factored_reco.agents.reco import RecoAgent
    from factored_reco.agents.supervisors import SupervisedPolicy, Supervisor
    from factored_reco.baselines.nearest_neighbor import NearestNeighborPolicy
    from factored_reco.experiments import tabular as TB
    from factored_reco.experiments import taxi as T
    from factored_reco.experiments._tabular_agents import fbrl_class

    cfg = T.TaxiConfig().validate()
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
            "factored_batch_rl": fbrl_class()(model).fit(data),
        }
        for a in cfg.abstractions:
            agents[f"reco_{a}"] = RecoAgent(model, data, [a], gamma=cfg.gamma_o, seed=0)
        agents["reco_dynamic"] = RecoAgent(
            model, data, list(cfg.abstractions), gamma=cfg.gamma_o, seed=0
        )
        agents["reco_safe"] = RecoAgent(model, data, "safe", gamma=cfg.gamma_o, seed=0)
        fit_time += time.perf_counter() - t0
        t0 = time.perf_counter()
        for agent in agents.values():
            policy = SupervisedPolicy(agent, Supervisor(expert))
            for e in range(episodes):
                env.reset(seed=int(starts[e]))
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
    p.add_argument("--trials", type=int, default=200, help="trials of the grid (the paper's 200)")
    p.add_argument("--repeat", type=int, default=3, help="runs of the whole command (best is kept)")
    p.add_argument("--part-trials", type=int, default=25, help="trials per size of the parts")
    p.add_argument("--loop-episodes", type=int, default=10, help="episodes per agent and size")
    p.add_argument("--no-loop", action="store_true", help="skip the env.step comparison")
    args = p.parse_args(argv)

    runs = [whole_command(args.n_jobs, args.trials) for _ in range(args.repeat)]
    best = min(runs, key=lambda r: r["wall"])
    episodes = best["rows"] * 100
    print(
        f"taxi grid (factored-reco experiment taxi --n-jobs {args.n_jobs}): {best['rows']:,} result "
        f"rows, {episodes:,} test episodes; {os.cpu_count()} cores"
    )
    for i, r in enumerate(runs):
        print(
            f"  run {i + 1}: {r['wall']:6.2f} s wall, {r['cpu']:6.2f} CPU-s (command and workers), "
            f"load {r['load']:.2f} before"
        )
    # the one-minute load average before the first run; it still counts whatever ran in the
    # minute before (under make bench, the other benchmarks), and later runs' readings count
    # the earlier runs themselves
    loaded = runs[0]["load"] > QUIET
    print(
        f"best: {best['wall']:.2f} s wall, {best['cpu']:.2f} CPU-s; target <= {TARGET:g} s wall "
        f"on 2 cores: {'met' if best['wall'] <= TARGET else 'NOT met'}"
        + (
            f" (load average {runs[0]['load']:.2f} before the first run: it counts the minute "
            "before, e.g. the benchmarks make bench ran just before, and any other process)"
            if loaded
            else ""
        )
    )

    imports = import_seconds()
    where, outputs, cells = parts(args.part_trials)
    scale = (10 * args.trials) / cells
    total = sum(where.values())
    print(
        f"\nwhere the CPU goes (one process, best of 3 on {args.part_trials} trials per size, scaled "
        f"to the grid's {10 * args.trials:,} cells; load {os.getloadavg()[0]:.2f}):"
    )
    print(f"  {'imports of the command':42s} {imports:6.2f} CPU-s (once, before the workers)")
    for name, sec in sorted(where.items(), key=lambda kv: -kv[1]):
        print(
            f"  {name:42s} {sec * scale:6.2f} CPU-s  {sec / cells * 1e3:5.2f} ms/cell  "
            f"{sec / total:4.0%}"
        )
    print(f"  {'cells, total':42s} {total * scale:6.2f} CPU-s  {total / cells * 1e3:5.2f} ms/cell")
    print(f"  {'outputs (summary.md, figure.png)':42s} {outputs:6.2f} CPU-s (once, after)")

    if not args.no_loop:
        fit, play, loop_steps = plain_loop_subset(args.loop_episodes)
        est = fit * args.trials + play * args.trials * 100 / args.loop_episodes
        print(
            f"\nplain env.step loop, 1 trial x 10 sizes x 9 agents x {args.loop_episodes} episodes "
            f"({loop_steps:,} steps: fit {fit:.2f} s, play {play:.2f} s, "
            f"{play / max(loop_steps, 1) * 1e6:.0f} us/step), extrapolated to the grid: "
            f"{est:,.0f} s on 1 core, {est / max(args.n_jobs, 1):,.0f} s on {args.n_jobs}; "
            f"the command is {est / max(args.n_jobs, 1) / best['wall']:,.0f}x faster"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
