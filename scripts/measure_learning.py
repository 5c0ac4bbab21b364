"""Measure learn_dbn on the bundled tabular models: how much exploration it needs, and test vs score.

Usage (from the repository root)::

    .venv/bin/python scripts/measure_learning.py            # both tables, markdown on stdout
    .venv/bin/python scripts/measure_learning.py --quick    # a smaller grid

Every learned DBN is compared with the true one, read off gymnasium's (or the
bundled environment's) transition table by brute force over the states an
episode can be in (``tests/reference.py``, ``true_dbn``). A *candidate edge* is
one (action, node, current variable) triple; it is *right* when its presence
in the learned DBN equals its presence in the true one. The failure node is
copied from the model file (the data has no failure flag), so it is not counted.
Expert data: 100 trajectories of the optimal expert from the environment's
reset (seed 0); exploration: ``collect --epsilon E --start uniform
--max-steps 50`` (seed 1), the number of trajectories in the first column.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from factored_reco import collect, load_model  # noqa: E402
from factored_reco.envs import dynamics_for  # noqa: E402
from factored_reco.learn.learner import learn_dbn  # noqa: E402
from tests.reference import true_dbn  # noqa: E402

MODELS = ("taxi", "taxi_rainy", "hazard_grid")


def truth_of(model):
    import gymnasium as gym

    import factored_reco.envs  # noqa: F401  (registers factored_reco/HazardGrid-v0)

    env = gym.make(model.env, **model.env_kwargs)
    dyn = dynamics_for(model)
    live = np.flatnonzero(dyn.start_states())
    return true_dbn(
        model, env.unwrapped.P, live, nodes=list(range(model.n_variables)) + ["reward", "terminal"]
    )


def score_edges(learned, truth) -> dict:
    """Right candidate edges (conservative and optimistic) and exact parent sets."""
    out = {"edges": 0, "right_cons": 0, "right_opt": 0, "sets": 0, "exact_cons": 0, "exact_opt": 0}
    by_node: dict = {}
    for e in learned.edges:
        if (e.action, e.node) not in truth:
            continue
        present = e.parent in truth[(e.action, e.node)]
        cons = e.status == "learned" or e.status == "untestable"
        opt = e.status == "learned"
        out["edges"] += 1
        out["right_cons"] += cons == present
        out["right_opt"] += opt == present
        ok = by_node.setdefault((e.action, e.node), [True, True])
        ok[0] &= cons == present
        ok[1] &= opt == present
    out["sets"] = len(by_node)
    out["exact_cons"] = sum(v[0] for v in by_node.values())
    out["exact_opt"] = sum(v[1] for v in by_node.values())
    out["untestable"] = len(learned.untestable)
    return out


def exploration_table(quick: bool) -> str:
    eps_grid = (0.1, 0.3, 1.0)
    sizes = (50, 250, 1000) if quick else (50, 250, 1000, 2000)
    lines = [
        "| model | epsilon | explore trajectories | explore transitions | untestable | "
        "right edges, conservative | right edges, optimistic | exact (action, node), conservative "
        "| exact, optimistic | seconds |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in MODELS:
        model = load_model(name)
        truth = truth_of(model)
        expert = collect(model, 100, seed=0)
        base = learn_dbn(model, expert)
        s = score_edges(base, truth)
        lines.append(
            f"| {name} | - | 0 (expert only) | 0 | {s['untestable']} | {s['right_cons']}/{s['edges']} | "
            f"{s['right_opt']}/{s['edges']} | {s['exact_cons']}/{s['sets']} | {s['exact_opt']}/{s['sets']} | - |"
        )
        for eps in eps_grid:
            for n in sizes:
                explore = collect(model, n, seed=1, start="uniform", epsilon=eps, max_steps=50)
                t = time.perf_counter()
                learned = learn_dbn(model, expert, explore)
                dt = time.perf_counter() - t
                s = score_edges(learned, truth)
                lines.append(
                    f"| {name} | {eps:g} | {n} | {len(explore)} | {s['untestable']} | "
                    f"{s['right_cons']}/{s['edges']} | {s['right_opt']}/{s['edges']} | "
                    f"{s['exact_cons']}/{s['sets']} | {s['exact_opt']}/{s['sets']} | {dt:.1f} |"
                )
        print(f"done {name}", file=sys.stderr)
    return "\n".join(lines)


def methods_table(quick: bool) -> str:
    n = 250 if quick else 1000
    lines = [
        "| model | method | untestable | right edges (optimistic) | exact (action, node) | wrong (action, node) | seconds |",
        "|---|---|---:|---:|---:|---|---:|",
    ]
    for name in MODELS:
        model = load_model(name)
        truth = truth_of(model)
        expert = collect(model, 100, seed=0)
        explore = collect(model, n, seed=1, start="uniform", epsilon=1.0, max_steps=50)
        for method, score in (("test", "bic"), ("score", "bic"), ("score", "bdeu")):
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                learned = learn_dbn(
                    model, expert, explore, method=method, score=score, assume="optimistic"
                )
            dt = time.perf_counter() - t
            s = score_edges(learned, truth)
            wrong = [
                f"{n}{chr(39) if n in model.variable_names else ''} under {a}"
                for (a, n), ps in truth.items()
                if set(
                    learned.dbn.end_parents(n, a)
                    if n in ("reward", "terminal")
                    else learned.dbn.parents(n, a)
                )
                != set(ps)
            ]
            label = "test" if method == "test" else f"score ({score.upper()})"
            lines.append(
                f"| {name} | {label} | {s['untestable']} | {s['right_opt']}/{s['edges']} | "
                f"{s['exact_opt']}/{s['sets']} | {', '.join(wrong[:4]) + (' ...' if len(wrong) > 4 else '') or '-'} | {dt:.1f} |"
            )
        print(f"done {name}", file=sys.stderr)
    return "\n".join(lines)


def random_domains_table(quick: bool) -> str:
    from tests.test_learn import _random_domain

    count = 20 if quick else 60
    lines = [
        "| method | exact (action, node) over random domains | true edges missed | seconds |",
        "|---|---:|---:|---:|",
    ]
    for method, score in (("test", "bic"), ("score", "bic"), ("score", "bdeu")):
        total = exact = missed = 0
        t = time.perf_counter()
        for seed in range(count):
            model, data, truth = _random_domain(np.random.default_rng(9000 + seed))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                learned = learn_dbn(model, data, method=method, score=score, failure="none")
            for (a, node), ps in truth.items():
                act = model.actions[a]
                got = (
                    learned.dbn.end_parents(node, act)
                    if node == "reward"
                    else learned.dbn.parents(node, act)
                )
                total += 1
                exact += set(got) == set(ps)
                missed += len(set(ps) - set(got))
        label = "test" if method == "test" else f"score ({score.upper()})"
        lines.append(
            f"| {label} | {exact}/{total} ({exact / total:.1%}) | {missed} | {time.perf_counter() - t:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    print("## Exploration needed\n")
    print(exploration_table(args.quick))
    print("\n## Methods\n")
    print(methods_table(args.quick))
    print()
    print(random_domains_table(args.quick))


if __name__ == "__main__":
    main()
