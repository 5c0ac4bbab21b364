"""Summaries of experiment results: means with confidence intervals per agent and data size.

Rows are the per-trial records of ``results.csv`` (dicts with at least
``agent``, ``n_trajectories`` and the metric columns). A confidence interval
is Student's t interval of the mean over trials,
``mean ± t_{(1 + c) / 2, n - 1} * sd / sqrt(n)`` (98% by default, as in the
paper's figures).

Examples
--------
>>> rows = [{"agent": "a", "n_trajectories": 1, "mean_reward": r,
...          "frac_episodes_with_request": 0.5, "requests_per_episode": 1.0} for r in (1.0, 3.0)]
>>> s = summarize(rows)[0]
>>> s["agent"], s["n_trials"], s["mean_reward"], round(s["mean_reward_half_width"], 2)
('a', 2, 2.0, 31.82)
>>> print(summary_markdown(rows, metrics=["mean_reward"]))
### Mean episode reward
<BLANKLINE>
| agent | 1 |
|---|---|
| a | 2.00 ± 31.82 |
<BLANKLINE>
Cells: mean ± half-width of the 98% confidence interval over 2 trials (Student's t).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "METRICS",
    "OPTIONAL_METRICS",
    "shown_metrics",
    "compact_markdown",
    "summarize",
    "summary_markdown",
    "paired_markdown",
    "confidence_half_width",
    "AGENT_LABELS",
    "agent_label",
]

#: Metric column -> (title, scale for display, format).
METRICS = {
    "frac_episodes_with_request": (
        "Percent of episodes with at least one request",
        100.0,
        "{:.1f}",
    ),
    "requests_per_episode": ("Requests per episode", 1.0, "{:.2f}"),
    "mean_reward": ("Mean episode reward", 1.0, "{:.2f}"),
    "frac_episodes_failed": ("Percent of episodes that failed", 100.0, "{:.1f}"),
    "failures_per_episode": ("Failure steps per episode", 1.0, "{:.2f}"),
}

#: Metrics shown only where some row has a nonzero value (no failures: no failure table).
OPTIONAL_METRICS = ("frac_episodes_failed", "failures_per_episode")


def shown_metrics(rows: Sequence[dict], metrics: Sequence[str] | None = None) -> list[str]:
    """The metrics to show: ``metrics`` (default :data:`METRICS`) present in the rows,
    an optional one only where it is not all zero.

    Examples
    --------
    >>> shown_metrics([{"mean_reward": 1.0, "frac_episodes_failed": 0.0}])
    ['mean_reward']
    >>> shown_metrics([{"mean_reward": 1.0, "frac_episodes_failed": 0.25}])
    ['mean_reward', 'frac_episodes_failed']
    """
    metrics = list(METRICS) if metrics is None else list(metrics)
    out = []
    for m in metrics:
        if not rows or m not in rows[0]:
            continue
        if m in OPTIONAL_METRICS and not any(float(r[m]) != 0.0 for r in rows):
            continue
        out.append(m)
    return out


#: Display names of the taxi agents (others are shown as they are).
AGENT_LABELS = {
    "expert": "Expert",
    "imitation": "Imitation",
    "nearest_neighbor": "Nearest Neighbor",
    "factored_batch_rl": "Factored Batch RL",
    "reco_dynamic": "Dynamic RECO",
    "reco_safe": "Safe Dynamic RECO",
    "d3rlpy_bc": "d3rlpy DiscreteBC",
    "d3rlpy_cql": "d3rlpy DiscreteCQL",
    "d3rlpy_bcq": "d3rlpy DiscreteBCQ",
}


def agent_label(name: str) -> str:
    """Display name of an agent (``reco_xy`` -> ``RECO xy``; ``X+aggregation`` -> ``X + aggregation``).

    Examples
    --------
    >>> agent_label("reco_dynamic+aggregation"), agent_label("d3rlpy_cql")
    ('Dynamic RECO + aggregation', 'd3rlpy DiscreteCQL')
    """
    base, plus, extra = name.partition("+")
    if plus:
        return f"{agent_label(base)} + {extra}"
    if name in AGENT_LABELS:
        return AGENT_LABELS[name]
    if name.startswith("reco_"):
        return f"RECO {name[5:]}"
    return name


def confidence_half_width(values, confidence: float = 0.98) -> float:
    """Half-width of the t confidence interval of the mean (``nan`` for fewer than 2 values).

    The quantile is ``scipy.stats.t.ppf``'s own function, ``scipy.special.stdtrit``
    (without importing ``scipy.stats``: 0.7 s).
    """
    from scipy.special import stdtrit

    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        return float("nan")
    sd = v.std(ddof=1)
    return float(stdtrit(len(v) - 1, 0.5 + confidence / 2.0) * sd / np.sqrt(len(v)))


def _groups(rows: Sequence[dict], x: str = "n_trajectories"):
    agents: list[str] = []
    sizes: set[int] = set()
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in rows:
        a, n = str(r["agent"]), int(r[x])
        if a not in agents:
            agents.append(a)
        sizes.add(n)
        groups.setdefault((a, n), []).append(r)
    return agents, sorted(sizes), groups


def summarize(
    rows: Sequence[dict],
    metrics: Sequence[str] | None = None,
    confidence: float = 0.98,
    x: str = "n_trajectories",
) -> list[dict]:
    """One record per (agent, ``x``): ``n_trials``, and per metric its mean and CI.

    Each metric ``m`` gives keys ``m``, ``m_half_width``, ``m_low``, ``m_high``
    (default metrics: those of :data:`METRICS` the rows have). Agents keep the
    order of their first appearance; the values of ``x`` (an integer column:
    the data size by default, the episode index of the deployment experiment)
    are ascending.
    """
    if metrics is None:
        metrics = [m for m in METRICS if rows and m in rows[0]]
    agents, sizes, groups = _groups(rows, x)
    out = []
    for a in agents:
        for n in sizes:
            g = groups.get((a, n))
            if not g:
                continue
            rec = {"agent": a, x: n, "n_trials": len(g)}
            for m in metrics:
                v = np.array([float(r[m]) for r in g])
                mean, hw = float(v.mean()), confidence_half_width(v, confidence)
                rec.update(
                    {m: mean, f"{m}_half_width": hw, f"{m}_low": mean - hw, f"{m}_high": mean + hw}
                )
            out.append(rec)
    return out


def _table_head(columns: Sequence) -> list[str]:
    """The header and rule of a markdown table with an ``agent`` column, then ``columns``."""
    return [
        "| agent | " + " | ".join(str(c) for c in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]


def _mean_pm(mean: float, half_width: float, fmt: str) -> str:
    """``mean ± half_width`` in ``fmt`` (the mean alone where the half-width is NaN)."""
    return fmt.format(mean) + ("" if np.isnan(half_width) else " ± " + fmt.format(half_width))


def summary_markdown(
    rows: Sequence[dict],
    metrics: Sequence[str] | None = None,
    confidence: float = 0.98,
    title: str | None = None,
    labels: dict | None = None,
    x: str = "n_trajectories",
) -> str:
    """Markdown tables (agents x data sizes), one per metric, cells ``mean ± half-width``.

    ``labels`` maps a metric to ``(title, display scale, format)`` (default:
    :data:`METRICS`); by default the metrics are :func:`shown_metrics` of the labels.
    ``x`` is the integer column of the table's columns (default: the data size).
    """
    labels = METRICS if labels is None else labels
    metrics = shown_metrics(rows, list(labels)) if metrics is None else list(metrics)
    summ = summarize(rows, metrics, confidence, x)
    agents, sizes, _ = _groups(rows, x)
    by = {(s["agent"], s[x]): s for s in summ}
    lines = [f"## {title}", ""] if title else []
    for m in metrics:
        head, scale, fmt = labels.get(m, (m, 1.0, "{:.3g}"))
        lines += [f"### {head}", ""] + _table_head(sizes)
        for a in agents:
            cells = []
            for n in sizes:
                s = by.get((a, n))
                if s is None:
                    cells.append("")
                    continue
                cells.append(_mean_pm(s[m] * scale, s[f"{m}_half_width"] * scale, fmt))
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
        lines.append("")
    trials = sorted({s["n_trials"] for s in summ})
    tr = str(trials[0]) if len(trials) == 1 else f"{trials[0]}-{trials[-1]}"
    lines.append(
        f"Cells: mean ± half-width of the {confidence:.0%} confidence interval over {tr} trials (Student's t)."
    )
    return "\n".join(lines)


def paired_markdown(
    rows: Sequence[dict],
    metrics: Sequence[str],
    baseline: str = "imitation",
    confidence: float = 0.98,
    labels: dict | None = None,
    skip: Sequence[str] = ("expert",),
) -> str:
    """Per agent and data size, the difference to ``baseline`` paired by trial.

    Every trial runs all agents on the same data and test starts, so the
    per-trial differences are the fair comparison: a cell is ``mean ±
    half-width`` of their ``confidence`` interval and ``(k/n)``, the number
    of trials in which the agent is above the baseline.

    Examples
    --------
    >>> rows = [{"agent": a, "n_trajectories": 5, "trial": t, "success_rate": v}
    ...         for t, (i, r) in enumerate([(0.5, 0.7), (0.6, 0.7), (0.4, 0.6)])
    ...         for a, v in (("imitation", i), ("reco_x", r))]
    >>> print(paired_markdown(rows, ["success_rate"], labels={"success_rate": ("Success", 100.0, "{:.1f}")}))
    ### Success: difference to imitation, paired by trial
    <BLANKLINE>
    | agent | 5 |
    |---|---|
    | reco_x | 16.7 ± 23.2 (3/3) |
    <BLANKLINE>
    Cells: mean ± half-width of the 98% confidence interval of the per-trial difference (Student's t), and (k/n): the trials in which the agent is above imitation.
    """
    labels = METRICS if labels is None else labels
    agents, sizes, groups = _groups(rows)
    others = [a for a in agents if a != baseline and a not in skip]
    if baseline not in agents or not others:
        return ""
    lines = []
    for m in metrics:
        head, scale, fmt = labels.get(m, (m, 1.0, "{:.3g}"))
        lines += [f"### {head}: difference to {baseline}, paired by trial", ""]
        lines += _table_head(sizes)
        for a in others:
            cells = []
            for n in sizes:
                base = {int(r["trial"]): float(r[m]) for r in groups.get((baseline, n), [])}
                mine = {int(r["trial"]): float(r[m]) for r in groups.get((a, n), [])}
                common = sorted(set(base) & set(mine))
                if not common:
                    cells.append("")
                    continue
                d = np.array([mine[t] - base[t] for t in common]) * scale
                hw = confidence_half_width(d, confidence)
                cells.append(_mean_pm(d.mean(), hw, fmt) + f" ({int(np.sum(d > 0))}/{len(d)})")
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
        lines.append("")
    lines.append(
        f"Cells: mean ± half-width of the {confidence:.0%} confidence interval of the per-trial "
        f"difference (Student's t), and (k/n): the trials in which the agent is above {baseline}."
    )
    return "\n".join(lines)


def key_sizes(sizes: Sequence[int]) -> list[int]:
    """The data sizes a compact table shows: 10, 80 and 150 when swept, else first, middle and last."""
    sizes = sorted(set(int(n) for n in sizes))
    chosen = [n for n in (10, 80, 150) if n in sizes]
    if len(chosen) < 3:
        chosen = sorted({sizes[0], sizes[len(sizes) // 2], sizes[-1]})
    return chosen


def compact_markdown(
    rows: Sequence[dict], sizes: Sequence[int] | None = None, confidence: float = 0.98
) -> str:
    """One table, one row per agent: percent of episodes with a request and mean reward at a few sizes.

    Where some episode failed (``frac_episodes_failed``), the percent of failed
    episodes is shown too.

    Examples
    --------
    >>> rows = [{"agent": "reco_xy", "n_trajectories": n, "mean_reward": 7.0,
    ...          "frac_episodes_with_request": 0.25, "requests_per_episode": 1.0} for n in (10, 10)]
    >>> print(compact_markdown(rows))
    | agent | % requests @10 | reward @10 |
    |---|---|---|
    | RECO xy (`reco_xy`) | 25.0 ± 0.0 | 7.00 ± 0.00 |
    """
    columns = [("frac_episodes_with_request", "% requests", 100.0, "{:.1f}")]
    columns.append(("mean_reward", "reward", 1.0, "{:.2f}"))
    if shown_metrics(rows, ["frac_episodes_failed"]):
        columns.append(("frac_episodes_failed", "% failed", 100.0, "{:.1f}"))
    summ = summarize(rows, [c[0] for c in columns], confidence)
    agents, all_sizes, _ = _groups(rows)
    sizes = key_sizes(all_sizes) if sizes is None else list(sizes)
    by = {(s["agent"], s["n_trajectories"]): s for s in summ}

    def cell(s, m, scale, fmt):
        return _mean_pm(s[m] * scale, s[f"{m}_half_width"] * scale, fmt)

    lines = _table_head([f"{title} @{n}" for n in sizes for _, title, _, _ in columns])
    for a in agents:
        cells = []
        for n in sizes:
            s = by.get((a, n))
            cells += (
                [""] * len(columns)
                if s is None
                else [cell(s, m, scale, fmt) for m, _, scale, fmt in columns]
            )
        lines.append(f"| {agent_label(a)} (`{a}`) | " + " | ".join(cells) + " |")
    return "\n".join(lines)
