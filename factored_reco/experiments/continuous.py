"""The generic continuous experiment: any continuous model file with a gymnasium env and a scripted expert.

``factored-reco experiment MODEL --set expert=package.module:function`` runs,
for every number of expert trajectories and trial: collect demonstrations
from ``demo_start`` (:func:`~factored_reco.continuous.collect.collect_continuous`),
fit Imitation, continuous RECO per abstraction and distance, (with two
or more abstractions) Dynamic continuous RECO, and ``reco_safe``: Dynamic
continuous RECO over the abstractions that
:func:`~factored_reco.continuous.consistency.check_continuous_consistency`
calls safe on the trial's own data (the whole state when none is), then run every agent from the
same perturbed test starts (``test_start``: ``reset``, ``uniform`` within the
bounds, or a box ``VAR=LOW:HIGH,...``). A trial's randomness comes from
``task_seed(seed, n_trajectories, trial)``.

A step is a *failure* by the model's ``[failure]`` rule (docs/model-format.md,
"Failures"; without the table, the default rule with the best end of
one reference set of demonstrations drawn once per experiment from its seed,
never each trial's own); an episode *fails* when one of its steps is a
failure (``frac_episodes_failed``, also written as ``failure_rate``), and
``failures_per_episode`` counts the failure steps, as in the tabular
experiment. An episode *succeeds* when it ends as the expert's demonstrations
end: ``success="terminated"`` (reaching a goal, as MountainCar: it
terminates without a failure) or ``"survived"`` (not terminated before the
time limit, as CartPole, whose model declares ``every_end = true``);
``"auto"`` picks the one most demonstrations show. Episodes cut by the time
limit do not succeed under ``terminated``.

The environment's own reset options vary its starts without a box:
``demo_reset_options`` and ``test_reset_options`` (``KEY=VALUE,...``) go to
every ``env.reset(options=...)``, e.g. ``test_reset_options=start=anywhere``
for the bundled continuous taxi, whose reset otherwise starts on the
destination's side of the map.

Outputs (``--out``, default ``results/<model>``): ``results.csv`` (one row
per agent, data size and trial: mean return, success rate, episode length,
share of steps by source), ``summary.md``, ``figure.png``, ``config.json``.

Examples
--------
>>> cfg = ContinuousConfig(model="mountain_car", expert="factored_reco.experts:mountain_car_expert",
...                        trajectories=(3,), trials=1, episodes=4, ppo_timesteps=256,
...                        imitation_epochs=20, transition_epochs=20, abstractions=("state",))
>>> rows = run(cfg, progress=False)
>>> sorted({r["agent"] for r in rows})
['expert', 'imitation', 'reco_safe', 'reco_state']
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write_text
from factored_reco.continuous.collect import (
    StartSetter,
    _map_obs,
    as_policy,
    check_reset_options,
    collect_continuous,
    draw_start,
    make_env,
    parse_reset_options,
    parse_start_box,
    probe_start,
    reset_env,
)
from factored_reco.continuous.distances import MEASURES, SCALES
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data._arrays import bound_tolerance
from factored_reco.data.failures import failure_definition, failure_judge
from factored_reco.data.user_expert import CheckedExpert, expert_spec
from factored_reco.exceptions import ConfigError
from factored_reco.experiments.config import ExperimentConfig
from factored_reco.experiments.navigation_report import plot_figure6
from factored_reco.experiments.runner import run_in_folder, task_seed, trial_tasks
from factored_reco.experiments.summary import paired_markdown, summary_markdown
from factored_reco.experiments.tabular import REFERENCE_TRAJECTORIES
from factored_reco.model.factored_model import load_model

__all__ = [
    "ContinuousConfig",
    "QUICK",
    "run",
    "run_task",
    "fit_task",
    "rollout_env",
    "episode_outcomes",
    "failure_reference",
    "write_outputs",
    "COLUMNS",
]

#: Columns of ``results.csv``.
COLUMNS = (
    "agent",
    "n_trajectories",
    "trial",
    "mean_reward",
    "success_rate",
    "failure_rate",
    "frac_episodes_failed",
    "failures_per_episode",
    "mean_length",
    "frac_imitation_steps",
    "frac_recovery_steps",
    "frac_fallback_steps",
    "frac_episodes_with_request",
    "transitions",
    "seed",
)


#: The reduced grid of ``--quick``: one trial per size, short training, few test episodes.
QUICK = {
    "trials": 1,
    "episodes": 10,
    "ppo_timesteps": 1024,
    "imitation_epochs": 100,
    "transition_epochs": 100,
    "quick": True,
}


@dataclass
class ContinuousConfig(ExperimentConfig):
    """Configuration of the generic continuous experiment."""

    model: str = ""
    """Model file or bundled name (continuous variables, ``[model] env``)."""
    expert: str = ""
    """The expert ``package.module:function`` (``--expert``): a callable state -> action, a class or an object with ``act_batch``/``act``."""
    trajectories: tuple[int, ...] = (5, 20)
    """Numbers of expert trajectories to sweep."""
    trials: int = 3
    """Trials per data size."""
    episodes: int = 50
    """Test episodes per trial, the same start states for every agent."""
    seed: int = 0
    """Master seed."""
    demo_start: str = "reset"
    """Start states of demonstrations: ``reset``, ``uniform`` or ``VAR=LOW:HIGH,...``."""
    test_start: str = "uniform"
    """Start states of test episodes (perturbed; ``--start``): ``reset``, ``uniform`` or ``VAR=LOW:HIGH,...``."""
    demo_reset_options: str = ""
    """``KEY=VALUE,...`` passed to ``env.reset(options=...)`` of demonstrations."""
    test_reset_options: str = ""
    """``KEY=VALUE,...`` passed to ``env.reset(options=...)`` of test episodes."""
    max_steps: int = 0
    """Episode limit (0: the environment's registered TimeLimit)."""
    abstractions: tuple[str, ...] = ()
    """Abstractions of RECO (declared names); empty: every declared one."""
    distances: tuple[str, ...] = ("l1",)
    """Out-of-distribution measures: ``l1``, ``density``, ``ensemble``."""
    dynamic: bool = True
    """Also run Dynamic continuous RECO (with two or more abstractions)."""
    safe: bool = True
    """Also run ``reco_safe``: Dynamic continuous RECO over the trial's safe abstractions."""
    scale: str = "range"
    """How the model's weights apply: ``range`` (unit-free) or ``raw``."""
    quantile_d: float = 0.02
    """Share of held-out demonstration states counted out of distribution (zeta_D)."""
    quantile_mu: float = 0.02
    """The same for the per-action support test (zeta_mu)."""
    gamma: float = 0.99
    """Discount of the recovery simulator."""
    ppo_timesteps: int = 30_000
    """PPO steps per abstraction."""
    sim_max_steps: int = 50
    """Step limit of a recovery-simulator episode."""
    hidden: int = 100
    """Hidden units of the imitation and transition networks."""
    imitation_epochs: int = 1000
    """Full-batch Adam steps of the imitation network."""
    transition_epochs: int = 1000
    """Full-batch Adam steps of the transition network."""
    success: str = "auto"
    """``terminated``, ``survived`` or ``auto`` (what most demonstrations show)."""
    allow_env_module: tuple[str, ...] = ()
    """Modules allowed to be imported to register the model's environment (``--allow-env-module``)."""
    quick: bool = False
    """Whether this is ``--quick``'s reduced grid (a label: the summary says so)."""

    def resolved_abstractions(self, model) -> list[str]:
        return list(self.abstractions) or list(model.abstractions)

    def agent_names(self, model) -> list[str]:
        names = ["expert", "imitation"]
        abstractions = self.resolved_abstractions(model)
        for d in self.distances:
            suffix = "" if d == "l1" else f"_{d}"
            names += [f"reco_{a}{suffix}" for a in abstractions]
            if self.dynamic and len(abstractions) > 1:
                names.append(f"reco_dynamic{suffix}")
            if self.safe and abstractions:
                names.append(f"reco_safe{suffix}")
        return names

    def validate(self):
        self.check_sweep(
            (
                "trials",
                "episodes",
                "ppo_timesteps",
                "sim_max_steps",
                "hidden",
                "imitation_epochs",
                "transition_epochs",
            ),
            example="5,20",
        )
        if not self.model:
            raise ConfigError("the continuous experiment needs a model file (experiment MODEL)")
        model = load_model(self.model)
        if model.is_discrete:
            raise ConfigError(
                f"{model.source}: every variable is discrete; use the tabular experiment"
            )
        if not self.expert:
            raise ConfigError(
                f"{model.source}: the continuous experiment needs a scripted expert: "
                "--expert package.module:function (or --set expert=...; the toolkit's own are in "
                "factored_reco.experts, e.g. factored_reco.experts:mountain_car_expert)"
            )
        expert_spec(self.expert)
        expert = CheckedExpert(self.expert, model)
        starts = {name: _start(model, getattr(self, name)) for name in ("demo_start", "test_start")}
        for name in ("demo_reset_options", "test_reset_options"):
            check_reset_options(model, getattr(self, name), allow_env_module=self.allow_env_module)
        for a in self.resolved_abstractions(model):
            if a not in model.abstractions:
                raise ConfigError(
                    f"abstractions: {a!r} is not declared in {model.source} (declared: {', '.join(model.abstractions) or 'none'})"
                )
        if not self.resolved_abstractions(model):
            raise ConfigError(f"{model.source}: declares no abstraction; RECO needs one")
        for d in self.distances:
            if d not in MEASURES:
                raise ConfigError(
                    f"distances: unknown distance {d!r} (allowed: {', '.join(MEASURES)})"
                )
        if self.scale not in SCALES:
            raise ConfigError(f"scale must be one of {', '.join(SCALES)}; got {self.scale!r}")
        if self.success not in ("auto", "terminated", "survived"):
            raise ConfigError(f"success must be auto, terminated or survived; got {self.success!r}")
        self.check_capacity(len(self.trajectories) * self.trials * len(self.agent_names(model)))
        # before any work: the environment, the starts and the expert, once each (no torch yet)
        for which, options in (
            ("demo", self.demo_reset_options),
            ("test", self.test_reset_options),
        ):
            probe_start(
                model,
                expert,
                starts[f"{which}_start"],
                reset_options=options,
                max_steps=self.max_steps or None,
                allow_env_module=self.allow_env_module,
                seed=self.seed,
                setting="test_start (--start)" if which == "test" else "demo_start",
            )
        return self


def _start(model, spec: str):
    if spec in ("reset", "uniform"):
        return spec
    return parse_start_box(model, [x for x in spec.split(",") if x.strip()])


def rollout_env(
    model,
    policy,
    n: int,
    rng: np.random.Generator,
    start,
    max_steps: int | None,
    allow_env_module=(),
    reset_options: dict | None = None,
    judge=None,
) -> dict:
    """Run ``n`` episodes of ``policy`` in ``[model] env`` at once (one env each, batched decisions).

    Returns ``returns, lengths, terminated, last_rewards, failures`` per
    episode (``failures``: the steps ``judge(rewards, terminated)`` flags,
    :func:`~factored_reco.data.failures.failure_judge`; zeros without one) and
    the decision ``sources`` of every step.
    """

    envs = [make_env(model, max_steps, allow_env_module=allow_env_module) for _ in range(n)]
    setter = StartSetter(model)
    tol = bound_tolerance(model)
    clipped = np.zeros(model.n_variables, dtype=np.int64)
    states = np.zeros((n, model.n_variables))
    for i, env in enumerate(envs):
        ep_seed = int(rng.integers(2**31 - 1))
        obs, _ = reset_env(env, ep_seed, reset_options, model)
        if start == "uniform" or isinstance(start, dict):
            obs = setter(env, obs, draw_start(model, obs, start, rng), ep_seed)
        states[i] = _map_obs(model, obs, tol, clipped, f"{model.env} test episode {i}")
    returns, lengths, last = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
    terminated = np.zeros(n, dtype=bool)
    failures = np.zeros(n, dtype=np.int64)
    alive = np.arange(n)
    sources = []
    decide = getattr(policy, "decide_batch", None)

    act = as_policy(policy) if decide is None else None
    while len(alive):
        if decide is not None:
            a, src = decide(states[alive])
        else:
            a, src = act(states[alive]), np.zeros(len(alive), dtype=np.int64)
        sources.append(np.asarray(src))
        keep = []
        for j, i in enumerate(alive.tolist()):
            obs, r, term, trunc, _ = envs[i].step(int(a[j]))
            returns[i] += float(r)
            last[i] = float(r)
            lengths[i] += 1
            states[i] = _map_obs(model, obs, tol, clipped, f"{model.env} test episode {i}")
            if term:
                terminated[i] = True
            if judge is not None:
                failures[i] += bool(judge(np.array([float(r)]), np.array([bool(term)]))[0])
            if not (term or trunc):
                keep.append(i)
        alive = np.array(keep, dtype=np.int64)
    for env in envs:
        env.close()
    return {
        "returns": returns,
        "lengths": lengths,
        "terminated": terminated,
        "last_rewards": last,
        "failures": failures,
        "sources": np.concatenate(sources) if sources else np.zeros(0, dtype=np.int64),
    }


def episode_outcomes(out: dict, success: str) -> tuple[np.ndarray, np.ndarray]:
    """Per episode of :func:`rollout_env`: (succeeded, failed).

    An episode fails when one of its steps is a failure (``out["failures"]``,
    the one definition). ``success="terminated"``: an episode that terminates
    without a failure succeeds; ``"survived"``: one that was not terminated
    succeeds (it ran to the time limit).

    Examples
    --------
    >>> out = {"terminated": np.array([True, True, False]), "failures": np.array([0, 1, 0])}
    >>> [v.tolist() for v in episode_outcomes(out, "terminated")]
    [[True, False, False], [False, True, False]]
    >>> [v.tolist() for v in episode_outcomes(out, "survived")]
    [[False, False, True], [False, True, False]]
    """
    term = np.asarray(out["terminated"], dtype=bool)
    failed = np.asarray(out["failures"]) > 0
    if success == "survived":
        return ~term, failed
    return term & ~failed, failed


def failure_reference(cfg: ContinuousConfig):
    """The data the default failure rule compares with: demonstrations drawn once per experiment.

    ``REFERENCE_TRAJECTORIES`` (100) expert trajectories from ``demo_start``,
    from the experiment's seed alone (never a trial's, nor the grid of data
    sizes; cached per process); None when the model declares ``[failure]``.
    """
    if load_model(cfg.model).failure is not None:
        return None
    return _reference(
        cfg.model,
        cfg.expert,
        cfg.demo_start,
        cfg.max_steps,
        cfg.demo_reset_options,
        tuple(cfg.allow_env_module),
        cfg.seed,
    )


@functools.lru_cache(maxsize=4)
def _reference(model_name, expert, demo_start, max_steps, reset_options, allow, seed):
    model = load_model(model_name)
    data, _ = collect_continuous(
        model,
        CheckedExpert(expert, model),
        REFERENCE_TRAJECTORIES,
        int(task_seed(seed, 0, 0, 0xFA11).generate_state(1)[0]),
        start=_start(model, demo_start),
        max_steps=max_steps or None,
        reset_options=parse_reset_options(reset_options),
        allow_env_module=allow,
    )
    return data


def fit_task(config: dict, n: int, trial: int) -> dict:
    """Collect one trial's demonstrations and fit its agents (what :func:`run_task` then tests).

    Returns a dict: ``config`` (a :class:`ContinuousConfig`), ``model``,
    ``data``, ``agents`` (name -> policy, in :meth:`ContinuousConfig.agent_names`
    order), ``test_seed`` (the seed sequence of the test starts), ``success``
    (the resolved rule) and ``judge`` (the failure steps of test episodes:
    :func:`~factored_reco.data.failures.failure_judge` with
    :func:`failure_reference`).
    """
    import torch

    from factored_reco.continuous.agent import (
        ContinuousImitationAgent,
        ContinuousReco,
        DynamicContinuousReco,
    )

    torch.set_num_threads(1)
    cfg = ContinuousConfig(**config)
    model = load_model(cfg.model)
    n, trial = int(n), int(trial)
    data_ss, test_ss, learn_ss = task_seed(cfg.seed, n, trial).spawn(3)
    ls = int(learn_ss.generate_state(1)[0] % (2**31 - 1))
    expert = CheckedExpert(cfg.expert, model)
    max_steps = cfg.max_steps or None
    data, _ = collect_continuous(
        model,
        expert,
        n,
        int(data_ss.generate_state(1)[0]),
        start=_start(model, cfg.demo_start),
        max_steps=max_steps,
        reset_options=parse_reset_options(cfg.demo_reset_options),
        allow_env_module=cfg.allow_env_module,
    )
    success = cfg.success
    if success == "auto":
        ends = np.r_[data.episode[1:] != data.episode[:-1], True]
        success = "terminated" if np.mean(data.terminated[ends]) >= 0.5 else "survived"
    judge = failure_judge(model, failure_reference(cfg))
    imitation = ContinuousImitationAgent(cfg.hidden, cfg.imitation_epochs, seed=ls).fit(data)
    agents = {"expert": expert, "imitation": imitation}
    names = cfg.resolved_abstractions(model)
    transitions = {
        model.abstraction(a): AbstractTransition(a, cfg.hidden, cfg.transition_epochs, seed=ls).fit(
            data
        )
        for a in names
    }
    common = dict(
        quantile_d=cfg.quantile_d,
        quantile_mu=cfg.quantile_mu,
        scale=cfg.scale,
        gamma=cfg.gamma,
        ppo_timesteps=cfg.ppo_timesteps,
        sim_max_steps=cfg.sim_max_steps,
        hidden=cfg.hidden,
        imitation_epochs=cfg.imitation_epochs,
        transition_epochs=cfg.transition_epochs,
        seed=ls,
        warn=False,
    )
    safe = []
    if cfg.safe:
        from factored_reco.continuous.consistency import check_continuous_consistency

        report = check_continuous_consistency(model, data, names, warn=False)
        safe = [a for a in names if report[a].safe]
    for d in cfg.distances:
        suffix = "" if d == "l1" else f"_{d}"
        singles = {}
        for a in names:
            singles[a] = ContinuousReco(model, a, distance=d, **common).fit(
                data, imitation=imitation.imitation_, transition=transitions
            )
            agents[f"reco_{a}{suffix}"] = singles[a]
        if cfg.dynamic and len(names) > 1:
            dyn = DynamicContinuousReco(model, names, distance=d, **common)
            # the same pi_D, measures, phi_T and PPO as the single agents: only the rule differs
            dyn.fit_from(singles[names[0]], [singles[a] for a in names])
            agents[f"reco_dynamic{suffix}"] = dyn
        if cfg.safe and safe:
            agents[f"reco_safe{suffix}"] = DynamicContinuousReco(
                model, safe, distance=d, **common
            ).fit_from(singles[safe[0]], [singles[a] for a in safe])
        elif cfg.safe:
            # no safe abstraction on this trial's data: the whole state, which drops nothing
            # (DynamicContinuousReco(abstractions="safe")'s rule)
            whole = tuple(model.variable_names)
            single = next((singles[a] for a in names if model.abstraction(a) == whole), None)
            if single is None:
                single = ContinuousReco(model, list(whole), distance=d, **common).fit(
                    data, imitation=imitation.imitation_
                )
            agents[f"reco_safe{suffix}"] = DynamicContinuousReco(
                model, [list(whole)], distance=d, **common
            ).fit_from(single, [single])
    return {
        "config": cfg,
        "model": model,
        "data": data,
        "agents": {name: agents[name] for name in cfg.agent_names(model)},
        "test_seed": test_ss,
        "success": success,
        "judge": judge,
        "safe_abstractions": safe,
    }


def run_task(config: dict, task: dict) -> list[dict]:
    """The rows of one trial."""
    from factored_reco.continuous.agent import FALLBACK, IMITATION, RECOVERY

    n, trial = int(task["n_trajectories"]), int(task["trial"])
    fit = fit_task(config, n, trial)
    cfg, model, data, agents = fit["config"], fit["model"], fit["data"], fit["agents"]
    success, judge, test_ss = fit["success"], fit["judge"], fit["test_seed"]
    max_steps = cfg.max_steps or None
    rows = []
    for name in cfg.agent_names(model):
        out = rollout_env(
            model,
            agents[name],
            cfg.episodes,
            np.random.default_rng(test_ss),
            _start(model, cfg.test_start),
            max_steps,
            cfg.allow_env_module,
            parse_reset_options(cfg.test_reset_options),
            judge=judge,
        )
        ok, failed = episode_outcomes(out, success)
        src = out["sources"]
        steps = max(len(src), 1)
        is_reco = name.startswith("reco")
        rows.append(
            {
                "agent": name,
                "n_trajectories": n,
                "trial": trial,
                "mean_reward": float(out["returns"].mean()),
                "success_rate": float(ok.mean()),
                "failure_rate": float(failed.mean()),
                "frac_episodes_failed": float(failed.mean()),
                "failures_per_episode": float(out["failures"].mean()),
                "mean_length": float(out["lengths"].mean()),
                "frac_imitation_steps": float(np.sum(src == IMITATION) / steps)
                if name != "expert"
                else 0.0,
                "frac_recovery_steps": float(np.sum(src == RECOVERY) / steps) if is_reco else 0.0,
                "frac_fallback_steps": float(np.sum(src == FALLBACK) / steps) if is_reco else 0.0,
                "frac_episodes_with_request": 0.0,
                "transitions": len(data),
                "seed": cfg.seed,
            }
        )
    return rows


def run(
    config: ContinuousConfig,
    out_dir=None,
    n_jobs: int = 1,
    backend: str = "auto",
    scheduler=None,
    progress: bool = True,
    log=None,
) -> list[dict]:
    """Run every trial; returns the result rows (resumable with ``out_dir``)."""
    cfg = config.validate()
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
        description=f"{Path(cfg.model).stem} trials",
        columns=COLUMNS,
    )


def _failure_words(cfg: ContinuousConfig) -> str:
    model = load_model(cfg.model)
    if model.failure is not None:
        return failure_definition(model)
    return (
        "an episode end whose reward is below the best end's in the reference demonstrations "
        f"({REFERENCE_TRAJECTORIES} expert trajectories drawn once from the seed)"
    )


def _start_text(start: str, options: str) -> str:
    return f"{start} (reset options {options})" if options else start


def write_outputs(rows, out_dir, cfg: ContinuousConfig, command=None, seconds=None) -> dict:
    """``summary.md`` and ``figure.png`` beside ``results.csv``; returns the paths."""

    out = Path(out_dir)
    metrics = [
        "mean_reward",
        "success_rate",
        "failure_rate",
        "failures_per_episode",
        "mean_length",
        "frac_imitation_steps",
        "frac_recovery_steps",
        "frac_fallback_steps",
    ]
    labels = {
        "mean_reward": ("Mean episode return", 1.0, "{:.1f}"),
        "success_rate": (f"Percent of test episodes that succeed ({cfg.success})", 100.0, "{:.1f}"),
        "failure_rate": (
            "Percent of test episodes with a failure step",
            100.0,
            "{:.1f}",
        ),
        "failures_per_episode": ("Failure steps per episode", 1.0, "{:.2f}"),
        "frac_imitation_steps": (
            "Percent of steps chosen by the imitation policy in distribution",
            100.0,
            "{:.1f}",
        ),
        "mean_length": ("Mean episode length", 1.0, "{:.1f}"),
        "frac_recovery_steps": ("Percent of steps chosen by a recovery policy", 100.0, "{:.1f}"),
        "frac_fallback_steps": (
            "Percent of steps with no recovery (fallback to imitation)",
            100.0,
            "{:.1f}",
        ),
    }
    head = (
        f"# {Path(cfg.model).stem}: {cfg.trials} trials x {cfg.episodes} test episodes per data size\n\n"
        + (
            "**A quick run** (`--quick`): one trial per data size and short training (PPO "
            f"{cfg.ppo_timesteps} steps); it shows that the pipeline runs, not what the full "
            "grid would show (run without `--quick` for it).\n\n"
            if cfg.quick
            else ""
        )
        + f"Expert `{cfg.expert}`; demonstrations start `{_start_text(cfg.demo_start, cfg.demo_reset_options)}`, "
        f"test episodes `{_start_text(cfg.test_start, cfg.test_reset_options)}`; "
        f"thresholds data-relative (quantiles {cfg.quantile_d}, {cfg.quantile_mu}, scale {cfg.scale}); "
        f"PPO {cfg.ppo_timesteps} steps; seed {cfg.seed}; the full configuration is in config.json.\n\n"
        f"A failure is {_failure_words(cfg)}; an episode fails when one of its steps does "
        "(`failure_rate`, the same as `frac_episodes_failed`).\n\n"
        + (f"Command: `{command}`\n\n" if command else "")
        + (f"Wall time: {seconds:.0f} s\n\n" if seconds is not None else "")
    )
    paired = paired_markdown(rows, ["success_rate", "mean_reward"], "imitation", 0.98, labels)
    atomic_write_text(
        out / "summary.md",
        head
        + summary_markdown(rows, metrics, 0.98, labels=labels)
        + ("\n\n## RECO against imitation\n\n" + paired if paired else "")
        + "\n",
    )
    plot_figure6(
        rows,
        out / "figure.png",
        title=f"{Path(cfg.model).stem}: mean over {cfg.trials} trials of {cfg.episodes} test episodes",
    )
    return {
        k: out / f
        for k, f in (
            ("results", "results.csv"),
            ("summary", "summary.md"),
            ("figure", "figure.png"),
            ("config", "config.json"),
        )
    }
