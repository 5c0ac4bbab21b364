"""Benchmark: RecoAgent.update with a supervisor's answer against a from-scratch fit on the union.

For taxi and for larger grid taxis (many contexts: passenger and destination
values), an agent is fitted on expert data; then one answer is added in two
ways that the update handles differently:

- *columns*: a data transition moved to an unseen context (the abstract data is
  unchanged, only that context's goal column is re-solved);
- *full*: an answer with an abstract move the data never made (every MDP that
  sees it is solved again).

Each row reports the median of ``--repeats`` runs of ``agent.update(answer)``
(on a fresh copy of the fitted agent) and of ``RecoAgent(model, union)``, and
which kind of refit each recovery MDP got.

Run: ``.venv/bin/python benchmarks/bench_update.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

import numpy as np

from factored_reco import Dataset, RecoAgent, collect, load_model
from factored_reco.data.generators import write_grid_taxi


def _answers(model, data, agent):
    """(moved transition, new-move transition) for the xy-like finest abstraction."""
    s, a, s2 = data.states[0].copy(), int(data.actions[0]), data.next_states[0].copy()
    sizes = model.sizes
    k = len(sizes)
    rng = np.random.default_rng(0)
    for _ in range(1000):  # a context (the last two variables) the data never visited
        ctx = [int(rng.integers(sizes[i])) for i in range(k - 2, k)]
        if not data.contains([list(s[: k - 2]) + ctx])[0]:
            break
    moved_s, moved_s2 = s.copy(), s2.copy()
    moved_s[k - 2 :], moved_s2[k - 2 :] = ctx, ctx
    moved = Dataset(model, [moved_s], [a], [moved_s2], supervised=[True])
    # a move from a position the data never left: y, x outside every abstract state seen
    sol = agent.solutions_[0]
    seen = np.unique(sol.mdp.abstract.states)
    n_ab = sol.mdp.n_abstract
    unseen = np.setdiff1d(np.arange(n_ab), seen)
    st = np.array(s)
    st[sol.mdp.index.keep] = sol.mdp.index.abstract_space.decode(np.array([unseen[0]]))[0]
    nxt = st.copy()
    new = Dataset(model, [st], [0], [nxt], supervised=[True])
    return moved, new


def bench(model, data, abstractions, repeats: int) -> list[dict]:
    agent = RecoAgent(model, data, abstractions, greedy=True)
    rows = []
    for label, answer in zip(("columns", "full"), _answers(model, data, agent)):
        union = Dataset.concatenate([data, answer])
        upd, fit = [], []
        kinds = None
        for _ in range(repeats):
            fresh = copy.deepcopy(agent)
            t0 = time.perf_counter()
            fresh.update(answer)
            upd.append(time.perf_counter() - t0)
            kinds = {n: i["kind"] for n, i in fresh.last_update_["abstractions"].items()}
            t0 = time.perf_counter()
            RecoAgent(model, union, abstractions, greedy=True)
            fit.append(time.perf_counter() - t0)
        rows.append(
            {
                "model": model.name,
                "states": model.n_states,
                "answer": label,
                "kinds": kinds,
                "update_ms": 1000 * float(np.median(upd)),
                "fit_ms": 1000 * float(np.median(fit)),
            }
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    cases = [(load_model("taxi"), collect("taxi", 50, seed=0), ["y", "xy", "xyp"])]
    tmp = Path(tempfile.mkdtemp())
    for w, h, locs in ((20, 20, 12), (40, 40, 24)):
        path = tmp / f"gt{w}.toml"
        write_grid_taxi(path, w, h, n_locations=locs, trajectories=100, seed=0)
        model = load_model(path)
        data = Dataset.load(path.with_suffix(".npz"), model)
        cases.append((model, data, list(model.abstractions)))
    print("| model | ground states | answer | refit per abstraction | update ms | fit ms |")
    print("|---|---|---|---|---|---|")
    for model, data, abstr in cases:
        for r in bench(model, data, abstr, args.repeats):
            kinds = ", ".join(f"{n}: {k}" for n, k in r["kinds"].items())
            print(
                f"| {r['model']} | {r['states']:,} | {r['answer']} | {kinds} | "
                f"{r['update_ms']:.1f} | {r['fit_ms']:.1f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
