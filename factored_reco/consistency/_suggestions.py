"""Suggested abstractions: variable sets closed under the DBN's parents, checked and ranked.

A suggestion is a variable set closed under the declared parents of its own
recovery-relevant actions (so structurally consistent by construction,
:func:`~factored_reco.consistency._structural._closed_candidates`) that
recovers at least one state on the data. Suggestions are ranked: no
contradiction in the data first, then failure-consistent ones, then larger
abstract state spaces, then more recoverable states.
"""

from __future__ import annotations

from collections.abc import Callable

from factored_reco.consistency._results import AbstractionCheck, Suggestion
from factored_reco.consistency._structural import _closed_candidates
from factored_reco.model.factored_model import FactoredModel

__all__ = ["rank_suggestions"]


def rank_suggestions(
    model: FactoredModel,
    checks: dict[str, AbstractionCheck],
    relevant_of: Callable[[tuple], list],
    check_of: Callable[[tuple], AbstractionCheck],
) -> tuple[list[Suggestion], list[tuple], dict[str, AbstractionCheck]]:
    """The ranked suggestions, the closed sets left out, and the checks of the new ones.

    Parameters
    ----------
    model : FactoredModel
    checks : dict
        The checks already made (by name); a suggestion that is one of them
        reuses it.
    relevant_of : callable
        ``relevant_of(variables) -> action indices``, the set's relevant
        actions (cheap: no recovery MDP).
    check_of : callable
        ``check_of(variables) -> AbstractionCheck``, the full check of a set.

    Returns
    -------
    suggestions : list of Suggestion
        Ranked, best first.
    not_suggested : list of tuple
        Closed sets without a relevant action or without a recoverable state.
    extra : dict
        The checks of suggestions not in ``checks``, by name, in rank order.
    """
    suggestions, not_suggested, made = [], [], {}
    for vs in _closed_candidates(model, lambda v: [model.actions[a] for a in relevant_of(v)]):
        if not relevant_of(vs):
            not_suggested.append(vs)
            continue
        name = model.abstraction_name(vs)
        chk = checks.get(name) if name in checks and checks[name].variables == vs else None
        if chk is None:
            chk = check_of(vs)
        if chk.recoverable_states == 0:
            not_suggested.append(vs)
            continue
        suggestions.append(
            Suggestion(
                vs,
                chk.abstract_states,
                chk.relevant_actions,
                chk.empirically_consistent,
                chk.recoverable_states,
                chk.unrecoverable_states,
                context_violations=len(chk.context_violations),
                terminal_consistent=chk.terminal_consistent,
                safe=chk.safe,
            )
        )
        if name not in checks:
            made[name] = chk
    order = {v: i for i, v in enumerate(model.variable_names)}
    suggestions.sort(
        key=lambda s: (
            not s.empirically_consistent,
            not s.terminal_consistent,
            -s.abstract_states,
            -s.recoverable_states,
            [order[v] for v in s.variables],
        )
    )
    extra = {}
    for s in suggestions:
        name = model.abstraction_name(s.variables)
        if name in made:
            extra[name] = made[name]
    return suggestions, not_suggested, extra
