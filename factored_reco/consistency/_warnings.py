"""The warnings of a consistency report: one :class:`ConsistencyWarning` per kind of finding.

:func:`~factored_reco.consistency.check_consistency` issues them (``warn=True``)
after the report is assembled, like gymnasium's env checker: a missing DBN,
an abstraction that is not model-consistent, one that is not safe (the first
failure violation), and a DBN the data contradicts. The report has the details.
"""

from __future__ import annotations

import warnings

from factored_reco.consistency._results import ConsistencyWarning


def _warn(report) -> None:
    """Warn about the findings of ``report``, a :class:`~factored_reco.consistency.ConsistencyReport`."""
    if report.model.dbn is None:
        warnings.warn(
            f"{report.model.source}: the model declares no DBN, so no abstraction can be shown "
            "structurally consistent or safe, and nothing is suggested; learn one with "
            "`factored-reco learn-dbn` (learn_dbn in Python), then check the learned file",
            ConsistencyWarning,
            stacklevel=3,
        )
    for c in report.checks.values():
        if not c.declared or c.consistent:
            continue
        why = []
        if c.structural_violations:
            why.append(
                "DBN: "
                + "; ".join(
                    f"{v.variable}' under {v.action} has parent {v.parent}"
                    for v in c.structural_violations[:3]
                )
            )
        if c.empirical_violations:
            why.append(
                f"data: {len(c.empirical_violations)} contradicting (s_bar, a) group(s), e.g. "
                f"{c.empirical_violations[0].abstract_state} under {c.empirical_violations[0].action}"
            )
        if c.context_violations:
            why.append(
                "data: dropped variables change under relevant actions (the recovery MDP keeps them "
                "fixed): "
                + "; ".join(
                    f"{v.variable} under {v.action} in {v.transitions} of {v.action_transitions} "
                    + ("transition" if v.action_transitions == 1 else "transitions")
                    for v in c.context_violations[:3]
                )
                + (
                    f"; and {len(c.context_violations) - 3} more"
                    if len(c.context_violations) > 3
                    else ""
                )
            )
        if not why:  # only the missing DBN (warned above)
            continue
        warnings.warn(
            f"abstraction {c.name!r} ({', '.join(c.variables)}) is not model-consistent: {'; '.join(why)}",
            ConsistencyWarning,
            stacklevel=3,
        )
    for c in report.checks.values():
        if not c.declared or not c.terminal_violations:
            continue
        v = c.terminal_violations[0]
        more = len(c.terminal_violations) - 1
        if v.structural:
            why = (
                f"the failure node under {v.action} has parents {', '.join(v.parents_outside)}, which "
                "it drops"
            )
            if not report.model.dbn.declares("failure", v.action):
                why += " (no failure parents declared: every end counts as a possible failure)"
        else:
            why = (
                f"in the data, whether {v.action} from {v.abstract_state} is a failure changes with "
                f"{', '.join(v.parents_outside)} ({v.test})"
            )
        warnings.warn(
            f"abstraction {c.name!r} ({', '.join(c.variables)}) is not safe: {why}"
            + (f"; and {more} more" if more else ""),
            ConsistencyWarning,
            stacklevel=3,
        )
    if report.dbn_violations:
        parts = [
            f'{v.action} is declared to always end the episode ({v.model_key} = "always") but '
            "did not in the data"
            if v.test == "always"
            else f"{v.shown} under {v.action} varies with {v.parent} (declared parents: "
            f"{', '.join(v.declared_parents) or 'none'})"
            for v in report.dbn_violations[:3]
        ]
        more = len(report.dbn_violations) - len(parts)
        warnings.warn(
            f"{report.model.source}: the data contradicts the declared DBN: {'; '.join(parts)}"
            + (f"; and {more} more" if more > 0 else ""),
            ConsistencyWarning,
            stacklevel=3,
        )
