"""``factored-reco check``: the consistency report of a model, alone or on a data set.

A tabular model (or any model without ``--data``) gets
:func:`~factored_reco.consistency.check_consistency` (with data) or
:func:`~factored_reco.consistency.check_model` (the structural,
data-free report); a model with continuous variables and data gets
:func:`~factored_reco.continuous.consistency.check_continuous_consistency`.
Exit code 0, or 1 with ``--strict`` when a requested abstraction is
inconsistent; bad input raises a :class:`~factored_reco.exceptions.FactoredRecoError`
(exit 2).
"""

from __future__ import annotations

import sys

from factored_reco.cli._common import (
    abstraction_specs,
    load_inputs,
    recorded_warnings,
    relay,
    write_or_print,
)
from factored_reco.consistency import ConsistencyWarning, check_consistency, check_model
from factored_reco.consistency.plots import parse_context, require_grid, write_figures
from factored_reco.continuous.consistency import check_continuous_consistency
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel

__all__ = ["run_check"]


def run_check(args) -> int:
    """Write the report; returns the exit code."""
    model, data = load_inputs(args.model, args.data)
    if data is not None and not model.is_discrete:
        return _continuous(args, model, data)
    if data is None:
        if args.explore:
            raise ConfigError(
                "--explore adds transitions to the expert data's; give the expert data with "
                "--data DATA too"
            )
        return _model_only(args, model)
    specs = abstraction_specs(model, args.abstraction)
    if args.context and not args.plot:
        raise ConfigError("--context chooses the assignment drawn by --plot; give --plot DIR too")
    context = None
    if args.plot:
        require_grid(model)
        context = parse_context(model, args.context) if args.context else None
    with recorded_warnings(ConsistencyWarning) as caught:
        report = check_consistency(
            model,
            data,
            specs,
            suggest=args.suggest,
            explore=[Dataset.load(e, model) for e in args.explore or ()] or None,
        )
    write_or_print(_render(report, args.format), args.output)
    if args.plot:
        for p in write_figures(report, args.plot, context):
            print(f"wrote {p}", file=sys.stderr)
    relay("check", caught, ConsistencyWarning, others=False)
    return 1 if args.strict and report.inconsistent else 0


def _render(report, fmt: str) -> str:
    return report.to_json() if fmt == "json" else report.to_markdown()


def _model_only(args, model: FactoredModel) -> int:
    """Without ``--data``: the structural, data-free report."""
    for flag in ("plot", "context"):
        if getattr(args, flag):
            raise ConfigError(f"--{flag} draws the data's coverage; give --data DATA too")
    report = check_model(model, abstraction_specs(model, args.abstraction))
    write_or_print(_render(report, args.format), args.output)
    return 1 if args.strict and report.inconsistent else 0


def _continuous(args, model: FactoredModel, data: Dataset) -> int:
    """A model with continuous variables, on its data: the empirical tests."""
    for flag in ("plot", "context", "explore"):
        if getattr(args, flag):
            raise ConfigError(
                f"--{flag} is for tabular models; {args.model} has continuous variables"
            )
    specs = abstraction_specs(model, args.abstraction)
    with recorded_warnings(ConsistencyWarning) as caught:
        report = check_continuous_consistency(model, data, specs)
    write_or_print(_render(report, args.format), args.output)
    relay("check", caught, ConsistencyWarning, others=False)
    return 1 if args.strict and report.inconsistent else 0
