"""``factored-reco collect`` (expert data from the model's environment) and ``grid-taxi``.

A tabular model is rolled out by the expert ``--expert`` names, by default
the optimal policy of the environment's ``P`` table
(:func:`~factored_reco.data.collection.collect`; an environment without one
is stepped by ``env.step`` and needs ``--expert``); a model with continuous
variables by the scripted expert ``--expert`` names
(:func:`~factored_reco.continuous.collect.collect_continuous`). ``grid-taxi``
generates a scalable taxi model file (:func:`~factored_reco.data.generators.write_grid_taxi`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from factored_reco._io import STDOUT
from factored_reco.cli._common import recorded_warnings, relay
from factored_reco.continuous.collect import (
    collect_continuous,
    parse_reset_options,
    parse_start_box,
)
from factored_reco.data.collection import (
    CollectWarning,
    collect,
    collect_grid_taxi,
    require_table_or_expert,
)
from factored_reco.data.generators import write_grid_taxi
from factored_reco.data.minari_io import check_minari_target, to_minari
from factored_reco.data.user_expert import CheckedExpert
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.stepping import EnvStepper
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["run_collect", "run_grid_taxi"]

#: Options of the continuous collect only.
_CONTINUOUS_ONLY = ("start_box", "reset_option")


def run_collect(args) -> int:
    """Write an expert data set; returns 0."""
    model = load_model(args.model)
    if args.minari:
        check_minari_target(args.minari)  # before any work: an existing id fails at once
    if not model.is_discrete:
        return _continuous(args, model)
    for flag in _CONTINUOUS_ONLY:
        if getattr(args, flag):
            raise ConfigError(
                f"--{flag.replace('_', '-')} is for models with continuous variables; "
                f"{args.model} is tabular (--start reset or uniform)"
            )
    stepper = EnvStepper(model, max_steps=args.max_steps, allow_env_module=args.allow_env_module)
    dyn = stepper.dynamics()
    expert = CheckedExpert(args.expert, model) if args.expert else None
    if dyn is None:
        require_table_or_expert(model, expert is not None, args.start)
    cap = stepper.limit
    with recorded_warnings(CollectWarning) as caught:
        data = collect(
            model,
            args.trajectories,
            args.seed,
            start=args.start,
            max_steps=cap,
            dynamics=dyn,
            expert=expert,
            epsilon=args.epsilon,
            allow_env_module=args.allow_env_module,
        )
    relay("collect", caught, CollectWarning)
    to_stdout = args.output == STDOUT
    if to_stdout:
        sys.stdout.write(data.to_csv())
        sys.stdout.flush()
    else:
        data.save(args.output)
    status = sys.stderr if to_stdout else sys.stdout
    ends = np.flatnonzero(np.r_[data.episode[1:] != data.episode[:-1], True])
    truncated = int(np.count_nonzero(~data.terminated[ends])) if len(data) else 0
    if args.max_steps:
        where = ""
    elif stepper.registered_limit:
        where = " (the environment's limit)"
    else:
        where = " (the environment registers none)"
    explored = f" ({data.n_explored} explored: epsilon {args.epsilon:g})" if args.epsilon else ""
    print(
        f"collected {data.n_episodes} trajectories, {len(data)} transitions{explored}, "
        f"{data.n_visited} distinct states; {truncated} cut at {cap} steps{where}; "
        f"wrote {'the CSV to standard output' if to_stdout else args.output}",
        file=status,
    )
    if args.minari:
        to_minari(data, args.minari)
        print(f"exported Minari data set {args.minari}", file=status)
    return 0


def _continuous(args, model: FactoredModel) -> int:
    """A model with continuous variables: roll out the scripted expert, print the summary."""
    if not args.expert:
        raise ConfigError(
            f"{model.source}: a continuous model needs --expert package.module:function, a scripted "
            "expert state -> action (e.g. factored_reco.experts:mountain_car_expert)"
        )
    expert = CheckedExpert(args.expert, model)
    if args.start_box:
        if args.start != "reset":
            raise ConfigError("--start-box replaces --start; give one of them")
        start = parse_start_box(model, args.start_box)
    else:
        start = args.start
    data, summary = collect_continuous(
        model,
        expert,
        args.trajectories,
        args.seed,
        start=start,
        max_steps=args.max_steps,
        reset_options=parse_reset_options(args.reset_option or []),
        allow_env_module=args.allow_env_module,
        epsilon=args.epsilon,
    )
    data.save(args.output)
    print(f"{summary.describe()}; wrote {args.output}")
    if args.minari:
        to_minari(data, args.minari)
        print(f"exported Minari data set {args.minari}")
    sys.stdout.flush()
    return 0


def run_grid_taxi(args) -> int:
    """Write a generated grid-taxi model file (and expert data); returns 0."""
    layout = (args.width, args.height, args.locations, args.destinations)
    options = {"wall_density": args.wall_density, "slip": args.slip, "seed": args.seed}
    if args.output == STDOUT:
        taxi = GridTaxi.random(*layout, **options)
        sys.stdout.write(taxi.model().to_toml())
        print(f"wrote the model to standard output ({taxi.n_states} states)", file=sys.stderr)
        if args.trajectories:
            collect_grid_taxi(taxi, args.trajectories, args.data_seed).save(args.data)
            print(f"wrote {args.data} ({args.trajectories} expert episodes)", file=sys.stderr)
        return 0
    taxi = write_grid_taxi(
        args.output,
        *layout,
        **options,
        trajectories=args.trajectories,
        data_path=args.data,
        data_seed=args.data_seed,
    )
    print(f"wrote {args.output} ({taxi.n_states} states)")
    if args.trajectories:
        data = args.data or Path(args.output).with_suffix(".npz")
        print(f"wrote {data} ({args.trajectories} expert episodes)")
    return 0
