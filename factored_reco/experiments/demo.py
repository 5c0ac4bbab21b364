"""``factored-reco demo`` (what ``make demo`` runs): the taxi benchmark on a reduced grid.

Runs :func:`factored_reco.experiments.taxi.quick_config` (6 data sizes x 30
trials x 100 test episodes, all nine agents) into ``results/taxi`` (or
``--out``), prints the summary table and the paths of the outputs. It shows
the shapes of the paper's Figure 4 in well under a minute; the full grid is
``factored-reco experiment taxi``.
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["run_demo"]


def run_demo(args) -> int:
    """Run the reduced taxi grid and print the summary; returns the exit code."""
    from factored_reco.experiments.summary import summary_markdown
    from factored_reco.experiments.taxi import quick_config, run

    out = Path(getattr(args, "out", None) or "results/taxi")
    cfg = quick_config()
    t0 = time.perf_counter()
    rows = run(
        cfg,
        out,
        n_jobs=getattr(args, "n_jobs", 1) or 1,
        progress=not getattr(args, "no_progress", False),
    )
    elapsed = time.perf_counter() - t0
    print(
        f"Taxi (gymnasium Taxi-v4), {cfg.trials} trials x {cfg.episodes} test episodes per data size, "
        f"{elapsed:.1f} s\n"
    )
    print(summary_markdown(rows))
    print()
    print(f"figure:  {out / 'figure.png'}")
    print(f"summary: {out / 'summary.md'}")
    print(f"results: {out / 'results.csv'}")
    print("full grid (200 trials, 10 sizes): factored-reco experiment taxi")
    return 0
