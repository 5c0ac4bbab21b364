"""The Markdown rendering of a consistency report (:meth:`ConsistencyReport.to_markdown`).

The summary table first, then coverage, the ranked suggestions, the evidence
for every finding (the DBN against the data, then each abstraction) and the
method with the settings used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from factored_reco._consistency_types import _example_text

if TYPE_CHECKING:
    from factored_reco.consistency import ConsistencyReport


def _pct(x: float | None) -> str:
    """A share as a percentage, ``-`` for none.

    >>> _pct(0.1234), _pct(None)
    ('12.3%', '-')
    """
    return "-" if x is None else f"{100 * x:.1f}%"


def _markdown(r: ConsistencyReport) -> str:
    m, d = r.model, r.data
    L: list[str] = []
    add = L.append
    add(f"# Consistency report: {m.name}")
    add("")
    add(
        f"Model `{m.source}`, data `{d.source}`: {len(d)} transitions in {d.n_episodes} episodes, "
        f"{d.n_visited} distinct states in the data (`S_D`) of {r.n_states} ground states."
    )
    if r.stochastic_actions:
        add(
            f"Stochastic actions (some `(s, a)` of the data led to two different states): "
            f"{', '.join(r.stochastic_actions)}; the others are treated as deterministic."
        )
    else:
        add("Every action is deterministic in the data (no `(s, a)` led to two different states).")
    add("")
    add("## Summary")
    add("")
    if not r.checks:
        add(
            "No abstraction checked: the model declares none and none was requested; see the suggestions."
        )
        add("")
    add(
        "| abstraction | variables | abstract states | relevant actions | structural | empirical "
        "| recoverable `S_P` | unrecoverable | requests (uniform states) |"
    )
    add("|---|---|---:|---|---|---|---:|---:|---:|")
    for c in r.checks.values():
        structural = (
            "consistent"
            if c.structurally_consistent
            else f"**violated** ({len(c.structural_violations)})"
        )
        empirical = (
            "no contradiction"
            if c.empirically_consistent
            else f"**contradicted** ({len(c.empirical_violations)})"
        )
        label = f"`{c.name}`" + ("" if c.declared else " (suggested)")
        add(
            f"| {label} | {', '.join(c.variables)} | {c.abstract_states} | {', '.join(c.relevant_actions) or '-'} "
            f"| {structural} | {empirical} | {c.recoverable_states} | {c.unrecoverable_states} | {_pct(c.request_share)} |"
        )
    add("")
    add(
        f"Without recovery (Imitation) an agent requests in {_pct(r.imitation_request_share)} of uniformly "
        f"drawn states (those outside `S_D`)."
    )
    dyn = r.dynamic_request_share
    if dyn is not None:
        names = ", ".join(f"`{c.name}`" for c in r.checks.values() if c.declared and c.consistent)
        add(f"Dynamic RECO over the consistent abstractions ({names}) requests in {_pct(dyn)}.")
    if r.inconsistent:
        add(
            f"Not model-consistent: {', '.join(f'`{n}`' for n in r.inconsistent)}; their recoverable counts are "
            "optimistic (recovery may not reach the data in the real environment)."
        )
    add(
        f"DBN against the data: {len(r.dbn_violations)} contradiction(s) in {r.dbn_pairs_checked} "
        "(action, variable) pairs checked."
    )
    add("")

    add("## Coverage")
    add("")
    add(
        "| abstraction | abstract states seen | abstract transitions | (s_bar, a) groups compared "
        "| one context only | tests | tests without verdict | stochastic relevant actions |"
    )
    add("|---|---:|---:|---:|---:|---:|---:|---|")
    for c in r.checks.values():
        add(
            f"| `{c.name}` | {c.abstract_states_seen} of {c.abstract_states} | {c.abstract_transitions} "
            f"| {c.groups_compared} | {c.groups_single_context} | {c.tests} | {c.tests_without_verdict} "
            f"| {', '.join(c.stochastic_actions) or '-'} |"
        )
    add("")

    add("## Suggested abstractions")
    add("")
    if r.suggestions:
        add(
            "Variable sets closed under the DBN's parents for their own relevant actions (so structurally "
            "consistent), ranked: no contradiction in the data first, then larger `|S_bar|`."
        )
        add("")
        add(
            "| rank | variables | abstract states | relevant actions | empirical | recoverable `S_P` | requests (uniform states) |"
        )
        add("|---:|---|---:|---|---|---:|---:|")
        for i, s in enumerate(r.suggestions, 1):
            emp = "no contradiction" if s.empirically_consistent else "**contradicted**"
            add(
                f"| {i} | {', '.join(s.variables)} | {s.abstract_states} | {', '.join(s.relevant_actions)} | {emp} "
                f"| {s.recoverable_states} | {_pct(s.unrecoverable_states / r.n_states)} |"
            )
    else:
        add("No closed variable set recovers any state on this data.")
    if r.not_suggested:
        add("")
        add(
            "Closed but left out (no relevant action, or no recoverable state on this data): "
            + "; ".join("{" + ", ".join(v) + "}" for v in r.not_suggested)
            + "."
        )
    add("")

    add("## Evidence")
    add("")
    add("### The DBN against the data")
    add("")
    if not r.dbn_violations:
        add(
            f"No contradiction: under every action, each next-slice variable is explained by its declared "
            f"parents in the data ({r.dbn_pairs_checked} (action, variable) pairs, {r.dbn_tests} tests)."
        )
    for v in r.dbn_violations:
        add(
            f"- **`{v.variable}'` under `{v.action}` varies with `{v.parent}`** (declared parents: "
            f"{', '.join(v.declared_parents) or 'none'}); add `{v.parent}` to `[dbn.action.{v.action}] {v.variable}` "
            "if the data is right."
        )
        for line in v.evidence:
            add(f"    - `{line.strip()}`" if line.startswith("  row") else f"  - {line}")
    add("")
    for c in r.checks.values():
        add(f"### `{c.name}` ({', '.join(c.variables)})")
        add("")
        if c.consistent:
            add(
                f"Model-consistent as far as the data shows: the DBN keeps every relevant action's parents inside the "
                f"abstraction, and no (s_bar, a) group of the data disagrees between contexts "
                f"({c.groups_compared} groups compared)."
            )
            add("")
            continue
        if c.structural_violations:
            add("Structural (declared DBN):")
            add("")
            for v in c.structural_violations:
                add(f"- {v.describe()}.")
            add("")
        if c.empirical_violations:
            add(
                f"Empirical (data): {len(c.empirical_violations)} contradiction(s); each shows the (s_bar, a) "
                "group where the outcome depends most on the context."
            )
            add("")
            shown = max(1, 2 * r.settings.get("max_examples", 3))
            for v in c.empirical_violations[:shown]:
                outs = "; ".join(
                    f"{o['next']} ({o['count']} times, {o['contexts']} contexts)"
                    for o in v.outcomes
                )
                add(
                    f"- `{v.abstract_state}` under `{v.action}`: {v.transitions} transitions from {v.contexts} "
                    f"contexts lead to {outs}."
                )
                if v.p_value is not None:
                    add(
                        f"  The outcome changes with {v.varies_with} across all abstract states ({v.test} test, "
                        f"p = {v.p_value:.3g}, Holm-adjusted {v.adjusted_p_value:.3g}); here:"
                    )
                else:
                    add("  Outcomes of the two contexts that differ most:")
                for line in v.context_outcomes:
                    add(f"  - {line}")
                for e in v.examples:
                    add(f"    - `{_example_text(e)}`")
            hidden = len(c.empirical_violations) - shown
            if hidden > 0:
                add(f"- ... and {hidden} more (all of them are in the JSON report).")
            add("")
        if not c.empirical_violations:
            add(
                f"The data does not contradict it ({c.groups_compared} groups compared): the contexts in which "
                "the dropped parent changes the outcome of a relevant action do not occur in the data. The "
                "declared DBN says they exist, so recovery may fail there in the real environment."
            )
            add("")

    s = r.settings
    add("## Method")
    add("")
    add(
        f"Relevant actions (Definition 4): actions that change the abstract state somewhere in the data. "
        f"Structural consistency (Definition 5): under every relevant action, the declared parents of every "
        f"abstracted variable are abstracted too. Empirical consistency: transitions grouped by (s_bar, a); "
        f"under a deterministic action two contexts with different s_bar' contradict the abstraction; under a "
        f"stochastic one, a test of s_bar' against each outside variable (and against all of them jointly), "
        f"stratified by s_bar ({s['statistic']}); a test with fewer than {s['min_count']} transitions in "
        f"informative strata gives no verdict; p-values Holm-adjusted per abstraction at alpha = {s['alpha']} "
        f"({s['n_resamples']} Monte Carlo tables, more for p-values near the threshold; a Monte Carlo p-value "
        f"is (1 + tables as extreme) / (1 + tables), so with none as extreme it is an upper bound; seed "
        f"{s['seed']}). "
        f"The DBN check groups each action's transitions by a variable's declared parents and asks whether "
        f"its next value still changes with another variable (the same rules; when several do, forward "
        f"selection names the one that explains most, then re-tests the others with it held fixed). "
        f"Recoverable counts solve the recovery MDP with gamma = {s['gamma']}."
    )
    add("")
    return "\n".join(L)
