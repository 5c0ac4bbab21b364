"""``factored-reco experiment NAME`` and ``factored-reco demo``: configure, run, print.

Which experiment a name means is :func:`~factored_reco.experiments.dispatch.experiment_for`;
this module turns the command's options into that experiment's
configuration (``--quick``, ``--trials``, ``--trajectories``, ``--episodes``,
``--seed``, ``--allow-env-module``, ``--expert``, ``--start``, then every
``--set FIELD=VALUE``), runs it into ``--out`` and prints the summary and the
paths of the outputs. A flag and the ``--set`` field it stands for are checked
by the same declaration (:data:`~factored_reco._validation.FIELDS`); the
experiment's ``validate`` then checks every setting against the model (the
environment, the start rule, the expert asked once) before any work.

Examples
--------
>>> import argparse
>>> from factored_reco.experiments.tabular import QUICK, TabularConfig
>>> args = argparse.Namespace(quick=True, trials=3, trajectories=None, episodes=None, seed=None,
...                           allow_env_module=None, expert=None, start=None, set=["gamma_o=0.9"])
>>> cfg = config_from_args(TabularConfig(model="hazard_grid"), args, quick=QUICK)
>>> cfg.trials, cfg.trajectories, cfg.gamma_o
(3, (1, 10, 20, 50, 80, 150), 0.9)
"""

from __future__ import annotations

import dataclasses
import importlib
import shlex
import sys
import time
from pathlib import Path

from factored_reco.exceptions import ConfigError
from factored_reco.experiments.config import apply_overrides
from factored_reco.experiments.dispatch import experiment_for


def _output_folder(args, default: str) -> Path:
    """``--out``, else ``default`` checked as ``--out`` is (:func:`~factored_reco.cli._common.output_folder`)."""
    from factored_reco.cli._common import output_folder

    return output_folder(args, default)


def _experiment(name: str):
    """An experiment's module, imported when it runs (a bad setting is refused before the rest loads)."""
    return importlib.import_module(f"factored_reco.experiments.{name}")


def folder_lock(out):
    return _experiment("runner").folder_lock(out)


def summary_markdown(*args, **kwargs):
    return _experiment("summary").summary_markdown(*args, **kwargs)


def compact_markdown(*args, **kwargs):
    return _experiment("summary").compact_markdown(*args, **kwargs)


__all__ = ["run_experiment", "run_demo", "config_from_args", "command_line", "CLI_FIELDS"]

#: The ``experiment`` command's options that set config fields of the same name.
CLI_FIELDS = ("trials", "trajectories", "episodes", "seed", "allow_env_module", "expert", "start")

#: Options whose field has another name in some experiments: the first field the config has.
_FIELD_OF = {"start": ("start", "test_start")}

#: Experiments that take a model as a second name (``experiment deployment MODEL``).
WITH_MODEL = ("deployment",)


def command_line() -> str:
    """The running ``factored-reco`` command, quoted (recorded in ``summary.md``)."""
    return "factored-reco " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def config_from_args(cfg, args, quick: dict | None = None):
    """``cfg`` (on the ``quick`` grid with ``--quick``) with the command's options and ``--set`` applied.

    Raises
    ------
    ConfigError
        An option the experiment has no field for, or a bad ``--set``.
    """
    if quick is not None and args.quick:
        cfg = dataclasses.replace(cfg, **quick)
    fields = type(cfg).field_names()
    for option in CLI_FIELDS:
        v = getattr(args, option, None)
        if v is None:
            continue
        name = next((f for f in _FIELD_OF.get(option, (option,)) if f in fields), None)
        if name is None:
            raise ConfigError(
                f"--{option.replace('_', '-')} does not apply to this experiment "
                f"(its settings: {', '.join(fields)})"
            )
        cfg = dataclasses.replace(cfg, **{name: tuple(v) if isinstance(v, list) else v})
    return apply_overrides(cfg, args.set)


#: What the tabular and deployment experiments write into ``--out``.
_OUTPUTS = ("results.csv", "summary.md", "figure.png", "config.json")


def _note(text: str) -> None:
    """A note of the run (``reused 12 of 12 parts from DIR``, inputs that changed), on stdout."""
    print(text, flush=True)


def _run_options(args) -> dict:
    """How to run the tasks: ``--n-jobs``, ``--backend``, ``--scheduler``, ``--no-progress``."""
    return {
        "n_jobs": args.n_jobs,
        "backend": args.backend,
        "scheduler": args.scheduler,
        "progress": not args.no_progress,
        "log": _note,
    }


def _print_written(rows, elapsed: float, paths, quick: bool = False) -> None:
    """The last lines of a run: how many rows in how long, and every file written."""
    if quick:
        print(
            "A quick run (--quick): a reduced grid that shows the shapes; the same command "
            "without --quick runs the full one."
        )
    print(f"{len(rows)} rows in {elapsed:.1f} s")
    for p in paths:
        print(f"wrote {p}")
    sys.stdout.flush()


def run_experiment(args) -> int:
    """Run the experiment ``args.name`` names; returns the exit code."""
    second = args.target
    if args.name in WITH_MODEL:
        if not second:
            raise ConfigError(
                f"experiment {args.name} needs a model: factored-reco experiment {args.name} MODEL"
            )
        kind, target = experiment_for(second, presets=False)
        if kind != "tabular":
            raise ConfigError(
                f"experiment {args.name} runs on a tabular model; {second!r} has continuous "
                "variables"
            )
        return _deployment(args, target)
    if second:
        raise ConfigError(
            f"experiment {args.name} takes one name; got a second one, {second!r} "
            f"(only {', '.join(WITH_MODEL)} takes a model: experiment deployment MODEL)"
        )
    kind, target = experiment_for(args.name)
    if kind == "preset":
        return _PRESETS[args.name](args)
    if kind == "continuous":
        return _continuous(args, target)
    return _tabular(args, _experiment("tabular").TabularConfig(model=target))


def _tabular(args, base, default_out: str | None = None) -> int:
    """The tabular experiment from the preset ``base``; outputs to ``--out``, else ``default_out``."""
    cfg = config_from_args(base, args, _experiment("tabular").QUICK)
    cfg.validate()  # before any output; run() gets the config as given, to know what it fills
    name = _experiment("tabular").config_model(cfg).name
    out = _output_folder(args, default_out or f"results/{name}")
    t0 = time.perf_counter()
    rows = _experiment("tabular").run(
        cfg,
        out,
        **_run_options(args),
        command=command_line(),
    )
    elapsed = time.perf_counter() - t0
    print(summary_markdown(rows))
    print()
    print(compact_markdown(rows))
    print()
    _print_written(rows, elapsed, [out / f for f in _OUTPUTS], getattr(cfg, "quick", False))
    return 0


def _navigation(args) -> int:
    """``experiment navigation``: the paper's continuous experiment (Figures 5 and 6)."""
    nav = _experiment("navigation")
    cfg = config_from_args(nav.NavigationConfig(), args, nav.QUICK)
    if args.quick and cfg.figure_trajectories not in cfg.trajectories:
        cfg = dataclasses.replace(cfg, figure_trajectories=max(cfg.trajectories))
    cfg = cfg.validate()
    out = _output_folder(args, "results/navigation")
    t0 = time.perf_counter()
    with folder_lock(out):  # held until the last output is written
        rows = nav.run(
            cfg,
            out,
            **_run_options(args),
        )
        trace = nav.episode_trace(cfg)
        elapsed = time.perf_counter() - t0
        paths = nav.write_outputs(rows, out, cfg, command_line(), elapsed, trace)
    print(nav.summary_tables(rows, ["mean_reward", "success_rate"]))
    print()
    _print_written(rows, elapsed, paths.values(), cfg.quick)
    return 0


def _continuous(args, model: str) -> int:
    """The generic continuous experiment on a model with continuous variables."""
    cont = _experiment("continuous")
    cfg = config_from_args(cont.ContinuousConfig(model=model), args, cont.QUICK).validate()
    out = _output_folder(args, f"results/{Path(model).stem}")
    t0 = time.perf_counter()
    with folder_lock(out):  # held until the last output is written
        rows = cont.run(
            cfg,
            out,
            **_run_options(args),
        )
        elapsed = time.perf_counter() - t0
        paths = cont.write_outputs(rows, out, cfg, command_line(), elapsed)
    print(_experiment("navigation_report").summary_tables(rows, ["mean_reward", "success_rate"]))
    print()
    _print_written(rows, elapsed, paths.values(), cfg.quick)
    return 0


def _deployment(args, model: str) -> int:
    """``experiment deployment MODEL``: deployment episodes in sequence, agents learning."""
    dep = _experiment("deployment")
    base = dep.DeploymentConfig(model=model)
    cfg = config_from_args(base, args, dep.QUICK)
    cfg.validate()  # before any output; run() gets the config as given, to know what it fills
    name = _experiment("tabular").config_model(cfg).name
    out = _output_folder(args, f"results/deployment-{name}")
    t0 = time.perf_counter()
    rows = dep.run(
        cfg,
        out,
        **_run_options(args),
        command=command_line(),
    )
    per_trial = dep.first_last_tenth(rows, cfg.episodes)
    metrics = ["requests_first_tenth", "requests_last_tenth", "requests_total", "reward_mean"]
    if any(r["failed_share"] for r in per_trial):  # by the model's failure rule
        metrics.append("failed_share")
    print(
        summary_markdown(
            per_trial,
            metrics=metrics,
            labels=dep.SUMMARY_METRICS,
        )
    )
    print()
    _print_written(rows, time.perf_counter() - t0, [out / f for f in _OUTPUTS], cfg.quick)
    return 0


#: The paper's experiments by name (:data:`~factored_reco.experiments.dispatch.PRESETS`).
_PRESETS = {
    "taxi": lambda args: _tabular(
        args, _experiment("taxi").TaxiConfig(), default_out="results/taxi"
    ),
    "taxi-rainy": lambda args: _tabular(
        args, _experiment("taxi_rainy").rainy_config(), default_out="results/taxi-rainy"
    ),
    "navigation": _navigation,
}


def run_demo(args) -> int:
    """``factored-reco demo``: the reduced taxi grid into ``--out``; prints the summary."""
    out = _output_folder(args, "results/taxi")
    cfg = _experiment("taxi").quick_config()
    t0 = time.perf_counter()
    rows = _experiment("tabular").run(cfg, out, n_jobs=1, progress=True, log=_note)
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
    print(
        "A quick run (experiment taxi --quick): a reduced grid that shows the shapes; the full "
        "grid (200 trials, 10 sizes): factored-reco experiment taxi"
    )
    return 0
