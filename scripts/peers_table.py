"""Regenerate docs/peers.md's table: RECO beside d3rlpy's offline agents on the same taxi data.

For every data size and trial the cell's expert data set, test start states
and rollout seeds are exactly those of ``factored-reco experiment taxi``
(:func:`factored_reco.experiments.tabular.cell_inputs`), so every number here
equals the experiment's row for that agent; on top, each agent's fitting time
(everything from the data set to its policy over all states) is measured.

Run (the d3rlpy agents need the extra ``peers``; about 15 minutes on 2 cores)::

    .venv/bin/python scripts/peers_table.py --out results/peers
    .venv/bin/python scripts/peers_table.py --trajectories 10 --trials 1 --peer-steps 200   # a smoke run

Writes ``OUT/results.csv`` (the experiment's columns plus ``fit_seconds``)
and ``OUT/table.md``, and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from factored_reco._io import atomic_write_text  # noqa: E402
from factored_reco.experiments import tabular as TB  # noqa: E402
from factored_reco.experiments.rollouts import episode_keys, rollout_tables  # noqa: E402
from factored_reco.experiments.runner import rows_to_csv  # noqa: E402
from factored_reco.experiments.summary import agent_label, confidence_half_width  # noqa: E402

AGENTS = (
    "expert",
    "imitation",
    "factored_batch_rl",
    "reco_dynamic",
    "d3rlpy_bc",
    "d3rlpy_cql",
    "d3rlpy_bcq",
)

ASSUMES = {
    "expert": "the true MDP (gymnasium's P table)",
    "imitation": "nothing; asks outside the data",
    "factored_batch_rl": "the DBN structure (parents) and rewards in the data",
    "reco_dynamic": "declared abstractions (checked on the data); asks where none recovers",
    "d3rlpy_bc": "nothing; a classifier that always acts",
    "d3rlpy_cql": "rewards in the data; conservative Q-learning that always acts",
    "d3rlpy_bcq": "rewards in the data; Q-learning restricted to data-like actions, always acts",
}


def run(cfg: TB.TabularConfig) -> list[dict]:
    cfg = cfg.validate()
    model, dyn = TB._context(cfg.model)[:2]
    rows = []
    for n in cfg.trajectories:
        for trial in range(cfg.trials):
            data, starts, roll_ss = TB.cell_inputs(cfg, n, trial)
            threshold = TB.failure_threshold(data)
            for name in cfg.agents:
                one = dataclasses.replace(cfg, agents=(name,))
                t0 = time.perf_counter()
                table = TB.run_cell_tables(one, data, roll_seed=roll_ss)[name]
                fit = time.perf_counter() - t0
                keys = episode_keys(TB.agent_seed(roll_ss, name), cfg.episodes)
                out = rollout_tables(dyn, [table], starts, keys=keys, max_steps=cfg.max_steps)
                failed = out.terminated & (out.end_rewards < threshold)
                rows.append(
                    {
                        "agent": name,
                        "n_trajectories": n,
                        "trial": trial,
                        "mean_reward": float(out.returns.mean()),
                        "frac_episodes_with_request": float(np.mean(out.requests > 0)),
                        "requests_per_episode": float(out.requests.mean()),
                        "frac_episodes_failed": float(np.mean(failed)),
                        "success": float(np.mean(out.terminated & ~failed)),
                        "fit_seconds": fit,
                    }
                )
                print(
                    f"n={n} trial={trial} {name}: reward {rows[-1]['mean_reward']:.2f}, "
                    f"fit {fit:.2f} s",
                    file=sys.stderr,
                    flush=True,
                )
    return rows


def table(rows: list[dict], sizes, episodes: int = 100) -> str:
    def cell(vals, fmt, scale=1.0):
        v = np.asarray(vals) * scale
        hw = confidence_half_width(v)
        return fmt.format(v.mean()) + ("" if np.isnan(hw) else " ± " + fmt.format(hw))

    head = ["agent"]
    for n in sizes:
        head += [f"reward @{n}", f"% success @{n}", f"% requests @{n}", f"fit s @{n}"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for a in dict.fromkeys(r["agent"] for r in rows):
        cells = [f"{agent_label(a)} (`{a}`)"]
        for n in sizes:
            g = [r for r in rows if r["agent"] == a and r["n_trajectories"] == n]
            cells += [
                cell([r["mean_reward"] for r in g], "{:.2f}"),
                cell([r["success"] for r in g], "{:.0f}", 100.0),
                cell([r["frac_episodes_with_request"] for r in g], "{:.0f}", 100.0),
                "{:.3g}".format(np.mean([r["fit_seconds"] for r in g])),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    trials = len({r["trial"] for r in rows})
    lines += [
        "",
        f"Mean over {trials} trials (± half-width of the 98% t interval) of {episodes} test "
        "episodes each; "
        "success: the episode ended by itself and not in failure; requests: episodes with at "
        "least one request; fit: seconds from the data set to the policy, on one core.",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/peers")
    p.add_argument("--trajectories", default="10,80,150")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--peer-steps", type=int, default=0, help="0: the documented defaults")
    p.add_argument("--agents", default=",".join(AGENTS))
    args = p.parse_args(argv)
    sizes = tuple(int(v) for v in args.trajectories.split(","))
    cfg = TB.TabularConfig(
        model="taxi",
        trajectories=sizes,
        trials=args.trials,
        episodes=args.episodes,
        agents=tuple(args.agents.split(",")),
        peer_steps=args.peer_steps,
    )
    rows = run(cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.csv", rows_to_csv(rows))
    text = table(rows, sizes, args.episodes)
    atomic_write_text(out / "table.md", text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
