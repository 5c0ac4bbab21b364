"""The records of a consistency check: violations, per-abstraction checks, suggestions, the warning.

Plain dataclasses with a ``to_dict`` in the JSON shape of the report
(docs/consistency-report.md), shared by every part of
:mod:`factored_reco.consistency` (which re-exports them: import them from
there).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from factored_reco.consistency._statistics import p_text
from factored_reco.exceptions import UnknownNameError


class ConsistencyWarning(UserWarning):
    """A soft finding of the consistency check (the report has the details)."""


class _ChecksByName:
    """What the reports share: ``report[name]`` (a check), iteration over the checks, ``to_json``.

    A report keeps its checks in a ``checks`` dict by abstraction name; an
    unknown name raises :class:`~factored_reco.exceptions.UnknownNameError`
    (a ``KeyError``) naming those checked.
    """

    checks: dict

    def __getitem__(self, name: str):
        try:
            return self.checks[name]
        except KeyError:
            raise UnknownNameError(
                f"no abstraction {name!r} in the report (checked: {', '.join(self.checks)})"
            ) from None

    def __iter__(self):
        return iter(self.checks.values())

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as JSON text."""
        return json.dumps(self.to_dict(), indent=indent) + "\n"


@dataclass(frozen=True)
class _ActionParent:
    """A DBN edge under ``action``: ``parent`` is a parent of ``variable'``."""

    action: str
    variable: str
    parent: str

    def to_dict(self) -> dict:
        return {"action": self.action, "variable": self.variable, "parent": self.parent}


@dataclass(frozen=True)
class StructuralViolation(_ActionParent):
    """Under relevant ``action``, ``variable'`` has ``parent`` outside the abstraction."""

    def describe(self) -> str:
        return f"`{self.variable}'` under `{self.action}` has parent `{self.parent}`, which the abstraction drops"


@dataclass(frozen=True)
class EmpiricalViolation:
    """The data contradicts an abstraction at one ``(s_bar, a)``.

    Attributes
    ----------
    abstract_state : str
        ``s_bar`` decoded, e.g. ``"x=1"``.
    action : str
    test : str
        ``"conflict"`` (deterministic action: two contexts, two outcomes),
        ``"chi2"`` or ``"monte-carlo"`` (homogeneity test, stochastic action).
    transitions, contexts : int
        Transitions of the group and distinct ground contexts among them.
    outcomes : list of dict
        ``{"next": s_bar' decoded, "count": n, "contexts": distinct contexts}``,
        most frequent first.
    examples : list of dict
        ``{"row", "state", "action", "next_state"}``: data rows, ground states decoded.
    p_value, adjusted_p_value, statistic : float or None
        For a homogeneity test (Holm-adjusted within the abstraction).
    p_value_is_bound : bool
        The p-values are upper bounds: no Monte Carlo table was as extreme as
        the data (``p <= 1/(1 + tables)``); more tables would only lower them.
    context_outcomes : list of str
        For a test: the outcome counts of the contexts that differ most.
    """

    abstract_state: str
    action: str
    test: str
    transitions: int
    contexts: int
    outcomes: list
    examples: list
    varies_with: str | None = None
    p_value: float | None = None
    adjusted_p_value: float | None = None
    statistic: float | None = None
    context_outcomes: list = field(default_factory=list)
    p_value_is_bound: bool = False

    def to_dict(self) -> dict:
        return {
            "abstract_state": self.abstract_state,
            "action": self.action,
            "test": self.test,
            "varies_with": self.varies_with,
            "transitions": self.transitions,
            "contexts": self.contexts,
            "outcomes": list(self.outcomes),
            "p_value": self.p_value,
            "adjusted_p_value": self.adjusted_p_value,
            "p_value_is_bound": self.p_value_is_bound,
            "statistic": self.statistic,
            "context_outcomes": list(self.context_outcomes),
            "examples": list(self.examples),
        }


@dataclass(frozen=True)
class TerminalViolation:
    """An abstraction is not failure-consistent under ``action`` (docs/model-format.md, "Failures").

    Two kinds (``test``):

    - ``"declared"`` (structural, from the DBN): the failure node's parents
      under ``action`` include ``parents_outside``, which the abstraction
      drops, so the recovery MDP copies ``action`` onto contexts where it may
      fail in a way the abstraction cannot see;
    - ``"conflict"``, ``"chi2"`` or ``"monte-carlo"`` (empirical): in the data,
      whether ``action`` from ``abstract_state`` is a failure depends on the
      context (the dropped variables ``parents_outside``): a conflict between
      two contexts under an action deterministic in the data, a homogeneity
      test of the failure rate under a stochastic one (equal rates in every
      context are no violation).

    Attributes
    ----------
    action : str
    parents_outside : tuple of str
        The dropped variables the failure depends on (declared, or found).
    test : str
    abstract_state : str or None
        ``s_bar`` decoded (empirical kinds).
    transitions, failures, contexts : int
        Transitions of the group, the failures among them, distinct contexts.
    examples : list of dict
        ``{"row", "state", "action", "next_state", "reward", "terminated"}``:
        data rows, a failing one first.
    p_value, adjusted_p_value : float or None
        For a homogeneity test (Holm-adjusted among the abstraction's
        failure tests, a family of its own).
    p_value_is_bound : bool
        The p-values are upper bounds (no Monte Carlo table as extreme as the data).
    """

    action: str
    parents_outside: tuple
    test: str = "declared"
    abstract_state: str | None = None
    transitions: int = 0
    failures: int = 0
    contexts: int = 0
    examples: list = field(default_factory=list)
    p_value: float | None = None
    adjusted_p_value: float | None = None
    p_value_is_bound: bool = False

    @property
    def structural(self) -> bool:
        """True for a violation read off the declared DBN."""
        return self.test == "declared"

    def to_dict(self) -> dict:
        out = {
            "action": self.action,
            "parents_outside": list(self.parents_outside),
            "kind": "structural" if self.structural else "empirical",
            "test": self.test,
        }
        if not self.structural:
            out.update(
                {
                    "abstract_state": self.abstract_state,
                    "transitions": self.transitions,
                    "failures": self.failures,
                    "contexts": self.contexts,
                    "p_value": self.p_value,
                    "adjusted_p_value": self.adjusted_p_value,
                    "p_value_is_bound": self.p_value_is_bound,
                    "evidence": list(self.examples),
                }
            )
        return out

    def describe(self) -> str:
        outside = ", ".join(f"`{v}`" for v in self.parents_outside)
        if self.structural:
            return (
                f"under `{self.action}` the failure node has parents {outside}, which the "
                "abstraction drops"
            )
        how = (
            "in two contexts with different outcomes"
            if self.test == "conflict"
            else f"({self.test} test, {p_text(self.p_value, self.p_value_is_bound)}, "
            f"{p_text(self.adjusted_p_value, self.p_value_is_bound, 'Holm-adjusted')})"
        )
        return (
            f"`{self.abstract_state}` under `{self.action}`: whether the step is a failure "
            f"changes with {outside} {how}; {self.failures} of {self.transitions} transitions from "
            f"{self.contexts} contexts fail"
        )


@dataclass(frozen=True)
class StructuralContextWarning(_ActionParent):
    """A hint from the DBN: under relevant ``action``, dropped ``variable'`` has kept ``parent``.

    The recovery MDP keeps every dropped variable at its value. A DBN declares
    parents, not whether a value stays the same, so it cannot say that this
    fails; but a dropped variable whose next value depends on a kept one is
    likely to change with it under ``action``. Not a violation: the data check
    (:class:`ContextViolation`) decides.
    """

    def describe(self) -> str:
        return (
            f"`{self.variable}'` under `{self.action}` has parent `{self.parent}`, which the "
            f"abstraction keeps: `{self.variable}` may change there, which the recovery MDP does not model"
        )


@dataclass(frozen=True)
class ContextViolation:
    """In the data, dropped ``variable`` changed under relevant ``action``.

    The recovery MDP (Definition 1) keeps every variable outside the
    abstraction at its value under every action; such a transition shows that
    the real environment does not, so a recoverable state need not reach the
    data. Transitions that end the episode (``terminated``) are not counted.

    Attributes
    ----------
    action, variable : str
    transitions : int
        Transitions under ``action`` with ``s[variable] != s'[variable]``.
    action_transitions : int
        Transitions under ``action`` that were checked (those not ending the episode).
    share : float
        ``transitions / action_transitions``.
    examples : list of dict
        ``{"row", "state", "action", "next_state"}``: data rows, ground states
        decoded, different changes of ``variable`` first.
    """

    action: str
    variable: str
    transitions: int
    action_transitions: int
    share: float
    examples: list

    def to_dict(self) -> dict:
        return {
            "action": self.action,
            "variable": self.variable,
            "transitions": self.transitions,
            "action_transitions": self.action_transitions,
            "share": self.share,
            "examples": list(self.examples),
        }

    def describe(self) -> str:
        noun = "transition" if self.action_transitions == 1 else "transitions"
        return (
            f"`{self.variable}` changes under `{self.action}` in {self.transitions} of "
            f"{self.action_transitions} {noun} ({100 * self.share:.1f}%)"
        )


def _example_text(e: dict) -> str:
    """One example row of a finding (a dict of ``EmpiricalViolation.examples``) as text.

    >>> _example_text({"row": 4, "state": "x=1", "action": "east", "next_state": "x=2"})
    'row 4: x=1 --east--> x=2'
    """
    return f"row {e['row']}: {e['state']} --{e['action']}--> {e['next_state']}"


@dataclass(frozen=True)
class DBNViolation:
    """The data contradicts the declared DBN: ``variable'`` under ``action`` varies with ``parent``.

    ``evidence`` holds readable lines: the outcome of ``variable'`` per value of
    ``parent`` with the declared parents held fixed, example rows, and the
    p-value for a stochastic action. ``node`` says which DBN node it is about:
    ``"variable"`` (a next-slice variable), ``"reward"``, ``"terminal"`` or
    ``"failure"`` (the end nodes, whose ``variable`` is the node's name).
    ``key`` is the model-file key that declares the parents in question.
    ``p_value_is_bound``: the p-values are upper bounds (no Monte Carlo table
    as extreme as the data).
    """

    action: str
    variable: str
    parent: str
    declared_parents: tuple
    test: str
    evidence: list
    p_value: float | None = None
    adjusted_p_value: float | None = None
    node: str = "variable"
    key: str = ""
    p_value_is_bound: bool = False

    @property
    def shown(self) -> str:
        """``x'`` for a next-slice variable, the node's name for an end node."""
        return f"{self.variable}'" if self.node == "variable" else self.node

    @property
    def model_key(self) -> str:
        """The model-file key that declares the parents, e.g. ``[dbn.action.east] x``,
        ``[dbn] reward`` or ``[dbn.ends.dropoff] terminal``."""
        if self.key:
            return self.key
        if self.node == "variable":
            return f"[dbn.action.{self.action}] {self.variable}"
        return f"[dbn.ends.{self.action}] {self.node}"

    def to_dict(self) -> dict:
        return {
            "action": self.action,
            "variable": self.variable,
            "node": self.node,
            "parent": self.parent,
            "declared_parents": list(self.declared_parents),
            "model_key": self.model_key,
            "test": self.test,
            "p_value": self.p_value,
            "adjusted_p_value": self.adjusted_p_value,
            "p_value_is_bound": self.p_value_is_bound,
            "evidence": list(self.evidence),
        }


def _structural_phrase(v) -> str:
    action, variable, parent = (v.action, v.variable, v.parent) if hasattr(v, "action") else v
    return (
        f"inconsistent with its DBN: {variable}' under {action} has parent {parent}, which it drops"
    )


def _empirical_phrase(v) -> str:
    if isinstance(v, dict):  # the continuous residual test
        return (
            f"inconsistent with the data: {v['dropped_variable']} predicts the abstract change "
            f"under {v['action']}"
        )
    with_ = f" with {v.varies_with}" if v.varies_with else " with the context"
    return (
        f"inconsistent with the data: from {v.abstract_state} under {v.action} the outcome "
        f"changes{with_}"
    )


def _context_phrase(v) -> str:
    if isinstance(v, dict):
        return f"dropped variable {v['variable']} changes under {v['action']} in the data"
    return (
        f"dropped variable {v.variable} changes under {v.action} in {v.transitions} of "
        f"{v.action_transitions} transitions of the data (recovery keeps it fixed)"
    )


def _terminal_phrase(v) -> str:
    outside = ", ".join(v.parents_outside)
    if v.structural:
        return f"unsafe ends: the failure end under {v.action} depends on {outside}, which it drops"
    return f"unsafe ends: the data shows failing ends under {v.action} from {v.abstract_state}"


class _SafetyVerdicts:
    """``terminal_consistent``, ``safe`` and ``verdict`` of a tabular or continuous abstraction check.

    The host has ``consistent``, ``dbn_declared`` and the lists
    ``structural_violations``, ``empirical_violations``, ``context_violations``
    and ``terminal_violations``.
    """

    @property
    def terminal_consistent(self) -> bool:
        """Failure-consistent: no failure that depends on a dropped variable.

        Structurally (the failure node's parents under every relevant action
        are kept) and empirically (no ``(s_bar, a)`` of the data whose failure
        outcome changes with the context: a conflict, or a rejected
        homogeneity test); False when the model has no DBN (the failure
        node's parents are unknown).
        """
        return self.dbn_declared and not self.terminal_violations

    @property
    def safe(self) -> bool:
        """Structurally, empirically, context and failure consistent: recover with it."""
        return self.consistent and self.terminal_consistent

    def unsafe_reason(self) -> str | None:
        """Why the check calls the abstraction unsafe, as one phrase; None when it shows nothing.

        The first kind of evidence that breaks it (the DBN, the data's
        transitions, dropped variables that change, failing ends), its first
        instance and how many more. None when the abstraction is safe, and when
        no evidence exists (a model without a DBN whose data contradicts
        nothing: unknown, not shown unsafe).
        """
        if self.safe:
            return None
        for kinds, text in (
            (self.structural_violations, _structural_phrase),
            (self.empirical_violations, _empirical_phrase),
            (self.context_violations, _context_phrase),
            (self.terminal_violations, _terminal_phrase),
        ):
            if kinds:
                more = len(kinds) - 1
                return text(kinds[0]) + (f" (and {more} more)" if more else "")
        return None

    @property
    def verdict(self) -> str:
        """One word for the summary: ``"safe"``, or what breaks first.

        ``"inconsistent"`` (transitions: DBN or data), ``"context changes"``,
        ``"unsafe ends"`` (failures only).
        """
        if self.safe:
            return "safe"
        if self.structural_violations or self.empirical_violations:
            return "inconsistent"
        if self.context_violations:
            return "context changes"
        if not self.dbn_declared:
            return "no DBN" if not self.terminal_violations else "unsafe ends"
        return "unsafe ends"


@dataclass(eq=False)
class AbstractionCheck(_SafetyVerdicts):
    """Everything the report says about one abstraction.

    Attributes
    ----------
    name : str
    variables : tuple of str
    declared : bool
        Named by the caller (or the model) rather than suggested.
    abstract_states : int
        ``|S_bar|``.
    relevant_actions : list of str
        ``Delta(mu, D)``.
    structural_violations : list of StructuralViolation
    empirical_violations : list of EmpiricalViolation
    context_violations : list of ContextViolation
        Transitions of the data under a relevant action in which a dropped
        variable changed (the recovery MDP keeps them fixed).
    structural_context_warnings : list of StructuralContextWarning
        Dropped variables whose DBN parents under a relevant action include a
        kept one (a hint, not a violation).
    recoverable_states, unrecoverable_states : int
        ``|S_P|`` and the ground states neither in ``S_D`` nor in ``S_P``.
    request_share : float
        Share of uniformly drawn ground states in which RECO with this
        abstraction requests (``unrecoverable_states / |S|``).
    abstract_states_seen, abstract_transitions : int
        Distinct ``mu(s)`` of the data and distinct ``(s_bar, a, s_bar')``.
    groups_compared : int
        Relevant ``(s_bar, a)`` groups seen from at least two contexts (and,
        for stochastic actions, with at least ``min_count`` transitions).
    groups_single_context : int
        Groups seen from one context only (nothing to compare).
    tests, tests_without_verdict : int
        Homogeneity tests run (stochastic actions), and those skipped for
        having fewer than ``min_count`` transitions.
    stochastic_actions : list of str
        Relevant actions treated as stochastic for these variables.
    context_transitions_checked, terminal_transitions_skipped : int
        Transitions under relevant actions checked for context changes, and
        those left out because they end the episode.
    terminal_violations : list of TerminalViolation
        Why the abstraction is not failure-consistent: declared failure
        parents it drops under a relevant action, and ``(s_bar, a)`` of the
        data whose failure outcome depends on the context.
    failing_transitions : int
        Transitions of the data under relevant actions that are failures
        (:func:`~factored_reco.consistency.possible_failures`).
    terminal_tests, terminal_tests_without_verdict : int
        Homogeneity tests of the failure outcome (stochastic relevant
        actions; their own Holm family), and those skipped for having fewer
        than ``min_count`` transitions.
    solution : RecoverySolution
        The solved recovery MDP (for plots and agents; not serialized). A check
        may hold a zero-argument function instead, which solves on first
        access (the recoverable counts need only the exact reachability).
    """

    name: str
    variables: tuple
    declared: bool
    abstract_states: int
    relevant_actions: list
    structural_violations: list
    empirical_violations: list
    recoverable_states: int
    unrecoverable_states: int
    request_share: float
    abstract_states_seen: int
    abstract_transitions: int
    groups_compared: int
    groups_single_context: int
    tests: int
    tests_without_verdict: int
    stochastic_actions: list
    context_violations: list = field(default_factory=list)
    structural_context_warnings: list = field(default_factory=list)
    context_transitions_checked: int = 0
    terminal_transitions_skipped: int = 0
    terminal_violations: list = field(default_factory=list)
    failing_transitions: int = 0
    terminal_tests: int = 0
    terminal_tests_without_verdict: int = 0
    solution: object = field(default=None, repr=False)
    #: False for a model without a DBN: the structural verdicts are unknown (hence False).
    dbn_declared: bool = True

    @property
    def structurally_consistent(self) -> bool:
        """No declared parent outside the abstraction (False when the model has no DBN)."""
        return self.dbn_declared and not self.structural_violations

    @property
    def empirically_consistent(self) -> bool:
        """No contradiction in the data (not a proof: unseen groups are not checked).

        Neither an ``(s_bar, a)`` group whose outcome depends on the context,
        nor a dropped variable that changes under a relevant action.
        """
        return not self.empirical_violations and not self.context_violations

    @property
    def consistent(self) -> bool:
        """Model-consistent for transitions: structurally and empirically (context changes included)."""
        return self.structurally_consistent and self.empirically_consistent

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "declared": self.declared,
            "abstract_states": self.abstract_states,
            "relevant_actions": list(self.relevant_actions),
            "structurally_consistent": self.structurally_consistent if self.dbn_declared else None,
            "structural_violations": [v.to_dict() for v in self.structural_violations],
            "empirically_consistent": self.empirically_consistent,
            "empirical_violations": [v.to_dict() for v in self.empirical_violations],
            "context_violations": [v.to_dict() for v in self.context_violations],
            "structural_context_warnings": [v.to_dict() for v in self.structural_context_warnings],
            "recoverable_states": self.recoverable_states,
            "unrecoverable_states": self.unrecoverable_states,
            "request_share_uniform": self.request_share,
            "abstract_states_seen": self.abstract_states_seen,
            "abstract_transitions": self.abstract_transitions,
            "groups_compared": self.groups_compared,
            "groups_single_context": self.groups_single_context,
            "tests": self.tests,
            "tests_without_verdict": self.tests_without_verdict,
            "stochastic_actions": list(self.stochastic_actions),
            "context_transitions_checked": self.context_transitions_checked,
            "terminal_transitions_skipped": self.terminal_transitions_skipped,
            "terminal_consistent": self.terminal_consistent if self.dbn_declared else None,
            "terminal_violations": [v.to_dict() for v in self.terminal_violations],
            "failing_transitions": self.failing_transitions,
            "terminal_tests": self.terminal_tests,
            "terminal_tests_without_verdict": self.terminal_tests_without_verdict,
            "safe": self.safe,
            "verdict": self.verdict,
        }


@dataclass(frozen=True)
class Suggestion:
    """A variable set closed under DBN parents for its own relevant actions.

    ``empirically_consistent``, ``terminal_consistent`` and ``safe`` are those
    of its :class:`AbstractionCheck`; ``context_violations`` counts its
    (action, dropped variable) pairs that change in the data.
    """

    variables: tuple
    abstract_states: int
    relevant_actions: list
    empirically_consistent: bool
    recoverable_states: int
    unrecoverable_states: int
    context_violations: int = 0
    terminal_consistent: bool = True
    safe: bool = True

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "abstract_states": self.abstract_states,
            "relevant_actions": list(self.relevant_actions),
            "empirically_consistent": self.empirically_consistent,
            "recoverable_states": self.recoverable_states,
            "unrecoverable_states": self.unrecoverable_states,
            "context_violations": self.context_violations,
            "terminal_consistent": self.terminal_consistent,
            "safe": self.safe,
        }


def _check_solution(self: AbstractionCheck):
    sol = self.__dict__.get("_solution")
    if callable(sol):
        sol = self.__dict__["_solution"] = sol()
    return sol


def _set_check_solution(self: AbstractionCheck, sol) -> None:
    self.__dict__["_solution"] = sol


# `solution` stays a dataclass field (constructor argument) and reads through this property:
# a callable is solved on first access (what check_consistency stores for the suggestions)
AbstractionCheck.solution = property(
    _check_solution, _set_check_solution, doc="The recovery solution (see the class attributes)."
)
