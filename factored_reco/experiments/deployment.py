"""The deployment experiment: K episodes in sequence, a scripted supervisor answering, agents learning from it.

``factored-reco experiment deployment MODEL [--expert MODULE:FUNCTION]`` (any
tabular model file with an ``[model] env``). Per trial, an agent is fitted on
``n`` expert trajectories (the data set of cell ``(n, trial)`` of the tabular
experiment, :func:`~factored_reco.experiments.tabular.cell_inputs`) and
deployed for ``episodes`` episodes in sequence from the cell's test start
states; the expert answers every request. The expert is the tabular
experiment's: the user's (``expert``, behind
:class:`~factored_reco.data.user_expert.CheckedExpert`; it demonstrates and
it answers), or where the environment has a transition table ``P`` and none
is given, the optimal policy of ``P``. With ``P`` the episodes step its numpy
copy; without it they step the environment itself (``env.step``, each
episode reset with its seed:
:func:`~factored_reco.experiments.rollouts.rollout_env_tables`). With
*aggregation* (``<agent>+aggregation``) the answers of each episode are added
to the agent's data before the next episode (``agent.update``): HG-DAgger's
rule, labelling only the states where the learner asks. Without it, the agent
stays as fitted, so its requests per episode stay flat.

Agents: ``imitation``, ``reco_dynamic``, ``reco_safe`` and ``reco_<abstraction>``,
each alone or with ``+aggregation``; default: ``imitation``, ``reco_dynamic``
and ``reco_safe``, with and without aggregation.

Outputs (``--out DIR``): ``results.csv`` with one row per (agent, data size,
trial, episode index): ``requests``, ``reward``, ``failed`` (at least one
failure step, by the tabular experiment's definition:
:func:`~factored_reco.experiments.tabular.failure_outcomes`), ``failures``
(failure steps),
``steps``, the size of ``S_D`` after the episode, and how the agent was
refitted (``refits_full``, ``refits_columns``, ``refits_unchanged``:
recovery MDPs solved again, solved again on some contexts, reused;
``update_seconds``); ``summary.md``; ``figure.png`` (requests and reward per
episode against the episode index, 98% confidence intervals over trials).

Randomness: as the tabular experiment (:mod:`factored_reco.experiments.tabular`):
episode ``k`` of agent ``A`` in cell ``(n, trial)`` uses the ``k``-th key of
``agent_seed(roll_seed, A)``, so a row does not depend on the other agents,
trials or the batching.

Examples
--------
>>> cfg = DeploymentConfig(model="hazard_grid", trajectories=(1,), trials=2, episodes=4,
...                        agents=("reco_dynamic+aggregation",)).validate()
>>> rows = run(cfg, progress=False)
>>> [(r["trial"], r["episode"], r["requests"]) for r in rows][:4]
[(0, 0, 4), (0, 1, 9), (0, 2, 0), (0, 3, 0)]
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write_text
from factored_reco.agents.imitation import ImitationPolicy
from factored_reco.agents.reco import RecoAgent
from factored_reco.base import REQUEST
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError
from factored_reco.experiments._inputs import fingerprint
from factored_reco.experiments._tabular_context import stepper as _stepper
from factored_reco.experiments.config import ExperimentConfig
from factored_reco.experiments.plots import plot_curves
from factored_reco.experiments.rollouts import (
    PolicyTable,
    episode_keys,
    rollout_env_tables,
    rollout_tables,
)
from factored_reco.experiments.runner import run_in_folder, trial_tasks
from factored_reco.experiments.summary import summary_markdown
from factored_reco.experiments.tabular import (
    TabularConfig,
    _context,
    _failure_text,
    agent_seed,
    cell_inputs,
    failure_judge_of,
    failure_outcomes,
)

__all__ = [
    "DeploymentConfig",
    "COLUMNS",
    "QUICK",
    "AGGREGATION",
    "run",
    "write_outputs",
    "first_last_tenth",
]

#: Suffix of an agent name that adds the answers to its data after each episode.
AGGREGATION = "+aggregation"

#: The deployed agents (each also with :data:`AGGREGATION`), besides ``reco_<abstraction>``.
BASE_AGENTS = ("imitation", "reco_dynamic", "reco_safe")

#: Columns of ``results.csv``.
COLUMNS = (
    "agent",
    "n_trajectories",
    "trial",
    "episode",
    "requests",
    "reward",
    "failed",
    "failures",
    "steps",
    "n_states_in_data",
    "refits_full",
    "refits_columns",
    "refits_unchanged",
    "update_seconds",
    "model",
    "start",
    "gamma_o",
    "max_steps",
    "seed",
)

#: ``--quick``: 10 trials of 40 deployment episodes.
QUICK = {"trials": 10, "episodes": 40, "quick": True}


@dataclass
class DeploymentConfig(ExperimentConfig):
    """Configuration of the deployment experiment (empty fields: from the model)."""

    model: str = ""
    """Model name or file; its ``[model] env`` names the gymnasium environment (with or without a ``P`` table)."""
    expert: str = ""
    """The expert ``package.module:function`` (``--expert``): demonstrator and the supervisor that answers, asked on the value indices (empty: the optimal policy of the environment's ``P`` table, which an environment without one cannot give)."""
    trajectories: tuple[int, ...] = (10,)
    """Expert trajectories the agents start from (one run of deployment episodes per size)."""
    trials: int = 30
    """Trials per data size (a fresh data set and fresh start states each)."""
    episodes: int = 100
    """Deployment episodes in sequence per trial (K)."""
    agents: tuple[str, ...] = ()
    """Agents: ``imitation``, ``reco_dynamic``, ``reco_safe``, ``reco_<abstraction>``, each optionally with ``+aggregation`` (empty: the first three, with and without)."""
    gamma_o: float = 0.95
    """Discount of the recovery MDPs."""
    seed: int = 0
    """Master seed (the tabular experiment's: the same data sets and start states)."""
    start: str = "reset"
    """Start states: ``reset`` (the environment's reset distribution) or ``uniform`` (needs ``P``)."""
    max_steps: int = 0
    """Episode cap (0: the environment's registered ``max_episode_steps``, 200 where it registers none)."""
    greedy_imitation: bool = False
    """Imitation takes the most frequent action instead of sampling by counts."""
    trials_per_task: int = 10
    """Trials batched into one task (a speed setting; results do not depend on it)."""
    allow_env_module: tuple[str, ...] = ()
    """Modules allowed to be imported to register the model's environment (``--allow-env-module``)."""
    quick: bool = False
    """Whether this is ``--quick``'s reduced grid (a label: the summary and the terminal say so)."""

    def tabular(self):
        """The tabular experiment's configuration of the same cells (data sets, start states)."""

        return TabularConfig(
            model=self.model,
            expert=self.expert,
            trajectories=self.trajectories,
            trials=self.trials,
            episodes=self.episodes,
            gamma_o=self.gamma_o,
            seed=self.seed,
            start=self.start,
            max_steps=self.max_steps,
            agents=("expert",),
            greedy_imitation=self.greedy_imitation,
            allow_env_module=self.allow_env_module,
        )

    def validate(self) -> DeploymentConfig:
        """Check ranges and names; returns a copy with every empty field filled.

        Raises
        ------
        ConfigError, ModelFileError
        """

        self.check_sweep(("trials", "episodes", "trials_per_task"))
        # the tabular experiment's checks: the environment, the start rule against P, the
        # expert (needed without P) asked once, before any work
        tab = self.tabular().validate()
        model = _context(tab.model, tab.allow_env_module, tab.expert)[0]
        bases = list(BASE_AGENTS) + [f"reco_{a}" for a in model.abstractions]
        allowed = [a for b in bases for a in (b, b + AGGREGATION)]
        agents = self.agents or tuple(a for b in BASE_AGENTS for a in (b + AGGREGATION, b))
        for a in agents:
            if a not in allowed:
                raise ConfigError(f"unknown agent {a!r} (allowed: {', '.join(allowed)})")
        if len(set(agents)) != len(agents):
            raise ConfigError(f"agents lists an agent twice: {list(agents)}")
        if any(a.startswith("reco_") for a in agents) and not model.abstractions:
            raise ConfigError(
                f"{model.source}: the RECO agents need declared abstractions ([abstractions])"
            )
        self.check_capacity(len(self.trajectories) * self.trials * self.episodes * len(agents))
        return dataclasses.replace(self, agents=agents, max_steps=tab.max_steps)


def quick_config(**overrides) -> DeploymentConfig:
    """A :class:`DeploymentConfig` on the reduced grid of ``--quick``."""
    return DeploymentConfig(**(QUICK | overrides))


def config_tag(cfg: DeploymentConfig) -> str:
    """The content key of the configuration, every task carries it (:func:`~factored_reco.experiments._inputs.fingerprint`)."""
    return fingerprint(cfg.validate().to_dict()).key


# ------------------------------------------------------------------------ agents


def _make(name: str, model, data, cfg: DeploymentConfig):
    base = name.partition("+")[0]
    if base == "imitation":
        return ImitationPolicy(greedy=cfg.greedy_imitation).fit(data)
    selection = {"reco_dynamic": "declared", "reco_safe": "safe"}.get(base, [base[len("reco_") :]])
    return RecoAgent(model, data, selection, gamma=cfg.gamma_o, greedy=cfg.greedy_imitation)


def _table(agent, states: np.ndarray, expert_actions: np.ndarray, n_actions: int) -> PolicyTable:
    """The agent over every ground state (its ``action_probabilities``), the expert on requests."""
    probs = agent.action_probabilities(states)
    requested = probs[:, REQUEST] > 0  # imitation and RECO ask with probability 0 or 1
    return PolicyTable.supervised(probs[:, :n_actions], requested, expert_actions)


# ------------------------------------------------------------------------ tasks


def _supervisor_actions(dyn, expert, n_states: int) -> np.ndarray:
    """The expert's action in every state where ``P`` tabulates it; without ``P`` a placeholder.

    Without ``P`` the expert is asked as the episodes run
    (:func:`~factored_reco.experiments.rollouts.rollout_env_tables`), so the
    tables' requesting rows are never read.
    """
    if dyn is not None:
        return expert.actions_
    return np.zeros(n_states, dtype=np.int64)


def _deployment_episode(cfg: DeploymentConfig, context: tuple, runs: list, k: int):
    """Episode ``k`` of every deployed agent at once, the expert answering; logs the requests.

    ``context`` is ``(model, dyn, expert, states, failure, judge)``: with ``P`` the
    episodes step its tables (:func:`~factored_reco.experiments.rollouts.rollout_tables`),
    without it the environment (:func:`~factored_reco.experiments.rollouts.rollout_env_tables`,
    the cell's reset seeds as start states).
    """
    model, dyn, expert, states, failure, judge = context
    sup = _supervisor_actions(dyn, expert, len(states))
    tables = [_table(r[2], states, sup, model.n_actions) for r in runs]
    covered = np.zeros((len(runs), len(states)), dtype=bool)
    for i, r in enumerate(runs):
        covered[i, getattr(r[2], "imitation_", r[2]).data_.visited_ids] = True
    starts = np.array([r[3][k] for r in runs], dtype=np.int64)
    keys = np.array([r[4][k] for r in runs], dtype=np.uint64)
    takeover = np.array([r[5] for r in runs], dtype=bool)
    if dyn is None:
        return rollout_env_tables(
            _stepper(cfg.model, tuple(cfg.allow_env_module), cfg.max_steps),
            tables,
            starts,
            table_index=np.arange(len(runs)),
            keys=keys,
            supervisor=expert,
            judge=judge,
            log_requests=True,
            takeover=takeover,
            covered=covered,
        )
    return rollout_tables(
        dyn,
        tables,
        starts,
        table_index=np.arange(len(runs)),
        keys=keys,
        max_steps=cfg.max_steps,
        log_requests=True,
        takeover=takeover,
        covered=covered,
        supervisor_actions=sup,
        failure=failure,
    )


def _deployment_context(cfg: DeploymentConfig) -> tuple:
    """``(model, dynamics or None, expert, states, failure, judge)``: what every episode of ``cfg`` needs.

    The tabular experiment's context (:func:`~factored_reco.experiments.tabular._context`:
    the model, the environment's ``P`` table or None, the expert, every
    ground state), with the model's failure rule in the form its rollouts
    take: the outcomes' table with ``P``
    (:func:`~factored_reco.experiments.tabular.failure_outcomes`), else a
    judge of each step (:func:`~factored_reco.experiments.tabular.failure_judge_of`).
    """
    tab = cfg.tabular()
    model, dyn, expert, _, states = _context(cfg.model, cfg.allow_env_module, cfg.expert)
    judge = failure_judge_of(tab) if dyn is None else None
    return model, dyn, expert, states, failure_outcomes(tab), judge


def _run_task(config: dict, task: dict) -> list[dict]:
    """The trials ``[trial_start, trial_stop)`` of one data size, every agent, every episode."""

    cfg = DeploymentConfig(**config)
    tab = cfg.tabular()
    context = _deployment_context(cfg)
    model = context[0]
    n = int(task["n_trajectories"])
    # one deployed agent per (trial, agent name)
    runs = []  # (trial, name, agent, starts, keys, aggregate)
    for trial in range(int(task["trial_start"]), int(task["trial_stop"])):
        data, starts, roll_ss = cell_inputs(tab, n, trial)
        for name in cfg.agents:
            agent = _make(name, model, data, cfg)
            keys = episode_keys(agent_seed(roll_ss, name), cfg.episodes)
            runs.append((trial, name, agent, starts, keys, name.endswith(AGGREGATION)))
    return _deploy_runs(cfg, context, runs, n)


def _answers(model, states: np.ndarray, log: dict, mine: np.ndarray, k: int) -> Dataset:
    """The supervisor's answers of episode ``k`` to one agent (its rows ``mine`` of the request log)."""
    m = int(mine.sum())
    return Dataset(
        model,
        states[log["state"][mine]],
        log["action"][mine],
        states[log["next_state"][mine]],
        log["reward"][mine],
        log["terminated"][mine],
        np.full(m, k, dtype=np.int64),
        np.ones(m, dtype=bool),
        failed=log["failed"][mine],
        source="<answers>",
    )


def _deploy_runs(cfg: DeploymentConfig, context: tuple, runs: list, n: int) -> list[dict]:
    """The ``cfg.episodes`` episodes in sequence of every run, the expert answering; the rows.

    ``runs`` holds ``(trial, agent name, fitted agent, start states, episode
    keys, aggregate)`` per deployed agent: episode ``k`` of a run starts from
    its ``k``-th start state (a state id with ``P``, a reset seed without)
    and draws with its ``k``-th key; an aggregating agent learns the
    answers of episode ``k`` (``agent.update``) before episode ``k + 1``.
    ``context`` is :func:`_deployment_context`'s; ``n`` the data size the
    rows name. Rows in (agent, trial, episode) order.
    """
    model, states = context[0], context[3]
    rows = []
    for k in range(cfg.episodes):
        out = _deployment_episode(cfg, context, runs, k)
        log = out.request_log
        for i, (trial, name, agent, _, _, aggregate) in enumerate(runs):
            kinds = {"full": 0, "columns": 0, "unchanged": 0}
            seconds = 0.0
            mine = log["episode"] == i
            if aggregate and mine.any():
                t0 = time.perf_counter()
                agent.update(_answers(model, states, log, mine, k))
                seconds = time.perf_counter() - t0
                for info in getattr(agent, "last_update_", {}).get("abstractions", {}).values():
                    kinds[info["kind"]] += 1
            failures = int(out.failures[i])
            rows.append(
                {
                    "agent": name,
                    "n_trajectories": n,
                    "trial": trial,
                    "episode": k,
                    "requests": int(out.requests[i]),
                    "reward": float(out.returns[i]),
                    "failed": int(failures > 0),
                    "failures": failures,
                    "steps": int(out.steps[i]),
                    "n_states_in_data": int(getattr(agent, "imitation_", agent).data_.n_visited),
                    "refits_full": kinds["full"],
                    "refits_columns": kinds["columns"],
                    "refits_unchanged": kinds["unchanged"],
                    "update_seconds": seconds,
                    "model": model.name,
                    "start": cfg.start,
                    "gamma_o": cfg.gamma_o,
                    "max_steps": cfg.max_steps,
                    "seed": cfg.seed,
                }
            )
    # rows in (agent, trial, episode) order, whatever the loop order
    order = {name: j for j, name in enumerate(cfg.agents)}
    rows.sort(key=lambda r: (order[r["agent"]], r["trial"], r["episode"]))
    return rows


def run(
    config: DeploymentConfig,
    out_dir=None,
    n_jobs: int = 1,
    backend: str = "auto",
    scheduler: str | None = None,
    progress: bool = True,
    command: str | None = None,
    log=None,
) -> list[dict]:
    """Run the experiment; returns the rows (one per agent, data size, trial and episode).

    With ``out_dir``, writes ``results.csv``, ``summary.md``, ``figure.png`` and
    ``config.json`` there, and resumes an interrupted run of the same
    configuration (:func:`~factored_reco.experiments.runner.run_in_folder`:
    parts keyed by content, ``log`` gets the run's notes).
    """

    cfg = config.validate()
    conf = cfg.to_dict()
    inputs = fingerprint(conf, given=config.to_dict())
    return run_in_folder(
        functools.partial(_run_task, conf),
        trial_tasks(cfg.trajectories, cfg.trials, cfg.trials_per_task, inputs.key),
        conf,
        out_dir,
        inputs=inputs,
        log=log,
        write=lambda rows: write_outputs(rows, out_dir, cfg, command),
        n_jobs=n_jobs,
        backend=backend,
        scheduler=scheduler,
        progress=progress,
        description=f"{_context(cfg.model, cfg.allow_env_module, cfg.expert)[0].name} deployment tasks",
        columns=COLUMNS,
    )


# ----------------------------------------------------------------------- outputs


def first_last_tenth(rows, episodes: int) -> list[dict]:
    """Per (agent, data size, trial): mean requests in the first and last tenth of the episodes, and totals.

    Returns rows with ``agent``, ``n_trajectories``, ``trial``,
    ``requests_first_tenth``, ``requests_last_tenth``, ``requests_total``,
    ``reward_mean``, ``failed_share``, ``failures_per_episode``, ``refits_full``, ``refits_columns``,
    ``update_ms`` (mean per update).
    """
    tenth = max(1, episodes // 10)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["agent"], int(r["n_trajectories"]), int(r["trial"])), []).append(r)
    out = []
    for (agent, n, trial), g in groups.items():
        g = sorted(g, key=lambda r: int(r["episode"]))
        req = np.array([float(r["requests"]) for r in g])
        # an aggregating agent updates after every episode in which it asked (imitation has
        # no recovery MDPs, hence no refits to count its updates by)
        updates = int(np.count_nonzero(req > 0)) if agent.endswith(AGGREGATION) else 0
        out.append(
            {
                "agent": agent,
                "n_trajectories": n,
                "trial": trial,
                "requests_first_tenth": float(req[:tenth].mean()),
                "requests_last_tenth": float(req[-tenth:].mean()),
                "requests_total": float(req.sum()),
                "reward_mean": float(np.mean([float(r["reward"]) for r in g])),
                "failed_share": float(np.mean([float(r["failed"]) for r in g])),
                # rows written before the failures column count as one failure per failed episode
                "failures_per_episode": float(
                    np.mean([float(r.get("failures", r["failed"])) for r in g])
                ),
                "refits_full": float(sum(int(r["refits_full"]) for r in g)),
                "refits_columns": float(sum(int(r["refits_columns"]) for r in g)),
                "update_ms": 1000.0 * sum(float(r["update_seconds"]) for r in g) / max(updates, 1),
            }
        )
    return out


#: The summary's per-trial metrics: (title, scale, format).
SUMMARY_METRICS = {
    "requests_first_tenth": ("Requests per episode, first tenth of the episodes", 1.0, "{:.2f}"),
    "requests_last_tenth": ("Requests per episode, last tenth of the episodes", 1.0, "{:.2f}"),
    "requests_total": ("Requests in all episodes", 1.0, "{:.1f}"),
    "reward_mean": ("Mean episode reward", 1.0, "{:.2f}"),
    "failed_share": ("Percent of episodes that failed", 100.0, "{:.1f}"),
    "failures_per_episode": ("Failure steps per episode", 1.0, "{:.2f}"),
    "refits_full": ("Recovery MDPs solved again in full (all episodes)", 1.0, "{:.1f}"),
    "refits_columns": (
        "Recovery MDPs re-solved on some contexts only (all episodes)",
        1.0,
        "{:.1f}",
    ),
    "update_ms": ("Milliseconds per update (agent.update)", 1.0, "{:.2f}"),
}


def _binned(rows, width: int) -> list[dict]:
    """Per (agent, trial): requests and reward averaged over bins of ``width`` episodes."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        b = int(r["episode"]) // width
        groups.setdefault((r["agent"], int(r["n_trajectories"]), int(r["trial"]), b), []).append(r)
    return [
        {
            "agent": a,
            "n_trajectories": n,
            "trial": t,
            "episode": b * width + 1,
            "requests": float(np.mean([float(r["requests"]) for r in g])),
            "reward": float(np.mean([float(r["reward"]) for r in g])),
            "failed": float(np.mean([float(r["failed"]) for r in g])),
        }
        for (a, n, t, b), g in groups.items()
    ]


def write_outputs(rows, out_dir, cfg: DeploymentConfig, command: str | None = None) -> dict:
    """Write ``summary.md`` and ``figure.png`` from the rows; returns the paths of the four outputs."""

    cfg = cfg.validate()
    name = _context(cfg.model, cfg.allow_env_module, cfg.expert)[0].name
    out = Path(out_dir)
    per_trial = first_last_tenth(rows, cfg.episodes)
    metrics = [
        m
        for m in SUMMARY_METRICS
        if m not in ("failed_share", "failures_per_episode")
        or any(r["failed_share"] for r in per_trial)
    ]
    if not any(r["refits_full"] or r["refits_columns"] for r in per_trial):
        metrics = [m for m in metrics if not m.startswith("refits") and m != "update_ms"]
    expert = f"`{cfg.expert}`" if cfg.expert else "the optimal policy of the environment's P table"
    text = (
        f"# {name}: deployment, {cfg.trials} trials x {cfg.episodes} episodes in sequence\n\n"
        + (
            "**A quick run** (`--quick`): fewer trials and episodes, which show the shapes, not "
            "the confidence of the full run (run without `--quick` for it).\n\n"
            if cfg.quick
            else ""
        )
        + f"Model: {cfg.model}; expert (demonstrator, and the supervisor that answers every "
        f"request): {expert}; start states: {cfg.start}; gamma_O = {cfg.gamma_o}; seed "
        f"{cfg.seed}; episodes capped at {cfg.max_steps} steps; `+aggregation`: the answers of "
        "each episode are added to the agent's data before the next (HG-DAgger). The full "
        "configuration is in config.json.\n\n"
        f"A failure is {_failure_text(cfg.tabular())}; an episode fails when one of its steps "
        "does.\n\n"
        + (f"Command: `{command}`\n\n" if command else "")
        + "Columns: expert trajectories the agents start from.\n\n"
        + summary_markdown(per_trial, metrics=metrics, labels=SUMMARY_METRICS)
        + "\n"
    )
    paths = {
        k: out / f
        for k, f in (
            ("results", "results.csv"),
            ("summary", "summary.md"),
            ("figure", "figure.png"),
            ("config", "config.json"),
        )
    }
    atomic_write_text(paths["summary"], text)
    width = max(1, cfg.episodes // 25)
    plot_rows = _binned([r for r in rows if int(r["n_trajectories"]) == cfg.trajectories[0]], width)
    panels = [("requests", "requests per episode", 1.0), ("reward", "mean episode reward", 1.0)]
    if any(float(r["failed"]) for r in plot_rows):
        panels.append(("failed", "% episodes failed", 100.0))
    plot_curves(
        plot_rows,
        paths["figure"],
        x="episode",
        panels=panels,
        xlabel="deployment episode" + (f" (mean over bins of {width})" if width > 1 else ""),
        title=f"{name}: {cfg.trajectories[0]} expert trajectories, then {cfg.episodes} episodes; "
        f"mean over {cfg.trials} trials, shaded: 98% CI",
        dotted=[a for a in cfg.agents if not a.endswith(AGGREGATION)],
    )
    return paths
