"""``factored-reco solve``: the recovery MDP of one abstraction, solved and saved.

For a tabular model the solution is
:meth:`~factored_reco.recovery.mdp.RecoveryMDP.solve` of
:meth:`~factored_reco.recovery.mdp.RecoveryMDP.build`, written by
:func:`~factored_reco.agents.persistence.save_solution`. For a model with continuous
variables the recovery "solution" is the fitted
:class:`~factored_reco.continuous.agent.ContinuousReco` (its PPO policy on
the recovery simulator, with the imitation network, the distance measures
and ``phi_T``), written by :meth:`~factored_reco.continuous.agent.ContinuousReco.save`.
"""

from __future__ import annotations

import shlex
import sys
import time

from factored_reco.cli._common import abstraction_specs, recorded_warnings, relay
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import load_model

__all__ = ["run_solve"]

#: Options of the continuous fit only.
_CONTINUOUS_ONLY = ("distance", "ppo_timesteps", "seed")


def run_solve(args) -> int:
    """Solve (tabular) or fit (continuous) and save; prints a summary; returns 0."""
    model = load_model(args.model)
    if model.is_discrete:
        for flag in _CONTINUOUS_ONLY:
            if getattr(args, flag, None) is not None:
                raise ConfigError(
                    f"--{flag.replace('_', '-')} is for models with continuous variables; "
                    f"{args.model} is tabular"
                )
    data = Dataset.load(args.data, model)
    (spec,) = abstraction_specs(model, [args.abstraction])
    if not model.is_discrete:
        return _continuous(args, model, data, spec)
    from factored_reco.agents.persistence import save_solution
    from factored_reco.recovery.mdp import RecoveryMDP

    gamma = 0.95 if args.gamma is None else args.gamma
    sol = RecoveryMDP.build(model, data, spec).solve(gamma, method=args.method)
    save_solution(sol, args.output)
    print(
        f"{sol.mdp.name}: {sol.n_recoverable} recoverable, {sol.n_unrecoverable} unrecoverable, "
        f"{data.n_visited} in the data ({sol.method}); wrote {args.output}"
    )
    sys.stdout.flush()
    from factored_reco.consistency import check_abstractions

    checks = check_abstractions(
        model, data, [spec], gamma=gamma, solutions={sol.mdp.variables: sol}
    )
    _warn_unsafe(args, next(iter(checks.values())))
    return 0


def _warn_unsafe(args, check) -> None:
    """One line on stderr when ``check`` would call the abstraction unsafe, with the command to see why.

    Silent when it is safe, and when the data and the model show nothing
    either way (no DBN and no contradiction: the check's verdict is unknown).
    """
    reason = check.unsafe_reason()
    if reason is None:
        return
    evidence = shlex.join(
        [
            "factored-reco",
            "check",
            args.model,
            "--data",
            args.data,
            "--abstraction",
            args.abstraction,
        ]
    )
    print(
        f"factored-reco solve: warning: abstraction {check.name!r} ({', '.join(check.variables)}) "
        f"is not safe to recover with: {reason}; the evidence: {evidence}",
        file=sys.stderr,
    )


def _continuous(args, model, data, spec) -> int:
    """Fit continuous RECO with every default (but the options given) and save the agent."""
    from factored_reco.continuous.agent import ContinuousReco, ThresholdWarning

    if args.method != "auto":
        raise ConfigError(
            f"--method {args.method} is for tabular recovery MDPs; a continuous model's recovery "
            "policy is PPO on the recovery simulator"
        )
    kwargs = {}
    if args.gamma is not None:
        kwargs["gamma"] = args.gamma
    if args.ppo_timesteps is not None:
        kwargs["ppo_timesteps"] = args.ppo_timesteps
    if args.seed is not None:
        kwargs["seed"] = args.seed
    t0 = time.perf_counter()
    with recorded_warnings(ThresholdWarning) as caught:
        agent = ContinuousReco(model, spec, distance=args.distance or "l1", **kwargs).fit(data)
    relay("solve", caught, ThresholdWarning)
    from factored_reco.continuous.consistency import check_continuous_consistency

    report = check_continuous_consistency(model, data, [spec], warn=False)
    path = agent.save(args.output)
    t = agent.thresholds_
    name = agent.abstraction_names[0]
    print(
        f"continuous RECO with abstraction '{name}' ({', '.join(agent.variables)}) on {len(data)} "
        f"transitions: zeta_D = {t['zeta_d']:.4g} ({t['zeta_d_source']}), zeta_mu = "
        f"{t['zeta_mu'][name]:.4g}; {t['uniform_in_distribution']:.0%} of uniform states in "
        f"distribution; PPO {agent.ppo_timesteps} steps; {time.perf_counter() - t0:.1f} s; "
        f"wrote {path} (ContinuousReco.load)"
    )
    sys.stdout.flush()
    _warn_unsafe(args, next(iter(report.checks.values())))
    return 0
