"""The continuous navigation experiment (the paper's Figures 5 and 6).

For every number of expert trajectories and every trial: collect
demonstrations that start on the goal's vertical half
(:func:`~factored_reco.envs.navigation.collect_navigation`), fit the
Imitation baseline and continuous RECO (weighted L1, and the pomegranate
density measure as ``reco_density``) on them, and run every agent from the
same test start states anywhere in the arena. A trial's randomness (data,
test starts, learners) comes from ``task_seed(seed, n_trajectories, trial)``.

Outputs (``--out``, default ``results/navigation``): ``results.csv`` (one row
per agent, data size and trial), ``summary.md`` (means with 98% confidence
intervals), ``figure.png`` (Figure 6: mean reward against the number of
trajectories) and ``episode.png`` (Figure 5: one test episode of RECO over the
demonstrations, each action marked by the policy that chose it), and
``config.json``.

Examples
--------
>>> cfg = NavigationConfig(trajectories=(10,), trials=1, episodes=5, ppo_timesteps=1024,
...                        imitation_epochs=50, transition_epochs=50, distances=("l1",))
>>> rows = run(cfg, progress=False)
>>> sorted({r["agent"] for r in rows})
['expert', 'imitation', 'reco']
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write_text
from factored_reco.continuous.distances import MEASURES
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.failures import failure_judge
from factored_reco.exceptions import ConfigError
from factored_reco.experiments.config import ExperimentConfig
from factored_reco.experiments.config import apply_overrides as _apply_overrides
from factored_reco.experiments.plots import plot_episode, save_png
from factored_reco.experiments.runner import (
    read_results_csv,
    run_in_folder,
    task_seed,
    trial_tasks,
)
from factored_reco.experiments.summary import shown_metrics, summarize, summary_markdown
from factored_reco.model.factored_model import load_model

__all__ = [
    "NavigationConfig",
    "quick_config",
    "run",
    "run_task",
    "fit_agents",
    "episode_trace",
    "write_outputs",
    "plot_figure6",
    "plot_episode",
    "summary_text",
    "summary_tables",
    "remake_outputs",
    "COLUMNS",
]

#: Columns of ``results.csv``.
COLUMNS = (
    "agent",
    "n_trajectories",
    "trial",
    "mean_reward",
    "success_rate",
    "crash_rate",
    "timeout_rate",
    "frac_episodes_failed",
    "failures_per_episode",
    "mean_length",
    "frac_recovery_steps",
    "frac_fallback_steps",
    "frac_episodes_with_request",
    "requests_per_episode",
    "transitions",
    "seed",
)

_AGENT_STYLE = {
    "expert": ("Expert", "black", "--"),
    "imitation": ("Imitation", "tab:red", "-"),
    "reco": ("RECO (weighted L1)", "tab:blue", "-"),
    "reco_density": ("RECO (density)", "tab:green", "-"),
    "reco_ensemble": ("RECO (ensemble disagreement)", "tab:purple", "-"),
}


@dataclass
class NavigationConfig(ExperimentConfig):
    """Configuration of the navigation experiment (defaults sized for a few minutes on 2 cores)."""

    trajectories: tuple[int, ...] = (10, 25, 50, 100)
    """Numbers of expert trajectories (data sizes) to sweep."""
    trials: int = 3
    """Trials per data size (fresh data, test starts and learners each); the paper used 200."""
    episodes: int = 100
    """Test episodes per trial, the same start states for every agent."""
    seed: int = 0
    """Master seed; cell (n, trial) uses ``task_seed(seed, n, trial)``."""
    model: str = "navigation"
    """Model file or bundled name (continuous variables with bounds and weights)."""
    abstraction: str = "xyv"
    """Abstraction of RECO (the model's ``{x, y, dx, dy}``)."""
    distances: tuple[str, ...] = ("l1", "density")
    """Out-of-distribution measures, one RECO agent each: ``l1`` -> ``reco``, ``density`` -> ``reco_density``."""
    demo_start: str = "goal_half"
    """Start states of demonstrations: ``goal_half`` (the paper) or ``anywhere``."""
    test_start: str = "anywhere"
    """Start states of test episodes: ``anywhere`` or ``goal_half``."""
    scale: str = "raw"
    """How the model's distance weights apply: ``raw`` (per unit of a variable, the paper) or ``range``."""
    zeta_d: float = 10.0
    """Threshold of ``d(s, D)`` (paper: 10)."""
    zeta_mu: float = 6.0
    """Threshold of ``d_a((s_bar, a), D_bar)`` (paper: 6)."""
    quantile_d: float = 0.02
    """Density measure: share of the data's own states counted as out of distribution (``d``)."""
    quantile_mu: float = 0.02
    """Density measure: the same for the per-action abstract test (``d_a``)."""
    gamma: float = 0.99
    """Discount of the recovery MDP (paper: 0.99)."""
    ppo_timesteps: int = 30_000
    """PPO steps on the recovery simulator (paper: 3e4)."""
    sim_max_steps: int = 50
    """Step limit of a recovery-simulator episode."""
    timeout_reward: float = -1.0
    """Reward at the simulator's step limit."""
    hidden: int = 100
    """Hidden units of the imitation and transition networks (paper: 100)."""
    imitation_epochs: int = 1000
    """Full-batch Adam steps of the imitation network."""
    transition_epochs: int = 1000
    """Full-batch Adam steps of the transition network."""
    figure_trajectories: int = 100
    """Data size of the Figure 5 episode (trial 0)."""

    def agent_names(self) -> list[str]:
        """Agents in result order: expert, imitation, then one RECO per distance."""
        return ["expert", "imitation"] + [_reco_name(d) for d in self.distances]

    def validate(self) -> NavigationConfig:
        """Check ranges and names; returns self.

        Raises
        ------
        ConfigError, AbstractionError, ModelFileError
        """

        self.check_sweep(
            (
                "trials",
                "episodes",
                "ppo_timesteps",
                "sim_max_steps",
                "hidden",
                "imitation_epochs",
                "transition_epochs",
                "figure_trajectories",
            ),
            example="10,50",
        )
        for name in ("demo_start", "test_start"):
            if getattr(self, name) not in ("goal_half", "anywhere"):
                raise ConfigError(
                    f"{name} must be 'goal_half' or 'anywhere'; got {getattr(self, name)!r}"
                )
        if self.scale not in ("raw", "range"):
            raise ConfigError(f"scale must be 'raw' or 'range'; got {self.scale!r}")
        for d in self.distances:
            if d not in MEASURES:
                raise ConfigError(
                    f"distances: unknown distance {d!r} (allowed: {', '.join(MEASURES)})"
                )
        if len(set(self.distances)) != len(self.distances):
            raise ConfigError(f"distances lists a measure twice: {list(self.distances)}")
        model = load_model(self.model)
        if model.n_variables != 6 or model.n_actions != 4 or model.is_discrete:
            raise ConfigError(
                f"{model.source}: the navigation experiment needs the variables (x, y, dx, dy, "
                "goal_x, goal_y) as continuous variables and 4 actions (north, south, west, east)"
            )
        model.abstraction(self.abstraction)
        self.check_capacity(len(self.trajectories) * self.trials * len(self.agent_names()))
        return self


def quick_config(**overrides) -> NavigationConfig:
    """The reduced grid of ``--quick``: 2 sizes x 1 trial, smaller training budgets."""
    base = {
        "trajectories": (25, 100),
        "trials": 1,
        "episodes": 50,
        "ppo_timesteps": 8192,
        "imitation_epochs": 400,
        "transition_epochs": 400,
    }
    base.update(overrides)
    return NavigationConfig(**base)


def _reco_name(distance: str) -> str:
    return "reco" if distance == "l1" else f"reco_{distance}"


# ------------------------------------------------------------------ one trial


@functools.lru_cache(maxsize=2)
def _expert():
    from factored_reco.experts import NavigationExpert

    expert = NavigationExpert()
    expert._fields  # noqa: B018 - build the distance fields once per process
    return expert


def _seeds(cfg: NavigationConfig, n_trajectories: int, trial: int) -> dict:
    """The trial's seeds, all from ``task_seed(seed, n_trajectories, trial)``."""
    data_ss, test_ss, learn_ss = task_seed(cfg.seed, n_trajectories, trial).spawn(3)
    return {
        "data": data_ss,
        "test": test_ss,
        "learner": int(learn_ss.generate_state(1)[0] % (2**31 - 1)),
    }


def fit_agents(cfg: NavigationConfig, n_trajectories: int, trial: int) -> tuple:
    """Data and fitted agents of one trial: ``(data, {agent name: policy}, seeds)``."""
    from factored_reco.continuous.agent import ContinuousImitationAgent, ContinuousReco
    from factored_reco.data.collection import collect_navigation

    model = load_model(cfg.model)
    seeds = _seeds(cfg, n_trajectories, trial)
    expert = _expert()
    data = collect_navigation(
        expert, n_trajectories, np.random.default_rng(seeds["data"]), cfg.demo_start, model
    )
    ls = seeds["learner"]
    imitation = ContinuousImitationAgent(cfg.hidden, cfg.imitation_epochs, seed=ls).fit(data)
    agents = {"expert": expert, "imitation": imitation}
    transition = None
    for d in cfg.distances:
        reco = ContinuousReco(
            model,
            cfg.abstraction,
            distance=d,
            zeta_d=cfg.zeta_d,
            zeta_mu=cfg.zeta_mu,
            scale=cfg.scale,
            quantile_d=cfg.quantile_d,
            quantile_mu=cfg.quantile_mu,
            gamma=cfg.gamma,
            ppo_timesteps=cfg.ppo_timesteps,
            sim_max_steps=cfg.sim_max_steps,
            timeout_reward=cfg.timeout_reward,
            hidden=cfg.hidden,
            imitation_epochs=cfg.imitation_epochs,
            transition_epochs=cfg.transition_epochs,
            seed=ls,
        )
        if transition is None:
            transition = AbstractTransition(
                reco.variables, cfg.hidden, cfg.transition_epochs, seed=ls
            ).fit(data)
        agents[_reco_name(d)] = reco.fit(
            data, imitation=imitation.imitation_, transition=transition
        )
    return data, agents, seeds


def _test_starts(cfg: NavigationConfig, seeds: dict) -> np.ndarray:
    from factored_reco.envs.navigation import sample_starts

    return sample_starts(
        _expert().params, cfg.episodes, np.random.default_rng(seeds["test"]), cfg.test_start
    )


def run_task(config: dict, task: dict) -> list[dict]:
    """The rows of one trial (a task ``{"n_trajectories": n, "trial": t}``)."""
    import torch

    from factored_reco.continuous.agent import FALLBACK, RECOVERY
    from factored_reco.data.collection import rollout_navigation
    from factored_reco.envs.navigation import OUTCOME_CRASH, OUTCOME_GOAL, OUTCOME_TIMEOUT

    torch.set_num_threads(1)
    cfg = NavigationConfig(**config)
    n, trial = int(task["n_trajectories"]), int(task["trial"])
    data, agents, seeds = fit_agents(cfg, n, trial)
    starts = _test_starts(cfg, seeds)
    rows = []
    judge = failure_judge(data.model)  # the model's [failure]: a crash
    for name in cfg.agent_names():
        batch = rollout_navigation(_expert().params, agents[name], starts)
        steps = max(len(batch.sources), 1)
        fails = np.bincount(
            batch.episode, weights=judge(batch.rewards, batch.terminated), minlength=len(starts)
        )
        rows.append(
            {
                "agent": name,
                "n_trajectories": n,
                "trial": trial,
                "mean_reward": float(batch.returns.mean()),
                "success_rate": float(np.mean(batch.outcomes == OUTCOME_GOAL)),
                "crash_rate": float(np.mean(batch.outcomes == OUTCOME_CRASH)),
                "timeout_rate": float(np.mean(batch.outcomes == OUTCOME_TIMEOUT)),
                "frac_episodes_failed": float(np.mean(fails > 0)),
                "failures_per_episode": float(fails.mean()),
                "mean_length": float(batch.lengths.mean()),
                "frac_recovery_steps": float(np.sum(batch.sources == RECOVERY) / steps)
                if name.startswith("reco")
                else 0.0,
                "frac_fallback_steps": float(np.sum(batch.sources == FALLBACK) / steps)
                if name.startswith("reco")
                else 0.0,
                "frac_episodes_with_request": 0.0,  # continuous agents never ask (Definition 7 falls back to pi_D)
                "requests_per_episode": 0.0,
                "transitions": len(data),
                "seed": cfg.seed,
            }
        )
    return rows


def run(
    config: NavigationConfig | None = None,
    out_dir=None,
    n_jobs: int = 1,
    backend: str = "auto",
    scheduler: str | None = None,
    progress: bool = True,
    log=None,
) -> list[dict]:
    """Run every trial; returns the result rows (one per agent, data size and trial).

    With ``out_dir``, records ``config.json`` (refusing a folder that holds
    another configuration's parts), writes each finished trial at once and
    ``results.csv`` at the end, and resumes an interrupted run.
    """
    cfg = (config or NavigationConfig()).validate()
    conf = cfg.to_dict()
    return run_in_folder(
        functools.partial(run_task, conf),
        trial_tasks(cfg.trajectories, cfg.trials),
        conf,
        out_dir,
        n_jobs=n_jobs,
        backend=backend,
        scheduler=scheduler,
        progress=progress,
        log=log,
        description="navigation trials",
        columns=COLUMNS,
    )


# ------------------------------------------------------------------ Figure 5


def episode_trace(cfg: NavigationConfig, n_trajectories: int | None = None, trial: int = 0) -> dict:
    """Refit one trial's agents and pick a test episode of RECO for Figure 5.

    The episode is the test episode that shows recovery best: RECO reached
    the goal where Imitation, from the same start, did not, with the most
    recovery steps (else any success of RECO with recovery steps, else the
    first episode). Returns a dict with the demonstrations, RECO's episode
    (states and action sources) and Imitation's episode from the same start.
    """
    from factored_reco.continuous.agent import RECOVERY
    from factored_reco.data.collection import rollout_navigation
    from factored_reco.envs.navigation import OUTCOME_GOAL

    n = int(n_trajectories if n_trajectories is not None else cfg.figure_trajectories)
    data, agents, seeds = fit_agents(cfg, n, trial)
    starts = _test_starts(cfg, seeds)
    params = _expert().params
    name = _reco_name(cfg.distances[0]) if cfg.distances else "imitation"
    batch = rollout_navigation(params, agents[name], starts)
    imit_all = rollout_navigation(params, agents["imitation"], starts)
    n_rec = np.bincount(batch.episode[batch.sources == RECOVERY], minlength=len(starts))
    win = (batch.outcomes == OUTCOME_GOAL) & (imit_all.outcomes != OUTCOME_GOAL)
    score = (
        4.0 * (win & (n_rec > 0))
        + 2.0 * ((batch.outcomes == OUTCOME_GOAL) & (n_rec > 0))
        + n_rec / (n_rec.max() + 1.0)
    )
    e = int(np.argmax(score))
    imit = rollout_navigation(params, agents["imitation"], starts[e : e + 1])
    return episode_record(name, n, trial, e, data, batch, imit, params.layout)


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


def summary_text(
    rows, cfg: NavigationConfig, command: str | None = None, seconds: float | None = None
) -> str:
    """``summary.md``: the experiment, then tables of means with 98% confidence intervals."""
    head = (
        f"# navigation: {cfg.trials} trials x {cfg.episodes} test episodes per data size\n\n"
        f"Demonstrations start on the goal's half ({cfg.demo_start}), test episodes {cfg.test_start}; "
        f"zeta_D = {cfg.zeta_d}, zeta_mu = {cfg.zeta_mu}, gamma = {cfg.gamma}, PPO {cfg.ppo_timesteps} steps; "
        f"seed {cfg.seed}; the full configuration is in config.json.\n\n"
        + (f"Command: `{command}`\n\n" if command else "")
        + (f"Wall time: {seconds:.0f} s\n\n" if seconds is not None else "")
    )
    return head + summary_tables(rows) + "\n"


def remake_outputs(
    out_dir, with_episode: bool = True, command: str | None = None, seconds: float | None = None
) -> dict[str, Path]:
    """Rebuild ``summary.md``, ``figure.png`` (and ``episode.png``) from ``results.csv`` and ``config.json``.

    Figure 6 needs only the CSV; Figure 5 refits its trial's agents from the
    recorded configuration (deterministic, about one trial's time).
    """

    out = Path(out_dir)
    cfg = NavigationConfig.from_record(json.loads((out / "config.json").read_text())).validate()
    rows = read_results_csv(out / "results.csv")
    trace = episode_trace(cfg) if with_episode else None
    paths = write_outputs(rows, out, cfg, command, seconds, trace)
    if not with_episode and (out / "episode.png").exists():
        paths["episode"] = out / "episode.png"
    return paths


def write_outputs(
    rows,
    out_dir,
    cfg: NavigationConfig,
    command: str | None = None,
    seconds: float | None = None,
    trace: dict | None = None,
) -> dict[str, Path]:
    """Write ``summary.md``, ``figure.png`` and (with ``trace``) ``episode.png``; returns the paths."""

    out = Path(out_dir)
    paths = {
        "results": out / "results.csv",
        "summary": out / "summary.md",
        "figure": out / "figure.png",
        "config": out / "config.json",
    }
    atomic_write_text(paths["summary"], summary_text(rows, cfg, command, seconds))
    plot_figure6(
        rows,
        paths["figure"],
        title=f"navigation: mean over {cfg.trials} trials of {cfg.episodes} test "
        "episodes, shaded: 98% confidence interval",
    )
    if trace is not None:
        paths["episode"] = plot_episode(trace, out / "episode.png")
    return paths


# ------------------------------------------------------------------ configuration


def apply_overrides(cfg: NavigationConfig, assignments) -> NavigationConfig:
    """Apply ``FIELD=VALUE`` strings (``--set``) to a config, converting by the field's type.

    Examples
    --------
    >>> apply_overrides(NavigationConfig(), ["ppo_timesteps=2048", "distances=l1"]).distances
    ('l1',)
    >>> apply_overrides(NavigationConfig(), ["zeta=3"])
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --set 'zeta=3': expected FIELD=VALUE with FIELD one of: trajectories, ...
    """
    return _apply_overrides(cfg, assignments)
