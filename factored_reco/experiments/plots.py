"""The paper's two-panel figure: requests and reward against the number of trajectories.

Top panel: percent of test episodes with at least one request; bottom panel:
mean episode reward; one line per agent with its 98% confidence interval
shaded (Figure 4 of the paper). Where some episode failed
(``frac_episodes_failed`` not all zero), a third panel shows the percent of
failed episodes. The figure is drawn from the result rows
alone, so it can be remade from ``results.csv``::

    from factored_reco.experiments.plots import plot_from_csv
    plot_from_csv("results/taxi/results.csv", "figure.png")

:func:`plot_episode` draws the navigation task's Figure 5 (one episode over
the demonstrations), :func:`plot_curves` a deployment's curves.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write
from factored_reco.experiments.runner import read_results_csv
from factored_reco.experiments.summary import agent_label, shown_metrics, summarize

__all__ = ["plot_results", "plot_from_csv", "plot_curves", "plot_episode"]

_STYLE = {
    "expert": ("black", "--"),
    "imitation": ("tab:red", "-"),
    "nearest_neighbor": ("tab:brown", ":"),
    "factored_batch_rl": ("tab:gray", "-."),
    "reco_dynamic": ("tab:blue", "-"),
    "reco_safe": ("navy", "--"),
    "d3rlpy_bc": ("tab:olive", "-."),
    "d3rlpy_cql": ("tab:pink", "-."),
    "d3rlpy_bcq": ("tab:cyan", "-."),
}

_PALETTE = ["tab:orange", "tab:green", "tab:purple", "tab:olive", "tab:cyan", "tab:pink"]


def save_png(fig, path: str | os.PathLike, dpi: int) -> Path:
    """Write the matplotlib figure ``fig`` to ``path`` as PNG (atomically), then close it."""
    import matplotlib.pyplot as plt

    try:
        return atomic_write(
            path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi), suffix=".png"
        )
    finally:
        plt.close(fig)


def plot_results(
    rows: Sequence[dict],
    path: str | os.PathLike,
    *,
    title: str | None = None,
    confidence: float = 0.98,
    dpi: int = 110,
    reward_ylim: tuple[float, float] | None = None,
) -> Path:
    """Draw the two panels from result rows and write a PNG atomically; returns the path.

    ``reward_ylim`` fixes the reward axis; by default it spans the best
    agents' confidence bands and at most ``4 * max(|top|, 10)`` below their
    top, so that a very poor agent (taxi's Nearest Neighbor loses up to
    ~2000 per episode) does not flatten the others; agents that fall below
    the axis are named in a note with their lowest mean.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    failed = bool(shown_metrics(rows, ["frac_episodes_failed"]))
    metrics = ["frac_episodes_with_request", "mean_reward"] + (
        ["frac_episodes_failed"] if failed else []
    )
    summ = summarize(rows, metrics, confidence)
    agents = list(dict.fromkeys(s["agent"] for s in summ))
    if failed:
        fig, (top, bottom, third) = plt.subplots(3, 1, figsize=(7.0, 10.0), sharex=True)
        panels = ((top, metrics[0], 100.0), (bottom, metrics[1], 1.0), (third, metrics[2], 100.0))
    else:
        fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 7.5), sharex=True)
        panels = ((top, metrics[0], 100.0), (bottom, metrics[1], 1.0))
    extra = iter(_PALETTE * 4)
    for a in agents:
        color, ls = _STYLE.get(a) or (next(extra), "-")
        recs = [s for s in summ if s["agent"] == a]
        x = [s["n_trajectories"] for s in recs]
        for ax, m, scale in panels:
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
    lo, hi = _reward_limits(summ, reward_ylim)
    bottom.set_ylim(lo, hi)
    below = [
        (agent_label(a), min(s["mean_reward"] for s in summ if s["agent"] == a)) for a in agents
    ]
    below = [(name, v) for name, v in below if v < lo]
    if below:
        note = "below the axis: " + ", ".join(f"{name} (lowest {v:.0f})" for name, v in below)
        bottom.text(
            0.99,
            0.02,
            note,
            transform=bottom.transAxes,
            ha="right",
            va="bottom",
            fontsize=7,
            color="dimgray",
        )
    top.set_ylabel("% episodes with a request")
    top.set_ylim(-2, 102)
    bottom.set_ylabel("mean episode reward")
    if failed:
        third.set_ylabel("% episodes failed")
        third.set_ylim(-2, 102)
    panels[-1][0].set_xlabel("number of expert trajectories")
    for ax, _, _ in panels:
        ax.grid(True, alpha=0.3)
    trials = max((s["n_trials"] for s in summ), default=0)
    top.set_title(
        title or f"mean over {trials} trials, shaded: {confidence:.0%} confidence interval",
        fontsize=10,
    )
    handles, labels = top.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return save_png(fig, path, dpi)


def _reward_limits(summ, fixed):
    if fixed is not None:
        return fixed
    top = max(
        s["mean_reward_high"]
        if s["mean_reward_high"] == s["mean_reward_high"]
        else s["mean_reward"]
        for s in summ
    )
    low = min(
        s["mean_reward_low"] if s["mean_reward_low"] == s["mean_reward_low"] else s["mean_reward"]
        for s in summ
    )
    span = 4.0 * max(abs(top), 10.0)
    lo = max(low, top - span)
    pad = 0.05 * (top - lo) if top > lo else 1.0
    return lo - pad, top + pad


def plot_from_csv(csv_path: str | os.PathLike, path: str | os.PathLike, **kwargs) -> Path:
    """Remake the figure from a ``results.csv``."""

    return plot_results(read_results_csv(csv_path), path, **kwargs)


def plot_curves(
    rows: Sequence[dict],
    path: str | os.PathLike,
    *,
    x: str,
    panels: Sequence[tuple[str, str, float]],
    xlabel: str,
    title: str | None = None,
    confidence: float = 0.98,
    dpi: int = 110,
    dotted: Sequence[str] = (),
) -> Path:
    """One panel per metric against an integer column ``x``, a line per agent with its CI shaded.

    ``panels`` holds ``(metric, y label, display scale)``; ``dotted`` names
    agents drawn dotted (the deployment figure: the agents without
    aggregation). Writes a PNG atomically; returns the path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    summ = summarize(rows, [m for m, _, _ in panels], confidence, x=x)
    agents = list(dict.fromkeys(s["agent"] for s in summ))
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(7.0, 2.0 + 2.8 * len(panels)), sharex=True, squeeze=False
    )
    axes = axes[:, 0]
    extra = iter(_PALETTE * 4)
    colors: dict[str, str] = {}
    for a in agents:
        base = a.partition("+")[0]
        if base not in colors:
            colors[base] = (_STYLE.get(base) or (next(extra), "-"))[0]
        ls = ":" if a in dotted else "-"
        recs = [s for s in summ if s["agent"] == a]
        xs = [s[x] for s in recs]
        for ax, (m, _, scale) in zip(axes, panels):
            y = [s[m] * scale for s in recs]
            lo = [s[f"{m}_low"] * scale for s in recs]
            hi = [s[f"{m}_high"] * scale for s in recs]
            ax.plot(xs, y, color=colors[base], linestyle=ls, linewidth=1.5, label=agent_label(a))
            ax.fill_between(xs, lo, hi, color=colors[base], alpha=0.15, linewidth=0)
    for ax, (_, ylabel, _) in zip(axes, panels):
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(xlabel)
    trials = max((s["n_trials"] for s in summ), default=0)
    axes[0].set_title(
        title or f"mean over {trials} trials, shaded: {confidence:.0%} confidence interval",
        fontsize=10,
    )
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return save_png(fig, path, dpi)


def plot_episode(trace: dict, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Figure 5: demonstrations translucent by goal, one RECO episode, X = recovery, o = imitation.

    ``trace`` is what :func:`~factored_reco.experiments.navigation.episode_trace` returns; an optional ``"split"``
    (``"x"``, default, or ``"y"``) says which midline the demonstrations'
    starts are cut at (drawn dotted).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from factored_reco.continuous.agent import FALLBACK, IMITATION, RECOVERY
    from factored_reco.envs.navigation import OUTCOME_CRASH, OUTCOME_GOAL

    layout = trace["layout"]
    goals = layout.goal_array
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink"]
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    for x0, y0, x1, y1 in layout.wall_array:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.35"))
    ax.add_patch(
        Rectangle((0, 0), layout.width, layout.height, fill=False, color="0.35", linewidth=2)
    )
    if trace.get("split", "x") == "y":  # where the demonstrations' start region is cut
        ax.axhline(layout.height / 2, color="0.7", linewidth=0.8, linestyle=":")
    else:
        ax.axvline(layout.width / 2, color="0.7", linewidth=0.8, linestyle=":")

    def goal_of(states):
        return np.argmin(np.abs(states[:, None, 4:6] - goals[None]).sum(axis=2), axis=1)

    ds, dn, de = trace["demo_states"], trace["demo_next_states"], trace["demo_episode"]
    for e in np.unique(de):
        sel = de == e
        path_xy = np.vstack([ds[sel][:, :2], dn[sel][-1:, :2]])
        g = int(goal_of(ds[sel][:1])[0])
        ax.plot(
            path_xy[:, 0], path_xy[:, 1], color=colors[g % len(colors)], alpha=0.18, linewidth=1.0
        )
    for g, (gx, gy) in enumerate(goals):
        ax.scatter(
            [gx],
            [gy],
            marker="*",
            s=260,
            color=colors[g % len(colors)],
            edgecolor="black",
            zorder=5,
        )
    ist, inx = trace["imitation_states"], trace["imitation_next_states"]
    if len(ist):
        ip = np.vstack([ist[:, :2], inx[-1:, :2]])
        out = {OUTCOME_GOAL: "reached the goal", OUTCOME_CRASH: "crashed"}.get(
            trace["imitation_outcome"], "timed out"
        )
        ax.plot(
            ip[:, 0],
            ip[:, 1],
            color="tab:red",
            linestyle="--",
            linewidth=1.2,
            label=f"Imitation from the same start ({out}, reward {trace['imitation_reward']:.0f})",
        )
    st, nx, src = trace["states"], trace["next_states"], trace["sources"]
    g = int(goal_of(st[:1])[0]) if len(st) else 0
    p = np.vstack([st[:, :2], nx[-1:, :2]]) if len(st) else np.zeros((0, 2))
    c = colors[g % len(colors)]
    ax.plot(p[:, 0], p[:, 1], color="black", linewidth=1.0, zorder=6)
    if len(st):
        ax.scatter(
            st[:1, 0],
            st[:1, 1],
            s=260,
            facecolor="none",
            edgecolor="black",
            linewidth=1.2,
            zorder=8,
            label="start",
        )
    for code, marker, label in (
        (RECOVERY, "X", "recovery policy"),
        (IMITATION, "o", "imitation policy (near D)"),
        (FALLBACK, "s", "imitation policy (fallback)"),
    ):
        m = src == code
        if m.any():
            ax.scatter(
                st[m, 0],
                st[m, 1],
                marker=marker,
                s=60 if marker == "X" else 36,
                color=c,
                edgecolor="black",
                linewidth=0.6,
                zorder=7,
                label=label,
            )
    out = {OUTCOME_GOAL: "reached the goal", OUTCOME_CRASH: "crashed"}.get(
        trace["outcome"], "timed out"
    )
    ax.set_title(
        f"One test episode of RECO ({trace['n_trajectories']} demonstrations): {out}, "
        f"reward {trace['reward']:.0f}",
        fontsize=10,
    )
    ax.set_xlim(-1, layout.width + 1)
    ax.set_ylim(-1, layout.height + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), fontsize=8, ncol=2, frameon=False)
    fig.tight_layout()
    return save_png(fig, path, dpi)


# ------------------------------------------------------------------ Figure 6 and summary
