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
from factored_reco.experiments.navigation_report import (
    SUMMARY_METRICS,
    episode_record,
    plot_figure6,
    quick_note,
    summary_tables,
    summary_text,
)
from factored_reco.experiments.plots import plot_episode
from factored_reco.experiments.runner import (
    read_results_csv,
    run_in_folder,
    task_seed,
    trial_tasks,
)
from factored_reco.model.factored_model import load_model

__all__ = [
    "NavigationConfig",
    "QUICK",
    "quick_config",
    "run",
    "run_task",
    "fit_agents",
    "episode_trace",
    "episode_record",
    "write_outputs",
    "plot_figure6",
    "plot_episode",
    "summary_text",
    "summary_tables",
    "quick_note",
    "SUMMARY_METRICS",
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
    quick: bool = False
    """Whether this is ``--quick``'s reduced grid (a label: the summary and the terminal say so)."""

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


#: The reduced grid of ``--quick``: 2 sizes x 1 trial, fewer test episodes, short training, and
#: RECO with the paper's measure only (the density measure's import, fits and slower simulator
#: were half of the run; ``--set distances=l1,density`` adds it back).
QUICK = {
    "trajectories": (25, 100),
    "trials": 1,
    "episodes": 50,
    "ppo_timesteps": 8192,
    "imitation_epochs": 400,
    "transition_epochs": 400,
    "distances": ("l1",),
    "quick": True,
}


def quick_config(**overrides) -> NavigationConfig:
    """A :class:`NavigationConfig` on the reduced grid of ``--quick`` (:data:`QUICK`).

    Examples
    --------
    >>> cfg = quick_config()
    >>> cfg.quick, cfg.trials, cfg.figure_trajectories in cfg.trajectories
    (True, 1, True)
    """
    return NavigationConfig(**(QUICK | overrides))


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


#: The figure's trial (data size ``figure_trajectories``, trial 0) as this process last ran it.
_FIGURE_TRIAL: dict = {}


def _trial(cfg: NavigationConfig, n: int, trial: int) -> dict:
    """One trial: its data, fitted agents, test start states and every agent's test episodes.

    The trial Figure 5 draws (``n == cfg.figure_trajectories``, trial 0) is
    kept in this process, so that :func:`episode_trace` after :func:`run`
    reuses it instead of fitting the same agents again (fitting is
    deterministic: a refit gives the same episodes, as in another process).
    """
    import torch

    from factored_reco.data.collection import rollout_navigation

    key = (json.dumps(cfg.to_dict(), sort_keys=True), int(n), int(trial))
    if _FIGURE_TRIAL.get("key") == key:
        return _FIGURE_TRIAL["trial"]
    torch.set_num_threads(1)
    data, agents, seeds = fit_agents(cfg, n, trial)
    starts = _test_starts(cfg, seeds)
    params = _expert().params
    out = {
        "data": data,
        "agents": agents,
        "starts": starts,
        "batches": {name: rollout_navigation(params, agents[name], starts) for name in agents},
    }
    if int(n) == cfg.figure_trajectories and int(trial) == 0:
        _FIGURE_TRIAL.clear()
        _FIGURE_TRIAL.update(key=key, trial=out)
    return out


def run_task(config: dict, task: dict) -> list[dict]:
    """The rows of one trial (a task ``{"n_trajectories": n, "trial": t}``)."""
    from factored_reco.continuous.agent import FALLBACK, RECOVERY
    from factored_reco.envs.navigation import OUTCOME_CRASH, OUTCOME_GOAL, OUTCOME_TIMEOUT

    cfg = NavigationConfig(**config)
    n, trial = int(task["n_trajectories"]), int(task["trial"])
    done = _trial(cfg, n, trial)
    data, starts = done["data"], done["starts"]
    rows = []
    judge = failure_judge(data.model)  # the model's [failure]: a crash
    for name in cfg.agent_names():
        batch = done["batches"][name]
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
    """Pick a test episode of RECO in one trial for Figure 5 (the trial refitted, or reused after :func:`run`).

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
    done = _trial(cfg.validate(), n, trial)
    data, agents, starts = done["data"], done["agents"], done["starts"]
    params = _expert().params
    name = _reco_name(cfg.distances[0]) if cfg.distances else "imitation"
    batch = done["batches"][name]
    imit_all = done["batches"]["imitation"]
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
