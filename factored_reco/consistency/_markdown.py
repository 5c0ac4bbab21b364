"""The Markdown rendering of a consistency report (:meth:`ConsistencyReport.to_markdown`).

The summary table first, then coverage, the ranked suggestions, the evidence
for every finding (the DBN against the data, then each abstraction) and the
method with the settings used.
"""

from __future__ import annotations

from factored_reco.consistency._results import _example_text
from factored_reco.consistency._statistics import p_text
from factored_reco.consistency._structural import dbn_markdown


def _monte_carlo_text(s: dict) -> str:
    """How the Monte Carlo p-values were drawn, for the report's method paragraph."""
    if "sequential" not in s.get("statistic", ""):
        return (
            f"{s['n_resamples']} Monte Carlo tables, more for p-values near the threshold; a Monte Carlo "
            f"p-value is (1 + tables as extreme) / (1 + tables), so with none as extreme it is an upper bound"
        )
    from factored_reco.consistency._statistics import _stop_count

    h = _stop_count(s["alpha"], s["n_resamples"])
    return (
        f"up to {s['n_resamples']} Monte Carlo tables per test, more for p-values near the threshold, each "
        f"test from its own random stream (the seed and the test's tables); sequential (Besag & Clifford): a "
        f"test stops once {h} tables are as extreme as the data, with p = {h} / tables drawn, which could not "
        f"have been significant at alpha after all the draws; otherwise p = (1 + tables as extreme) / "
        f"(1 + tables), so with none as extreme it is an upper bound"
    )


def _pct(x: float | None) -> str:
    """A share as a percentage, ``-`` for none.

    >>> _pct(0.1234), _pct(None)
    ('12.3%', '-')
    """
    return "-" if x is None else f"{100 * x:.1f}%"


def _n(count: int, noun: str) -> str:
    """A count with its noun, plural when needed.

    >>> _n(1, "transition"), _n(3, "transition")
    ('1 transition', '3 transitions')
    """
    return f"{count} {noun}" + ("" if count == 1 else "s")


def _empirical_cell(n_groups: int, n_context: int) -> str:
    """The *empirical* cell of the summary: contradicting groups and context changes.

    >>> _empirical_cell(0, 0), _empirical_cell(4, 0), _empirical_cell(0, 1), _empirical_cell(2, 3)
    ('no contradiction', '**contradicted** (4)', '**context changes** (1)', '**contradicted** (2), **context changes** (3)')
    """
    parts = []
    if n_groups:
        parts.append(f"**contradicted** ({n_groups})")
    if n_context:
        parts.append(f"**context changes** ({n_context})")
    return ", ".join(parts) or "no contradiction"


def _end_cell(c) -> str:
    """The *failures* cell of the summary.

    >>> from types import SimpleNamespace as NS
    >>> _end_cell(NS(terminal_violations=[]))
    'consistent'
    >>> _end_cell(NS(terminal_violations=[NS(structural=True), NS(structural=False)]))
    '**unsafe** (1 declared, 1 in the data)'
    """
    if not c.terminal_violations:
        return "consistent" if getattr(c, "dbn_declared", True) else "no DBN"
    declared = sum(1 for v in c.terminal_violations if v.structural)
    data = len(c.terminal_violations) - declared
    parts = ([f"{declared} declared"] if declared else []) + (
        [f"{data} in the data"] if data else []
    )
    return f"**unsafe** ({', '.join(parts)})"


def _verdict_cell(c) -> str:
    """The overall verdict of one abstraction.

    >>> from types import SimpleNamespace as NS
    >>> _verdict_cell(NS(safe=True, verdict="safe")), _verdict_cell(NS(safe=False, verdict="unsafe ends"))
    ('**safe**', 'not safe (unsafe ends)')
    """
    return "**safe**" if c.safe else f"not safe ({c.verdict})"


def _markdown(r) -> str:
    """The Markdown text of ``r``, a :class:`~factored_reco.consistency.ConsistencyReport`."""
    L: list[str] = []
    add = L.append
    for section in (_header, _summary, _coverage, _suggestions, _dbn_evidence):
        section(r, add)
    for c in r.checks.values():
        _abstraction_evidence(r, c, add)
    for section in (_declared_dbn, _method):
        section(r, add)
    return "\n".join(L)


def _header(r, add) -> None:
    """The title and what the report was made from."""

    m, d = r.model, r.data
    add(f"# Consistency report: {m.name}")
    add("")
    add(
        f"Model `{m.source}`, data `{d.source}`: {len(d)} transitions in {d.n_episodes} episodes, "
        f"{d.n_visited} distinct states in the data (`S_D`) of {r.n_states} ground states."
    )
    dyn = getattr(r, "dynamics", None)
    if dyn is not None and len(dyn) != len(d):
        add(
            f"The data-driven tests also use {len(dyn) - len(d)} exploration transitions "
            f"(`{dyn.source}`: explored steps and exploration data); `S_D`, the recovery MDPs and "
            "the relevant actions come from the expert's steps only."
        )
    if r.stochastic_actions:
        add(
            f"Stochastic actions (some `(s, a)` of the data led to two different states): "
            f"{', '.join(r.stochastic_actions)}; the others are treated as deterministic."
        )
    else:
        add("Every action is deterministic in the data (no `(s, a)` led to two different states).")
    add(f"A failure is {r.settings.get('failure', 'as docs/model-format.md, Failures, says')}.")
    add("")


def _summary(r, add) -> None:
    """The summary table and the verdicts in words."""

    m, d = r.model, r.data
    add("## Summary")
    add("")
    if not r.checks:
        add(
            "No abstraction checked: the model declares none and none was requested; see the suggestions."
        )
        add("")
    add(
        "| abstraction | variables | abstract states | relevant actions | structural | empirical "
        "| failures | verdict | recoverable `S_P` | unrecoverable | requests (uniform states) |"
    )
    add("|---|---|---:|---|---|---|---|---|---:|---:|---:|")
    for c in r.checks.values():
        structural = (
            "no DBN"
            if not c.dbn_declared
            else "consistent"
            if c.structurally_consistent
            else f"**violated** ({len(c.structural_violations)})"
        )
        empirical = _empirical_cell(len(c.empirical_violations), len(c.context_violations))
        label = f"`{c.name}`" + ("" if c.declared else " (suggested)")
        add(
            f"| {label} | {', '.join(c.variables)} | {c.abstract_states} | {', '.join(c.relevant_actions) or '-'} "
            f"| {structural} | {empirical} | {_end_cell(c)} | {_verdict_cell(c)} "
            f"| {c.recoverable_states} | {c.unrecoverable_states} | {_pct(c.request_share)} |"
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
    declared = [c for c in r.checks.values() if c.declared]
    if declared:
        if r.safe:
            add(
                f"Safe (structurally, empirically, context and failure consistent): "
                f"{', '.join(f'`{n}`' for n in r.safe)}; Safe Dynamic RECO (`reco_safe`) recovers with "
                f"them and requests in {_pct(r.safe_request_share)}."
            )
        else:
            add(
                "No requested abstraction is safe: Safe Dynamic RECO (`reco_safe`) falls back to the full "
                f"state (imitation, with requests in {_pct(r.safe_request_share)})."
            )
        ends = [c.name for c in declared if c.consistent and not c.terminal_consistent]
        if ends:
            add(
                f"Consistent for transitions but not for failures: {', '.join(f'`{n}`' for n in ends)}; "
                "recovering with them may fail in ways the abstraction cannot see."
            )
    hinted = [c for c in r.checks.values() if c.structural_context_warnings]
    if hinted:
        add(
            "The DBN hints that a dropped variable may change under a relevant action (its parents include a "
            "kept variable) for " + ", ".join(f"`{c.name}`" for c in hinted) + "; see the evidence."
        )
    if m.dbn is None:
        add(
            f"The model declares no DBN: the structural and failure verdicts, the DBN check and "
            f"the suggestions need one, so no abstraction is shown safe. Learn it from data: "
            f"`factored-reco learn-dbn {m.source} --data {d.source} -o learned.toml`, review it, "
            "and check `learned.toml` (see docs/learning-the-dbn.md)."
        )
    else:
        add(
            f"DBN against the data: {len(r.dbn_violations)} contradiction(s) in {r.dbn_pairs_checked} "
            "(action, node) pairs checked."
        )
    add("")


def _coverage(r, add) -> None:
    """How much of each abstraction the data shows."""

    add("## Coverage")
    add("")
    add(
        "| abstraction | abstract states seen | abstract transitions | (s_bar, a) groups compared "
        "| one context only | tests | tests without verdict | stochastic relevant actions "
        "| checked for context changes (ends and failures skipped) |"
    )
    add("|---|---:|---:|---:|---:|---:|---:|---|---:|")
    for c in r.checks.values():
        add(
            f"| `{c.name}` | {c.abstract_states_seen} of {c.abstract_states} | {c.abstract_transitions} "
            f"| {c.groups_compared} | {c.groups_single_context} | {c.tests} | {c.tests_without_verdict} "
            f"| {', '.join(c.stochastic_actions) or '-'} "
            f"| {c.context_transitions_checked} ({c.terminal_transitions_skipped}) |"
        )
    add("")


def _suggestions(r, add) -> None:
    """The suggested abstractions (closed under the DBN's parents), ranked."""

    m = r.model
    add("## Suggested abstractions")
    add("")
    if r.suggestions:
        add(
            "Variable sets closed under the DBN's parents for their own relevant actions (so structurally "
            "consistent), ranked: no contradiction in the data (no contradicting group, no dropped variable "
            "that changes under a relevant action) first, then larger `|S_bar|`."
        )
        add("")
        add(
            "| rank | variables | abstract states | relevant actions | empirical | failures "
            "| recoverable `S_P` | requests (uniform states) |"
        )
        add("|---:|---|---:|---|---|---|---:|---:|")
        for i, s in enumerate(r.suggestions, 1):
            emp = "no contradiction" if s.empirically_consistent else "**contradicted**"
            if s.context_violations:
                emp += f" ({s.context_violations} context change(s))"
            end = "consistent" if s.terminal_consistent else "**unsafe**"
            add(
                f"| {i} | {', '.join(s.variables)} | {s.abstract_states} | {', '.join(s.relevant_actions)} | {emp} "
                f"| {end} | {s.recoverable_states} | {_pct(s.unrecoverable_states / r.n_states)} |"
            )
    elif m.dbn is None:
        add("None: the suggestions are the variable sets closed under the DBN's parents (no DBN).")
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


def _dbn_evidence(r, add) -> None:
    """The evidence section's start: the declared DBN against the data."""

    m = r.model
    add("## Evidence")
    add("")
    add("### The DBN against the data")
    add("")
    if m.dbn is None:
        add("Not checked: the model declares no DBN.")
    elif not r.dbn_violations:
        add(
            f"No contradiction: under every action, each next-slice variable (and the reward and episode "
            f"end, where the data has them) is explained by its declared parents in the data "
            f"({r.dbn_pairs_checked} (action, node) pairs, {r.dbn_tests} tests)."
        )
    for v in r.dbn_violations:
        if v.test == "always":
            add(
                f"- **`{v.action}` is declared to always end the episode, but the data shows it "
                f'going on** (`{v.model_key} = "always"`); drop the declaration if the data is right.'
            )
            for line in v.evidence:
                add(f"    - `{line.strip()}`" if line.startswith("  row") else f"  - {line}")
            continue
        add(
            f"- **`{v.shown}` under `{v.action}` varies with `{v.parent}`** (declared parents: "
            f"{', '.join(v.declared_parents) or 'none'}); add `{v.parent}` to `{v.model_key}` "
            "if the data is right."
        )
        for line in v.evidence:
            add(f"    - `{line.strip()}`" if line.startswith("  row") else f"  - {line}")
    add("")


def _abstraction_evidence(r, c, add) -> None:
    """The evidence on one checked abstraction ``c``."""

    add(f"### `{c.name}` ({', '.join(c.variables)})")
    add("")
    if not c.dbn_declared and c.empirically_consistent:
        add(
            f"No contradiction in the data ({c.groups_compared} groups compared, "
            f"{_n(c.context_transitions_checked, 'transition')} checked for context changes); "
            "without a DBN that is not model-consistency: the contexts the data does not show "
            "are unknown."
        )
        add("")
        _episode_ends(c, add)
        return
    if c.consistent:
        add(
            f"Model-consistent as far as the data shows: the DBN keeps every relevant action's parents inside the "
            f"abstraction, no (s_bar, a) group of the data disagrees between contexts "
            f"({c.groups_compared} groups compared), and no dropped variable changes under a relevant action "
            f"({_n(c.context_transitions_checked, 'transition')} checked)."
        )
        add("")
        _context_hints(c, add)
        _episode_ends(c, add)
        return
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
                f"{o['next']} ({o['count']} times, {o['contexts']} contexts)" for o in v.outcomes
            )
            add(
                f"- `{v.abstract_state}` under `{v.action}`: {v.transitions} transitions from {v.contexts} "
                f"contexts lead to {outs}."
            )
            if v.p_value is not None:
                add(
                    f"  The outcome changes with {v.varies_with} across all abstract states ({v.test} test, "
                    f"{p_text(v.p_value, v.p_value_is_bound)}, "
                    f"{p_text(v.adjusted_p_value, v.p_value_is_bound, 'Holm-adjusted')}); here:"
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
    if c.context_violations:
        add(
            f"Context changes (data): the recovery MDP keeps the dropped variables at their values, but under "
            f"these relevant actions they change ({_n(c.context_transitions_checked, 'transition')} "
            f"checked, {c.terminal_transitions_skipped} that end the episode skipped); keep the variable in the "
            "abstraction, or do not recover with it."
        )
        add("")
        for v in c.context_violations:
            add(f"- {v.describe()}:")
            for e in v.examples:
                add(f"    - `{_example_text(e)}`")
        add("")
    _context_hints(c, add)
    if c.structural_violations and c.empirically_consistent:
        add(
            f"The data does not contradict it ({c.groups_compared} groups compared): the contexts in which "
            "the dropped parent changes the outcome of a relevant action do not occur in the data. The "
            "declared DBN says they exist, so recovery may fail there in the real environment."
        )
        add("")
    _episode_ends(c, add)


def _declared_dbn(r, add) -> None:
    """The declared DBN, node by node."""

    m = r.model
    add("## Declared DBN")
    add("")
    if m.dbn is None:
        add("None (the model file has no `[dbn]` tables).")
    else:
        dbn_markdown(m, add)
    add("")


def _method(r, add) -> None:
    """How every test of the report is made (settings from ``r.settings``)."""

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
        f"({_monte_carlo_text(s)}; seed {s['seed']}). "
        f"The DBN check groups each action's transitions by a variable's declared parents and asks whether "
        f"its next value still changes with another variable (the same rules; when several do, forward "
        f"selection names the one that explains most, then re-tests the others with it held fixed), and "
        f"does the same for the reward, episode-end and failure nodes with their declared parents when the "
        f"data has rewards and episode ends (the failure node: when it says which steps fail). "
        f"Context changes: the recovery MDP keeps the dropped variables at their values (Definition 1), so "
        f"any transition under a relevant action in which one of them changes is reported; transitions that "
        f"end the episode are skipped (nothing follows them). The DBN cannot say that a variable keeps its "
        f"value, so a dropped variable whose parents under a relevant action include a kept one is only a hint. "
        f"Recoverable counts solve the recovery MDP with gamma = {s['gamma']}. "
        f"Failures ({s.get('failure', 'see docs/model-format.md, Failures')}; a failure step is "
        f"absorbing with value 0 in every recovery MDP): an abstraction is failure-consistent when, "
        f"under every relevant action, the declared parents of the failure node (`[dbn] failure`, "
        f"`[dbn.ends.ACTION] failure`; undeclared: those of the episode end, and of the reward where a "
        f"step that does not end can fail) are kept, and the failure outcome of no (s_bar, a) of the "
        f"data changes with the dropped variables: under a deterministic action two contexts that "
        f"disagree, under a stochastic one a test of the failure indicator against each outside "
        f"variable and all of them jointly (the same rules as above; the failure tests of an "
        f"abstraction are a family of their own). Equal failure rates in every context are no "
        f"violation. Safe = structurally, empirically, context and failure consistent."
    )
    add("")


def _episode_ends(c, add) -> None:
    """The failure evidence of one abstraction."""
    tests = (
        f"; {_n(c.terminal_tests, 'failure test')}"
        + (
            f", {c.terminal_tests_without_verdict} without a verdict (too few transitions)"
            if c.terminal_tests_without_verdict
            else ""
        )
        if c.terminal_tests or c.terminal_tests_without_verdict
        else ""
    )
    if not c.dbn_declared and not c.terminal_violations:
        add(
            f"Failures: no contradiction in the data ({_n(c.failing_transitions, 'failure')} "
            f"under relevant actions{tests}); the failure node's parents are unknown without a DBN."
        )
        add("")
        return
    if c.terminal_consistent:
        add(
            f"Failures: consistent (the failure node's parents are kept under every relevant action; "
            f"{_n(c.failing_transitions, 'failure')} in the data under relevant actions{tests}, none "
            "whose outcome changes with the context)."
        )
        add("")
        return
    declared = [v for v in c.terminal_violations if v.structural]
    data = [v for v in c.terminal_violations if not v.structural]
    add(
        "Not failure-consistent: the recovery MDP copies relevant actions onto contexts where they "
        "may fail in a way the abstraction cannot see."
    )
    add("")
    for v in declared:
        add(f"- {v.describe()}.")
    for v in data:
        add(f"- {v.describe()}:")
        for e in v.examples:
            tail = ""
            if e.get("terminated") is not None:
                tail = (
                    " (ends"
                    + (f", reward {e['reward']:g}" if e.get("reward") is not None else "")
                    + ")"
                )
                if not e["terminated"]:
                    tail = " (goes on)"
            add(f"    - `{_example_text(e)}`{tail}")
    add("")


def _context_hints(c, add) -> None:
    """The DBN's hints that a dropped variable may change (not violations)."""
    if not c.structural_context_warnings:
        return
    add(
        "Hint from the DBN (not a violation: a DBN cannot say that a variable keeps its value; the data "
        "check above decides):"
    )
    add("")
    for w in c.structural_context_warnings:
        add(f"- {w.describe()}.")
    add("")
