"""The paper's two-panel figure: requests and reward against the number of trajectories.

Top panel: percent of test episodes with at least one request; bottom panel:
mean episode reward; one line per agent with its 98% confidence interval
shaded (Figure 4 of the paper). The figure is drawn from the result rows
alone, so it can be remade from ``results.csv``::

    from factored_reco.experiments.plots import plot_from_csv
    plot_from_csv("results/taxi/results.csv", "figure.png")
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from factored_reco.experiments.summary import agent_label, summarize

__all__ = ["plot_results", "plot_from_csv"]

_STYLE = {
    "expert": ("black", "--"),
    "imitation": ("tab:red", "-"),
    "nearest_neighbor": ("tab:brown", ":"),
    "factored_batch_rl": ("tab:gray", "-."),
    "reco_dynamic": ("tab:blue", "-"),
}
_PALETTE = ["tab:orange", "tab:green", "tab:purple", "tab:olive", "tab:cyan", "tab:pink"]


def plot_results(
    rows: Sequence[dict],
    path: str | os.PathLike,
    *,
    title: str | None = None,
    confidence: float = 0.98,
    dpi: int = 110,
) -> Path:
    """Draw the two panels from result rows and write a PNG atomically; returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from factored_reco._io import atomic_write

    summ = summarize(rows, ["frac_episodes_with_request", "mean_reward"], confidence)
    agents = list(dict.fromkeys(s["agent"] for s in summ))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 7.5), sharex=True)
    extra = iter(_PALETTE * 4)
    for a in agents:
        color, ls = _STYLE.get(a) or (next(extra), "-")
        recs = [s for s in summ if s["agent"] == a]
        x = [s["n_trajectories"] for s in recs]
        for ax, m, scale in (
            (top, "frac_episodes_with_request", 100.0),
            (bottom, "mean_reward", 1.0),
        ):
            y = [s[m] * scale for s in recs]
            lo = [s[f"{m}_low"] * scale for s in recs]
            hi = [s[f"{m}_high"] * scale for s in recs]
            ax.plot(
                x,
                y,
                color=color,
                linestyle=ls,
                marker="o",
                markersize=3,
                linewidth=1.5,
                label=agent_label(a),
            )
            ax.fill_between(x, lo, hi, color=color, alpha=0.18, linewidth=0)
    top.set_ylabel("% episodes with a request")
    top.set_ylim(-2, 102)
    bottom.set_ylabel("mean episode reward")
    bottom.set_xlabel("number of expert trajectories")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    trials = max((s["n_trials"] for s in summ), default=0)
    top.set_title(
        title or f"mean over {trials} trials, shaded: {confidence:.0%} confidence interval",
        fontsize=10,
    )
    handles, labels = top.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))

    def write(tmp: str) -> None:
        fig.savefig(tmp, format="png", dpi=dpi)

    try:
        return atomic_write(path, write, suffix=".png")
    finally:
        plt.close(fig)


def plot_from_csv(csv_path: str | os.PathLike, path: str | os.PathLike, **kwargs) -> Path:
    """Remake the figure from a ``results.csv``."""
    from factored_reco.experiments.runner import read_results_csv

    return plot_results(read_results_csv(csv_path), path, **kwargs)
