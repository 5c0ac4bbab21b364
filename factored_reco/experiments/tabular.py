"""The tabular experiment on any model file: RECO against the baselines (the paper's Figure 4).

Any tabular model file whose ``[model] env`` names a gymnasium environment
with a transition table ``P`` (gymnasium's toy-text tasks, the bundled
``factored_reco/HazardGrid-v0``, your own registered environment) runs here;
``factored-reco experiment taxi`` is this experiment on ``models/taxi.toml``
with the paper's settings (:mod:`factored_reco.experiments.taxi`).

For every number of expert trajectories ``n`` and every trial, one expert data
set of ``n`` trajectories is collected (the optimal expert of ``P``) and shared
by all agents, which are then tested on the same ``episodes`` start states; a
request is answered by the expert's action and counted. Per (agent, n, trial)
a row records the mean episode reward, the fraction of episodes with at least
one request, the requests per episode and the fraction of *failed* episodes
(docs/reproducing-the-paper.md, "Results columns").

Agents: ``expert`` (the optimal policy), ``imitation`` (requests outside
``S_D``), ``nearest_neighbor`` (in the projection on ``nn_abstraction``,
default: the finest declared abstraction, the one with the largest
``|S_bar|``), ``factored_batch_rl``, ``reco_<abstraction>`` for each configured
abstraction (default: every declared one), ``reco_dynamic`` (Algorithm 1 over
all of them) and ``reco_safe`` (Dynamic RECO over the abstractions the
consistency report calls safe).

Failed episodes. A step is a *failure* by the model's ``[failure]`` rule
(docs/model-format.md, "Failures"); an episode *fails* when one of its steps
is a failure (``frac_episodes_failed``), and ``failures_per_episode`` counts
the failure steps. Without ``[failure]``, the default rule compares with the
best end of one reference drawn once per experiment from its seed
(:func:`failure_reference`), never with each trial's own data.

Start states and episode limits: ``start="reset"`` is the environment's own
reset distribution; ``start="uniform"`` draws from the states an episode can be
in (:meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`).
Episodes are capped at ``max_steps``, by default the environment's registered
``max_episode_steps`` (200 where it registers none).

Randomness. Everything in the cell ``(n, trial)`` derives from
``task_seed(seed, n, trial)``: its data set, its test start states, and each
agent's rollout randomness (an episode key per agent and episode; see
:mod:`factored_reco.experiments.rollouts`). Data sets of different sizes are
independent collections (not nested prefixes), so a cell's numbers do not
depend on which other sizes, trials or agents are in the grid, nor on how
cells are grouped into tasks or spread over workers.

Speed. Every agent is tabulated on all ground states once per cell
(:class:`~factored_reco.experiments.rollouts.PolicyTable`), and the test
episodes of all agents and all trials of a task step together in one
vectorized loop. The single-abstraction RECO agents reuse the recovery
solutions of the Dynamic RECO agent (the same MDPs), so each recovery MDP is
solved once per cell.

Examples
--------
>>> cfg = TabularConfig(model="hazard_grid", trajectories=(5,), trials=2, episodes=10,
...                     agents=("expert", "imitation", "reco_dynamic")).validate()
>>> cfg.abstractions, cfg.nn_abstraction, cfg.max_steps
(('row', 'cell'), 'cell', 50)
>>> rows = run(cfg, progress=False)
>>> [(r["agent"], r["trial"]) for r in rows[:3]]
[('expert', 0), ('imitation', 0), ('reco_dynamic', 0)]
>>> rows[0]["frac_episodes_with_request"], rows[0]["frac_episodes_failed"]
(0.0, 0.0)
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write_text
from factored_reco.data.user_expert import expert_spec
from factored_reco.exceptions import ConfigError
from factored_reco.experiments._inputs import fingerprint
from factored_reco.experiments._tabular_agents import (
    PEERS,
    agent_seed,
    cell_tables,
    fbrl_class,
    nn_variables,
)
from factored_reco.experiments._tabular_context import check_task, context
from factored_reco.experiments._tabular_context import stepper as _stepper
from factored_reco.experiments.config import ExperimentConfig
from factored_reco.experiments.config import apply_overrides as _apply_overrides
from factored_reco.experiments.plots import plot_results
from factored_reco.experiments.rollouts import (
    PolicyTable,
    episode_keys_of,
    rollout_env_tables,
    rollout_tables,
)
from factored_reco.experiments.runner import run_in_folder, task_seed, trial_tasks
from factored_reco.experiments.summary import compact_markdown, summary_markdown

__all__ = [
    "TabularConfig",
    "BASELINES",
    "COLUMNS",
    "RESERVED_AGENTS",
    "PEERS",
    "run",
    "run_cell_tables",
    "cell_inputs",
    "agent_seed",
    "failure_reference",
    "failure_judge_of",
    "failure_outcomes",
    "REFERENCE_TRAJECTORIES",
    "quick_config",
    "QUICK",
    "write_outputs",
    "apply_overrides",
    "config_tag",
    "config_model",
]

#: Baseline agents (RECO agents are ``reco_<abstraction>``, ``reco_dynamic`` and ``reco_safe``).
BASELINES = ("expert", "imitation", "nearest_neighbor", "factored_batch_rl")

#: RECO agents that are not ``reco_<abstraction>``: an abstraction may not be named after them.
RESERVED_AGENTS = ("reco_dynamic", "reco_safe")

#: Columns of ``results.csv``: the metrics of docs/reproducing-the-paper.md, then what a figure needs to be remade.
COLUMNS = (
    "agent",
    "n_trajectories",
    "trial",
    "mean_reward",
    "frac_episodes_with_request",
    "requests_per_episode",
    "frac_episodes_failed",
    "failures_per_episode",
    "mean_steps",
    "n_transitions",
    "n_states_in_data",
    "episodes",
    "model",
    "start",
    "gamma_o",
    "max_steps",
    "seed",
)


@dataclass
class TabularConfig(ExperimentConfig):
    """Configuration of the tabular experiment (the paper's protocol; empty fields: from the model)."""

    trajectories: tuple[int, ...] = (1, 5, 10, 20, 40, 60, 80, 100, 120, 150)
    """Numbers of expert trajectories (data sizes) to sweep."""
    trials: int = 200
    """Trials per data size (a fresh data set and fresh test start states each)."""
    episodes: int = 100
    """Test episodes per trial, the same start states for every agent."""
    gamma_o: float = 0.95
    """Discount of the recovery MDPs."""
    seed: int = 0
    """Master seed; cell (n, trial) uses ``task_seed(seed, n, trial)``."""
    start: str = "reset"
    """Start states of expert and test episodes: ``reset`` (the environment's reset distribution) or ``uniform`` (the states an episode can be in)."""
    model: str = ""
    """Model name or file; its ``[model] env`` names the gymnasium environment (with or without a ``P`` table)."""
    expert: str = ""
    """The expert ``package.module:function`` (``--expert``): demonstrator and supervisor, asked on the value indices (empty: the optimal policy of the environment's ``P`` table, which an environment without one cannot give)."""
    abstractions: tuple[str, ...] = ()
    """Abstractions of the single-abstraction RECO agents; Dynamic RECO uses them all (empty: every declared one)."""
    nn_abstraction: str = ""
    """Abstraction in which Nearest Neighbor measures distances: a declared name or variables joined by ``+`` (empty: the finest declared, largest ``|S_bar|``)."""
    max_steps: int = 0
    """Episode cap (0: the environment's registered ``max_episode_steps``, 200 where it registers none)."""
    agents: tuple[str, ...] = ()
    """Agents to evaluate: baselines, ``reco_<abstraction>``, ``reco_dynamic``, ``reco_safe`` (empty: all of these), and the d3rlpy peers ``d3rlpy_bc``, ``d3rlpy_cql``, ``d3rlpy_bcq`` when named (extra ``peers``)."""
    greedy_imitation: bool = False
    """Imitation policy takes the most frequent action instead of sampling by counts."""
    fbrl_gamma: float = 0.99
    """Planning discount of Factored Batch RL."""
    fbrl_unseen: str = "pessimistic"
    """How Factored Batch RL treats unseen parent configurations."""
    trials_per_task: int = 25
    """Trials batched into one task (a speed setting; results do not depend on it)."""
    peer_steps: int = 0
    """Training steps of the d3rlpy agents (0: each algorithm's documented default, :data:`factored_reco.baselines.peers.SETTINGS`)."""
    allow_env_module: tuple[str, ...] = ()
    """Modules allowed to be imported to register the model's environment (``--allow-env-module``; recorded, so a resumed run and every worker import the same)."""
    quick: bool = False
    """Whether this is ``--quick``'s reduced grid (a label: the summary says so)."""

    def validate(self) -> TabularConfig:
        """Check ranges and names; returns a copy with every empty field filled from the model.

        Raises
        ------
        ConfigError, AbstractionError, ModelFileError
        """
        self.check_sweep(("trials", "episodes", "trials_per_task"))
        if self.start not in ("reset", "uniform"):
            raise ConfigError(f"start must be 'reset' or 'uniform'; got {self.start!r}")
        if not self.model:
            raise ConfigError(
                "model must name a model file or a bundled model (--set model=... or "
                "factored-reco experiment MODEL)"
            )
        if self.expert:
            expert_spec(self.expert)
        model, dyn = _context(self.model, self.allow_env_module, self.expert)[:2]
        abstractions = self.abstractions or tuple(model.abstractions)
        for a in abstractions:
            model.abstraction(a)
            if f"reco_{a}" in RESERVED_AGENTS:
                raise ConfigError(
                    f"{model.source}: abstraction {a!r} would give the agent 'reco_{a}', which is "
                    f"{'Dynamic' if a == 'dynamic' else 'Safe Dynamic'} RECO; rename it in [abstractions]"
                )
        if len(set(abstractions)) != len(abstractions):
            raise ConfigError(f"abstractions lists an abstraction twice: {list(abstractions)}")
        nn = self.nn_abstraction or _finest(model, abstractions)
        nn_variables(model, nn)
        # Factored Batch RL plans on the DBN: a model without one leaves it out
        baselines = [b for b in BASELINES if b != "factored_batch_rl" or model.dbn is not None]
        if model.dbn is None and "factored_batch_rl" in self.agents:
            model.require_dbn("agent 'factored_batch_rl'")
        allowed = baselines + [f"reco_{a}" for a in abstractions]
        if abstractions:
            allowed += list(RESERVED_AGENTS)
        agents = self.agents or tuple(allowed)
        if not agents:
            raise ConfigError(
                f"agents must name at least one agent (allowed: {', '.join(allowed)})"
            )
        for a in agents:
            if a in PEERS:
                from factored_reco.baselines.peers import require

                require(f"agent {a!r}")
                continue
            if a not in allowed:
                raise ConfigError(
                    f"unknown agent {a!r} (allowed: {', '.join(allowed + list(PEERS))})"
                )
        if len(set(agents)) != len(agents):
            raise ConfigError(f"agents lists an agent twice: {list(agents)}")
        self.check_capacity(len(self.trajectories) * self.trials * len(agents))
        if dyn is not None:
            limit = dyn.episode_limit(self.max_steps or None)
        else:
            limit = _stepper(self.model, self.allow_env_module, self.max_steps).limit
        done = dataclasses.replace(
            self, abstractions=abstractions, nn_abstraction=nn, max_steps=limit, agents=agents
        )
        check_task(done)
        return done


def _finest(model, abstractions) -> str:
    """The abstraction keeping the most state information (largest ``|S_bar|``, first on ties).

    Without abstractions: all variables (Nearest Neighbor on the full state).
    """
    if not abstractions:
        return "+".join(model.variable_names)
    sizes = [model.abstract_size(a) for a in abstractions]
    return abstractions[int(np.argmax(sizes))]


#: The reduced grid of ``--quick`` (and ``make demo``): 6 sizes x 30 trials.
QUICK = {"trajectories": (1, 10, 20, 50, 80, 150), "trials": 30, "quick": True}


def quick_config(**overrides) -> TabularConfig:
    """A :class:`TabularConfig` on the reduced grid of ``--quick``: 6 sizes x 30 trials."""
    return TabularConfig(**(QUICK | overrides))


# ------------------------------------------------------------ one process's context


def _context(model_name: str, allow_env_module: tuple[str, ...] = (), expert: str = ""):
    """Model, true dynamics (``None`` without ``P``), expert and the enumerated states (cached per process).

    Cached by the model file's *content* as well as its name (a model file
    edited while the process runs is read again); see
    :func:`factored_reco.experiments._tabular_context.context`.
    """
    return context(model_name, tuple(allow_env_module), expert)


def cell_inputs(cfg: TabularConfig, n_trajectories: int, trial: int):
    """The expert data set, the test start states and the rollout seed of cell ``(n, trial)``.

    All three derive from ``task_seed(cfg.seed, n, trial)`` (its three spawned
    children, in this order).

    Returns
    -------
    data : Dataset
        ``n`` expert trajectories.
    starts : int64 array (episodes,)
        Test start state ids, shared by every agent; without a ``P`` table,
        the environment's reset seeds of the test episodes.
    roll_seed : numpy.random.SeedSequence
        Parent of the agents' rollout seeds (see :func:`agent_seed`).
    """
    cfg = cfg.validate()
    return _cell_inputs(
        cfg, _context(cfg.model, cfg.allow_env_module, cfg.expert), n_trajectories, trial
    )


def _cell_inputs(cfg: TabularConfig, ctx, n_trajectories: int, trial: int):
    """:func:`cell_inputs` of a validated configuration and its context."""
    from factored_reco.data.collection import collect

    model, dyn, expert = ctx[:3]
    data_ss, start_ss, roll_ss = task_seed(cfg.seed, n_trajectories, trial).spawn(3)
    env = dyn if dyn is not None else _stepper(cfg.model, cfg.allow_env_module, cfg.max_steps)
    data = collect(
        model,
        n_trajectories,
        np.random.default_rng(data_ss),
        start=cfg.start,
        expert=expert,
        dynamics=env,
        max_steps=cfg.max_steps,
        warn=False,
    )
    if dyn is not None:
        starts = dyn.sample_starts(cfg.episodes, np.random.default_rng(start_ss), cfg.start)
    else:  # the environment's reset seeds: the same start states for every agent
        starts = np.random.default_rng(start_ss).integers(0, 2**31 - 1, size=cfg.episodes)
    return data, starts, roll_ss


#: Spawn key of the reference demonstrations (three parts: never a cell's two).
_REFERENCE_KEY = (0, 0, 0xFA11)
#: Expert trajectories of the reference the default failure rule compares with.
REFERENCE_TRAJECTORIES = 100


def failure_reference(cfg: TabularConfig):
    """The fixed data the default failure rule compares with: one expert data set per experiment.

    :data:`REFERENCE_TRAJECTORIES` expert trajectories from ``cfg.start``,
    drawn from the experiment's seed alone (not from any cell's, nor from the
    grid of data sizes), so every trial and data size judges its episodes
    against the same best end. None when the model declares ``[failure]``
    (its rule needs no reference).

    Examples
    --------
    >>> failure_reference(TabularConfig(model="hazard_grid")) is None   # it declares [failure]
    True
    """
    cfg = cfg.validate()
    model = config_model(cfg)
    if model.failure is not None:
        return None
    return _reference(
        cfg.model,
        tuple(cfg.allow_env_module),
        cfg.expert,
        REFERENCE_TRAJECTORIES,
        cfg.start,
        cfg.seed,
        cfg.max_steps,
    )


@functools.lru_cache(maxsize=8)
def _reference(model_name, allow_env_module, expert_spec, n, start, seed, max_steps):
    from factored_reco.data.collection import collect

    model, dyn, expert = _context(model_name, allow_env_module, expert_spec)[:3]
    env = dyn if dyn is not None else _stepper(model_name, allow_env_module, max_steps)
    rng = np.random.default_rng(task_seed(seed, *_REFERENCE_KEY))
    return collect(
        model, n, rng, start=start, expert=expert, dynamics=env, max_steps=max_steps, warn=False
    )


def _failure_text(cfg: TabularConfig) -> str:
    """What counts as a failure in this experiment, in words (for the summaries)."""
    from factored_reco.data.failures import best_end_reward, failure_definition

    model = config_model(cfg)
    ref = failure_reference(cfg)
    if ref is None:
        return failure_definition(model)
    best = best_end_reward(ref)
    return (
        "an episode end whose reward is below the best end's in the reference demonstrations "
        f"({REFERENCE_TRAJECTORIES} expert trajectories drawn once from the seed; best end "
        + ("none: no step fails" if best is None else f"{best:g}")
        + ")"
    )


def failure_judge_of(cfg: TabularConfig):
    """``judge(rewards, terminated)``: the failure steps of the experiment's test episodes.

    The model's ``[failure]`` rule, or the default rule with the best end of
    :func:`failure_reference` (:func:`~factored_reco.data.failures.failure_judge`).
    """
    from factored_reco.data.failures import failure_judge

    cfg = cfg.validate()
    return failure_judge(config_model(cfg), failure_reference(cfg))


def failure_outcomes(cfg: TabularConfig) -> np.ndarray | None:
    """Which outcomes of the environment's tables are failure steps: bool ``(S, A, K)``.

    :func:`failure_judge_of` on the tables' rewards and ends; None for an
    environment without a ``P`` table (its episodes are judged step by step).

    Examples
    --------
    >>> out = failure_outcomes(TabularConfig(model="hazard_grid"))
    >>> out.shape[:2], bool(out.any())                  # the hazards
    ((70, 4), True)
    """
    cfg = cfg.validate()
    dyn = _context(cfg.model, cfg.allow_env_module, cfg.expert)[1]
    if dyn is None:
        return None
    judge = failure_judge_of(cfg)
    return np.asarray(judge(dyn.rewards, dyn.terminated), dtype=bool).reshape(dyn.rewards.shape)


def run_cell_tables(
    cfg: TabularConfig, data, expert_actions=None, roll_seed=None
) -> dict[str, PolicyTable]:
    """Tabulate every configured agent, fitted on ``data``, over all ground states.

    Requests are answered by the expert. ``cfg`` is validated first. Returns
    ``{agent name: PolicyTable}`` in ``cfg.agents`` order. ``roll_seed`` (the
    cell's rollout seed) seeds the d3rlpy agents' training (default: seed 0).
    """
    cfg = cfg.validate()
    ctx = _context(cfg.model, cfg.allow_env_module, cfg.expert)
    return cell_tables(cfg, ctx, data, expert_actions, roll_seed)


def _run_task(config: dict, task: dict) -> list[dict]:
    """One task: the cells ``(n, trial)`` for ``trial`` in ``[trial_start, trial_stop)``."""
    cfg = TabularConfig(**config).validate()  # once per task: its cells share the result
    ctx = _context(cfg.model, cfg.allow_env_module, cfg.expert)
    model, dyn, expert = ctx[:3]
    n = int(task["n_trajectories"])
    E = cfg.episodes
    trials = range(int(task["trial_start"]), int(task["trial_stop"]))
    inputs = [_cell_inputs(cfg, ctx, n, trial) for trial in trials]
    # Factored Batch RL on every trial's data at once (fit_many: each fit's numbers)
    fbrl = [None] * len(inputs)
    if "factored_batch_rl" in cfg.agents:
        fbrl = fbrl_class()(model, gamma=cfg.fbrl_gamma, unseen=cfg.fbrl_unseen).fit_many(
            [data for data, _, _ in inputs]
        )
    tables, starts, seeds, cells = [], [], [], []
    for trial, (data, st, roll_ss), fitted in zip(trials, inputs, fbrl):
        for name, table in cell_tables(cfg, ctx, data, roll_seed=roll_ss, fbrl=fitted).items():
            tables.append(table)
            starts.append(st)
            seeds.append(agent_seed(roll_ss, name))
            cells.append((trial, name, len(data), data.n_visited))
    tix = np.repeat(np.arange(len(tables)), E)
    keys = episode_keys_of(seeds, E).ravel()  # episode_keys(seed, E) of each, in order
    if dyn is not None:
        out = rollout_tables(
            dyn,
            tables,
            np.concatenate(starts),
            table_index=tix,
            keys=keys,
            max_steps=cfg.max_steps,
            failure=failure_outcomes(cfg),
        )
    else:
        out = rollout_env_tables(
            _stepper(cfg.model, cfg.allow_env_module, cfg.max_steps),
            tables,
            np.concatenate(starts),
            table_index=tix,
            keys=keys,
            supervisor=expert,
            judge=failure_judge_of(cfg),
        )
    # every cell's means at once: each row of a (cells, episodes) array is reduced as its
    # slice alone would be (the same pairwise sums), so the same numbers
    per = (len(cells), E)
    req, fails = out.requests.reshape(per), out.failures.reshape(per)
    metrics = zip(
        out.returns.reshape(per).mean(axis=1).tolist(),
        (req > 0).mean(axis=1).tolist(),
        req.mean(axis=1).tolist(),
        (fails > 0).mean(axis=1).tolist(),
        fails.mean(axis=1).tolist(),
        out.steps.reshape(per).mean(axis=1).tolist(),
    )
    rows = []
    for (trial, name, n_tr, n_sd), (ret, with_req, n_req, failed, n_fail, steps) in zip(
        cells, metrics
    ):
        rows.append(
            {
                "agent": name,
                "n_trajectories": n,
                "trial": trial,
                "mean_reward": ret,
                "frac_episodes_with_request": with_req,
                "requests_per_episode": n_req,
                "frac_episodes_failed": failed,
                "failures_per_episode": n_fail,
                "mean_steps": steps,
                "n_transitions": n_tr,
                "n_states_in_data": n_sd,
                "episodes": E,
                "model": model.name,
                "start": cfg.start,
                "gamma_o": cfg.gamma_o,
                "max_steps": cfg.max_steps,
                "seed": cfg.seed,
            }
        )
    return rows


def config_tag(cfg: TabularConfig) -> str:
    """The content key of the configuration; every task carries it, so parts of two configs never mix.

    The key of :func:`~factored_reco.experiments._inputs.fingerprint`: the
    resolved settings with the content of the model file and of any code
    they name, and the packages' versions.
    """
    return fingerprint(cfg.validate().to_dict()).key


def run(
    config: TabularConfig,
    out_dir=None,
    n_jobs: int = 1,
    backend: str = "auto",
    scheduler: str | None = None,
    progress: bool = True,
    replace_config: bool = False,
    command: str | None = None,
    log=None,
) -> list[dict]:
    """Run the experiment; returns the result rows (one per agent, data size and trial).

    With ``out_dir``, writes ``results.csv``, ``summary.md``, ``figure.png`` and
    ``config.json`` there (the configuration with every empty field filled
    from the model), and resumes an interrupted run of the same configuration.
    A folder holding a run of another configuration is refused
    (:class:`~factored_reco.exceptions.ConfigError`), unless ``replace_config``:
    then the new configuration is recorded and runs beside the old parts, which
    it reads only where they match. Parts are keyed by content (each task
    carries :func:`config_tag`): a rerun after the model file, the expert's
    code or a package changed computes them again. ``log`` gets the run's
    notes (``reused K of N parts from OUT``).
    """
    cfg = config.validate()  # fails early (and warms the cache) before starting workers
    conf = cfg.to_dict()
    preload = _worker_imports if _loads_kernels(cfg) else None
    inputs = fingerprint(conf, given=config.to_dict())
    return run_in_folder(
        functools.partial(_run_task, conf),
        trial_tasks(cfg.trajectories, cfg.trials, cfg.trials_per_task, inputs.key),
        conf,
        out_dir,
        resume=not replace_config,
        inputs=inputs,
        log=log,
        write=lambda rows: write_outputs(rows, out_dir, cfg, command),
        n_jobs=n_jobs,
        backend=backend,
        scheduler=scheduler,
        progress=progress,
        description=f"{config_model(cfg).name} tasks",
        columns=COLUMNS,
        meanwhile=None if out_dir is None else _output_imports,
        before_fork=preload,
        before_serial=preload,
    )


def _worker_imports() -> None:
    """What every worker of a tabular run loads (compiled kernels, scipy's LU), loaded once before the fork.

    Loading numba and a cached kernel takes most of a second; in the parent
    it is paid once for all forked workers (and a single-process run pays it
    here, before its tasks). Only kernels that start no thread pool run
    here, so the fork stays safe. (Ctrl-C and ``SIGTERM`` wait for each load
    to end, as for every kernel call: :func:`~factored_reco.recovery._jit.kernel`.)
    """
    import scipy.sparse.linalg  # noqa: F401  (Factored Batch RL's policy evaluation)

    from factored_reco.recovery import _jit

    if not _jit.enabled():
        return
    for name in ("experiments._rollout_kernel", "baselines._fbrl_kernel"):
        _jit.kernel(name).warm()
    _jit.kernel("recovery._bfs_kernel").warm_small()


def _loads_kernels(cfg: TabularConfig) -> bool:
    """Whether a task's rollouts will run compiled (then the kernels are loaded before the tasks)."""
    from factored_reco.experiments.rollouts import _worth_compiling

    dyn = _context(cfg.model, cfg.allow_env_module, cfg.expert)[1]
    per_task = min(cfg.trials, cfg.trials_per_task) * len(cfg.agents) * cfg.episodes
    return dyn is not None and _worth_compiling(per_task, cfg.max_steps)


def _output_imports() -> None:
    """What :func:`write_outputs` imports (matplotlib, scipy's t quantile), imported ahead."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot  # noqa: F401
    import scipy.special  # noqa: F401


def write_outputs(
    rows: list[dict], out_dir, cfg: TabularConfig, command: str | None = None
) -> dict[str, Path]:
    """Write ``summary.md`` and ``figure.png`` from the rows; returns the paths of all four outputs."""

    cfg = cfg.validate()
    name = config_model(cfg).name
    out = Path(out_dir)
    trials = cfg.trials
    expert = f"`{cfg.expert}`" if cfg.expert else "the optimal policy of the environment's P table"
    head = (
        f"# {name}: {trials} trials x {cfg.episodes} test episodes per data size\n\n"
        + (
            "**A quick run** (`--quick`): a reduced grid that shows the shapes, not the "
            "confidence of the full one (run without `--quick` for it).\n\n"
            if cfg.quick
            else ""
        )
        + f"Model: {cfg.model}; expert (demonstrator and supervisor): {expert}; "
        f"start states: {cfg.start}; gamma_O = {cfg.gamma_o}; "
        f"seed {cfg.seed}; episodes capped at {cfg.max_steps} steps; "
        "the full configuration is in config.json.\n\n"
        f"A failure is {_failure_text(cfg)}; an episode fails when one of its steps does.\n\n"
        + (f"Command: `{command}`\n\n" if command else "")
    )
    text = (
        head
        + "## Key sizes\n\n"
        + compact_markdown(rows)
        + "\n\n## All sizes\n\n"
        + summary_markdown(rows)
        + "\n"
    )
    paths = {
        "results": out / "results.csv",
        "summary": out / "summary.md",
        "figure": out / "figure.png",
        "config": out / "config.json",
    }
    atomic_write_text(paths["summary"], text)
    plot_results(
        rows,
        paths["figure"],
        title=f"{name}: mean over {trials} trials of {cfg.episodes} "
        "test episodes, shaded: 98% confidence interval",
    )
    return paths


# ------------------------------------------------------------------- configuration


def apply_overrides(cfg: TabularConfig, assignments) -> TabularConfig:
    """Apply ``FIELD=VALUE`` strings (``--set``) to a config, converting by the field's type."""
    return _apply_overrides(cfg, assignments)


def config_model(cfg: TabularConfig):
    """The :class:`~factored_reco.model.factored_model.FactoredModel` a configuration runs on (cached per process)."""
    return _context(cfg.model, cfg.allow_env_module, getattr(cfg, "expert", ""))[0]
