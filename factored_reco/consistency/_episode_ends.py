"""Failure consistency of one abstraction, from the data (:func:`_end_empirical`).

The structural half (failure parents the abstraction drops) is
:meth:`factored_reco.model.dbn.DBN.end_violations`; this module reads the
data: does the failure outcome of an ``(s_bar, a)`` (a failure step, by the
one definition of :func:`~factored_reco.data.failures.failure_steps`) change
with the dropped variables? Under an action deterministic in the data, two
contexts that disagree contradict the abstraction (a conflict); under a
stochastic one, a homogeneity test of the failure indicator against the
dropped variables does (the tests of :mod:`factored_reco.consistency._statistics`,
with the transition tests' family rules: Holm's adjustment, ``min_count``,
Monte Carlo where a table is sparse; the failure tests of an abstraction are
a family of their own). Equal failure rates in every context (busting on a
hit whatever the dealer shows) are no violation; an ``(s_bar, a)`` seen in a
single context has nothing to compare, and is judged by the structural check
and by the recovery MDP, where its failures are absorbing. Findings are
:class:`~factored_reco.consistency._results.TerminalViolation` records.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from factored_reco._unique import runs, stable_argsort, unique
from factored_reco.consistency._empirical import _action_mask, _Context
from factored_reco.consistency._results import TerminalViolation
from factored_reco.consistency._statistics import _decide, _g_statistic, _strata_tables, _Unit
from factored_reco.data.abstract import AbstractData
from factored_reco.model.space import column_ids


def _end_empirical(ctx: _Context, ab: AbstractData, relevant: list[int]):
    """Empirical failure consistency of one abstraction (see :class:`TerminalViolation`).

    Only ``(s_bar, a)`` groups of relevant actions with a failure in the data
    can disagree. Under an action deterministic in the data, a group with a
    failing and a non-failing context is a conflict; under a stochastic one,
    the failure indicator is tested against each dropped variable and all of
    them jointly, stratified by ``s_bar`` (a family of its own per
    abstraction, Holm-adjusted; forward selection names the variables).

    Returns the violations and ``{"failing_transitions", "terminal_tests",
    "terminal_tests_without_verdict"}``.
    """
    model = ctx.model
    n = ab.n_abstract
    flag = ctx.failures
    taken = _action_mask(ab.n_actions, relevant)[ab.actions]
    stats = {
        "failing_transitions": int(np.count_nonzero(flag & taken)),
        "terminal_tests": 0,
        "terminal_tests_without_verdict": 0,
    }
    if stats["failing_transitions"] == 0:
        return [], stats
    rows = np.flatnonzero(taken)
    cols = [model.variable_index(v) for v in ab.variables]
    rest = [int(c) for c in ab.index.rest]
    decode = ab.index.abstract_space.decode
    g = ab.actions[rows] * n + ab.states[rows]
    failing_groups = unique(g[flag[rows]])
    keep = np.isin(g, failing_groups)
    rows, g = rows[keep], g[keep]
    order = stable_argsort(g)
    rows, g = rows[order], g[order]
    groups, start, size = runs(g)

    def record(gid: int, r: np.ndarray, test: str, outside, t=None) -> TerminalViolation:
        out = flag[r]
        first = [int(x) for x in r[out][:1]] + [int(x) for x in r[~out][: ctx.max_examples - 1]]
        return TerminalViolation(
            action=model.actions[gid // n],
            parents_outside=tuple(outside),
            test=test,
            abstract_state=ctx.fmt_values(cols, decode(gid % n)),
            transitions=int(len(r)),
            failures=int(np.count_nonzero(out)),
            contexts=int(len(unique(ab.contexts[r]))),
            examples=[ctx.end_example(x) for x in first],
            p_value=None if t is None else t.p_value,
            adjusted_p_value=None if t is None else t.adjusted,
            p_value_is_bound=t is not None and t.p_is_bound,
        )

    found: dict[int, TerminalViolation] = {}
    # deterministic actions: a failing and a non-failing context of one (s_bar, a)
    fails = np.add.reduceat(flag[rows].astype(np.int64), start)
    conflict = ~ctx.stochastic[groups // n] & (fails < size)
    for i in np.flatnonzero(conflict):
        gid = int(groups[i])
        r = rows[start[i] : start[i] + size[i]]
        out = flag[r]
        # the dropped variables that differ between a failing and a non-failing row
        fr, okr = ctx.data.states[r[out]][:, rest], ctx.data.states[r[~out]][:, rest]
        diff = fr[:, None, :] != okr[None, :, :]
        f, o = np.unravel_index(np.argmin(diff.sum(-1)), diff.shape[:2])
        outside = [model.variable_names[rest[j]] for j in np.flatnonzero(diff[f, o])]
        v = record(
            gid, np.concatenate([r[out][f : f + 1], r[~out][o : o + 1]]), "conflict", outside
        )
        found[gid] = replace(
            v,
            transitions=int(len(r)),
            failures=int(np.count_nonzero(out)),
            contexts=int(len(unique(ab.contexts[r]))),
        )
    # stochastic actions: does the failure outcome depend on a dropped variable, given s_bar?
    units = []
    for a in relevant:
        if not ctx.stochastic[a] or not rest:
            continue
        ra = np.flatnonzero(ab.actions == a)
        if not flag[ra].any():
            continue
        units.append(
            _Unit(ra, ctx.data.states[ra], flag[ra].astype(np.int64), cols, rest, joint=True)
        )
    tests = [t for u in units for t in u.run_first(ctx)]
    stats["terminal_tests"] = len(tests)
    stats["terminal_tests_without_verdict"] = sum(u.no_verdict for u in units)
    _decide(tests, ctx)
    for u in units:
        for q, t, before in u.select(ctx, len(tests)):
            strata = column_ids(u.S, before, model.sizes)
            codes = u.S[:, q] if q is not None else column_ids(u.S, rest, model.sizes)
            tables, ids = _strata_tables(strata, codes, u.out, return_ids=True)
            loud = ids[int(np.argmax([_g_statistic(tb, tb.sum(1), tb.sum(0)) for tb in tables]))]
            in_s = u.rows[strata == loud]
            gid = int(ab.actions[in_s[0]]) * n + int(ab.states[in_s[0]])
            outside = (
                [model.variable_names[q]]
                if q is not None
                else [model.variable_names[c] for c in rest]
            )
            if gid in found:
                continue
            found[gid] = record(gid, in_s, t.method, outside, t)
    violations = sorted(
        found.values(),
        key=lambda v: (
            v.test != "conflict",
            -v.failures,
            model.action_index(v.action),
            v.abstract_state,
        ),
    )
    return violations, stats
