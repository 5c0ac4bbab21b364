"""Which abstractions the check calls safe, without writing its report, where the data allow a short way.

Safe Dynamic RECO needs only the verdicts of :func:`check_abstractions
<factored_reco.consistency._report.check_abstractions>` (``check.safe``), and the
tabular experiment needs them for thousands of data sets. On data whose every
ground ``(s, a)`` has one outcome ``(s', r, terminated)`` and no failure
step, the check's findings reduce to facts the recovery MDP already holds:

- *empirical*: no statistical test runs (no action is stochastic), and a
  conflict (an ``(s_bar, a)`` of a relevant action with two contexts and two
  ``s_bar'``) is exactly an abstract transition with two outcomes: two
  ``s_bar'`` after one ``(s_bar, a)`` are two ``s'``, so two ground states of
  one ``s_bar`` (one outcome each), two contexts; and an action with two
  outcomes after some ``(s_bar, a)`` changes ``s_bar`` there, so it is
  relevant (unless it always ends the episode, which the MDP leaves out
  too). So the data contradict the abstraction exactly where the MDP is not
  deterministic;
- *context*: a dropped variable that changes in a step of a relevant action
  that does not end the episode;
- *failures*: none in the data, so only the declared failure node counts;
- *structural*: the declared DBN under the relevant actions (cached per
  model).

:func:`safe_verdicts` gives ``[check.safe, ...]`` that way, and None where the
short way does not apply (the caller runs the check): a model without a DBN,
explored steps, a stochastic action, a failure step, no data.
"""

from __future__ import annotations

import numpy as np

from factored_reco.consistency._empirical import _outcome_ids, _stochastic_actions
from factored_reco.data.failures import failure_steps

__all__ = ["safe_verdicts"]


def safe_verdicts(model, data, mdps) -> list[bool] | None:
    """``check_abstractions(model, data, ...)[name].safe`` for each recovery MDP, or None.

    ``mdps``: recovery MDPs built on ``data`` (``RecoveryMDP.build(model,
    data, abstraction)``). None where the short way of the module's docstring
    does not apply.

    Examples
    --------
    >>> from factored_reco import RecoveryMDP, collect, load_model
    >>> from factored_reco.consistency import check_abstractions
    >>> data = collect("taxi", 10, seed=0)
    >>> mdps = [RecoveryMDP.build("taxi", data, a) for a in ("y", "xy")]
    >>> safe_verdicts(load_model("taxi"), data, mdps)
    [True, True]
    >>> [c.safe for c in check_abstractions("taxi", data, ["y", "xy"]).values()]
    [True, True]
    """
    from factored_reco.consistency._report import _declared_findings

    if model.dbn is None or len(data) == 0 or data.n_explored:
        return None
    if failure_steps(data).any() or _stochastic_actions(data, _outcome_ids(data)).any():
        return None
    moved = data.states != data.next_states  # (T, k): which variables each step changes
    if data.terminated is not None:
        moved &= ~data.terminated[:, None]
    out = []
    for mdp in mdps:
        relevant = mdp.relevant_actions()
        names = tuple(model.actions[a] for a in relevant)
        structural, ends, _ = _declared_findings(model, tuple(mdp.variables), names)
        if structural or ends or not mdp.deterministic:
            out.append(False)
            continue
        rest = [int(c) for c in mdp.index.rest]
        taken = np.zeros(model.n_actions, dtype=bool)
        taken[np.asarray(relevant, dtype=np.int64)] = True
        changes = bool(rest) and bool(moved[taken[data.actions]][:, rest].any())
        out.append(not changes)
    return out
