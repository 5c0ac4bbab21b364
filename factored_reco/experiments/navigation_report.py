"""What the navigation experiment writes: Figure 6, the Figure 5 episode, ``summary.md``.

Functions of the result rows (and of the configuration's settings, read as
attributes) only: :func:`plot_figure6` (mean reward, success and, where some
episode failed, failed episodes against the number of trajectories; the
generic continuous experiment draws its figure with it too),
:func:`episode_record` (what :func:`~factored_reco.experiments.plots.plot_episode`
draws), :func:`summary_tables` and :func:`summary_text`. The running is
:mod:`factored_reco.experiments.navigation`, which re-exports these names.

Examples
--------
>>> rows = [{"agent": "reco", "n_trajectories": n, "mean_reward": float(n), "success_rate": 0.5}
...         for n in (10, 10, 50, 50)]
>>> print(summary_tables(rows, ["success_rate"]).splitlines()[4])
| reco | 50.0 ± 0.0 | 50.0 ± 0.0 |
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from factored_reco.experiments.plots import save_png
from factored_reco.experiments.summary import shown_metrics, summarize, summary_markdown

__all__ = [
    "plot_figure6",
    "episode_record",
    "summary_tables",
    "summary_text",
    "SUMMARY_METRICS",
    "quick_note",
]

#: Agent name -> (label, colour, line style) of Figure 6.
_AGENT_STYLE = {
    "expert": ("Expert", "black", "--"),
    "imitation": ("Imitation", "tab:red", "-"),
    "reco": ("RECO (weighted L1)", "tab:blue", "-"),
    "reco_density": ("RECO (density)", "tab:green", "-"),
    "reco_ensemble": ("RECO (ensemble disagreement)", "tab:purple", "-"),
}


def episode_record(agent: str, n: int, trial: int, e: int, data, batch, imit, layout) -> dict:
    """The dict :func:`plot_episode` draws: episode ``e`` of ``batch`` and Imitation's ``imit``.

    ``data`` holds the demonstrations, ``batch`` the agent's rollouts (with
    action sources), ``imit`` Imitation's one rollout from the same start.
    """
    sel = batch.episode == e
    return {
        "agent": agent,
        "n_trajectories": n,
        "trial": trial,
        "episode": e,
        "demo_states": data.states,
        "demo_next_states": data.next_states,
        "demo_episode": data.episode,
        "states": batch.states[sel],
        "next_states": batch.next_states[sel],
        "sources": batch.sources[sel],
        "outcome": int(batch.outcomes[e]),
        "reward": float(batch.returns[e]),
        "imitation_states": imit.states,
        "imitation_next_states": imit.next_states,
        "imitation_outcome": int(imit.outcomes[0]),
        "imitation_reward": float(imit.returns[0]),
        "layout": layout,
    }


def plot_figure6(
    rows,
    path: str | os.PathLike,
    title: str | None = None,
    confidence: float = 0.98,
    dpi: int = 110,
) -> Path:
    """Figure 6 from result rows: mean reward (top) and success rate (bottom) against data size.

    Where some episode failed (``frac_episodes_failed`` not all zero), a third
    panel shows the percent of failed episodes.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    failed = bool(shown_metrics(rows, ["frac_episodes_failed"]))
    metrics = ["mean_reward", "success_rate"] + (["frac_episodes_failed"] if failed else [])
    summ = summarize(rows, metrics, confidence)
    agents = list(dict.fromkeys(s["agent"] for s in summ))
    fig, axes = plt.subplots(
        len(metrics),
        1,
        figsize=(7.0, 6.8 + 2.3 * failed),
        sharex=True,
        gridspec_kw={"height_ratios": [2, 1] + [1] * failed},
    )
    top, bottom = axes[0], axes[-1]
    panels = list(zip(axes, metrics, (1.0, 100.0, 100.0)))
    styles = ("-", "--", "-.", ":")
    unknown = [a for a in agents if a not in _AGENT_STYLE]
    for a in agents:
        # agents without a style (reco_<abstraction>, ...) cycle line styles and get thinner,
        # so that two agents with identical results (e.g. Dynamic RECO = one abstraction) both show
        k = unknown.index(a) if a in unknown else 0
        label, color, ls = _AGENT_STYLE.get(a, (a, None, styles[k % len(styles)]))
        width = max(1.0, 2.6 - 0.5 * k) if a in unknown else 1.5
        recs = [s for s in summ if s["agent"] == a]
        x = [s["n_trajectories"] for s in recs]
        for ax, m, scale in panels:
            y = np.array([s[m] for s in recs]) * scale
            lo = np.array([s[f"{m}_low"] for s in recs]) * scale
            hi = np.array([s[f"{m}_high"] for s in recs]) * scale
            (line,) = ax.plot(
                x,
                y,
                color=color,
                linestyle=ls,
                marker="o",
                markersize=3,
                linewidth=width,
                label=label,
            )
            if np.isfinite(lo).all():
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.18, linewidth=0)
    sizes = sorted({s["n_trajectories"] for s in summ})
    if len(sizes) > 1:
        bottom.set_xscale("log")
        bottom.set_xticks(sizes)
        bottom.set_xticklabels([str(n) for n in sizes])
        bottom.minorticks_off()
    top.set_ylabel("mean episode reward")
    axes[1].set_ylabel("% episodes at the goal")
    if failed:
        axes[2].set_ylabel("% episodes failed")
    bottom.set_xlabel("number of expert trajectories")
    top.legend(fontsize=8, loc="lower right")
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        top.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi)


#: Metric column -> (title, scale, format) of ``summary.md``.
SUMMARY_METRICS = {
    "mean_reward": ("Mean episode reward", 1.0, "{:.1f}"),
    "success_rate": ("Percent of test episodes that reach the goal", 100.0, "{:.1f}"),
    "crash_rate": ("Percent of test episodes that hit a wall", 100.0, "{:.1f}"),
    "timeout_rate": ("Percent of test episodes that reach the step limit", 100.0, "{:.1f}"),
    "frac_episodes_failed": ("Percent of test episodes with a failure step", 100.0, "{:.1f}"),
    "frac_recovery_steps": ("Percent of steps taken by the recovery policy", 100.0, "{:.1f}"),
}


def summary_tables(rows, metrics=None, confidence: float = 0.98) -> str:
    """Markdown tables (agents x data sizes) of ``mean ± half-width`` of the confidence interval.

    Examples
    --------
    >>> rows = [{"agent": "reco", "n_trajectories": 10, "mean_reward": r, "success_rate": 0.5} for r in (1.0, 3.0)]
    >>> print(summary_tables(rows, ["mean_reward"]))
    ### Mean episode reward
    <BLANKLINE>
    | agent | 10 |
    |---|---|
    | reco | 2.0 ± 31.8 |
    <BLANKLINE>
    Cells: mean ± half-width of the 98% confidence interval over 2 trials (Student's t).
    """

    metrics = list(SUMMARY_METRICS) if metrics is None else list(metrics)
    return summary_markdown(rows, metrics, confidence, labels=SUMMARY_METRICS)


def quick_note(cfg) -> str:
    """The paragraph that marks a ``--quick`` run in ``summary.md`` (empty for a full run).

    Names the measures of the full run's RECO agents that the run leaves out.

    Examples
    --------
    >>> from factored_reco.experiments.navigation import NavigationConfig, quick_config
    >>> quick_note(NavigationConfig())
    ''
    >>> print(quick_note(quick_config()))
    **A quick run** (`--quick`): 1 trial per data size of 50 test episodes, short training (PPO 8192 steps, 400 epochs of the imitation and 400 of the transition network), RECO without the measure density (`--set distances=l1,density` adds it); it shows that the pipeline runs and the rough shape, not the confidence of the full grid (run without `--quick` for it).
    <BLANKLINE>
    <BLANKLINE>
    """
    if not getattr(cfg, "quick", False):
        return ""
    full = type(cfg)().distances  # the full run's measures: the configuration's defaults
    left = [d for d in full if d not in cfg.distances]
    both = ",".join(dict.fromkeys(tuple(cfg.distances) + full))
    return (
        f"**A quick run** (`--quick`): {cfg.trials} trial{'s' * (cfg.trials != 1)} per data size "
        f"of {cfg.episodes} test episodes, short training (PPO {cfg.ppo_timesteps} steps, "
        f"{cfg.imitation_epochs} epochs of the imitation and {cfg.transition_epochs} of the "
        "transition network)"
        + (
            f", RECO without the measure{'s' * (len(left) > 1)} {', '.join(left)} "
            f"(`--set distances={both}` adds {'them' if len(left) > 1 else 'it'})"
            if left
            else ""
        )
        + "; it shows that the pipeline runs and the rough shape, not the confidence of the "
        "full grid (run without `--quick` for it).\n\n"
    )


def summary_text(rows, cfg, command: str | None = None, seconds: float | None = None) -> str:
    """``summary.md``: the experiment (a quick run says so), then tables of means with 98% confidence intervals."""
    head = (
        f"# navigation: {cfg.trials} trials x {cfg.episodes} test episodes per data size\n\n"
        + quick_note(cfg)
        + f"Demonstrations start on the goal's half ({cfg.demo_start}), test episodes {cfg.test_start}; "
        f"zeta_D = {cfg.zeta_d}, zeta_mu = {cfg.zeta_mu}, gamma = {cfg.gamma}, PPO {cfg.ppo_timesteps} steps; "
        f"seed {cfg.seed}; the full configuration is in config.json.\n\n"
        + (f"Command: `{command}`\n\n" if command else "")
        + (f"Wall time: {seconds:.0f} s\n\n" if seconds is not None else "")
    )
    return head + summary_tables(rows) + "\n"
