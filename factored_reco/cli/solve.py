"""``factored-reco solve``: the recovery MDP of one abstraction, solved and saved.

The solution is :meth:`~factored_reco.recovery.RecoveryMDP.solve` of
:meth:`~factored_reco.recovery.RecoveryMDP.build`, written by
:func:`~factored_reco.persistence.save_solution`.
"""

from __future__ import annotations

from factored_reco.cli._common import abstraction_specs, load_inputs
from factored_reco.persistence import save_solution
from factored_reco.recovery import RecoveryMDP

__all__ = ["run_solve"]


def run_solve(args) -> int:
    """Solve and save; prints the counts; returns 0."""
    model, data = load_inputs(args.model, args.data)
    (spec,) = abstraction_specs(model, [args.abstraction])
    sol = RecoveryMDP.build(model, data, spec).solve(args.gamma, method=args.method)
    save_solution(sol, args.output)
    print(
        f"{sol.mdp.name}: {sol.n_recoverable} recoverable, {sol.n_unrecoverable} unrecoverable, "
        f"{data.n_visited} in the data ({sol.method}); wrote {args.output}"
    )
    return 0
