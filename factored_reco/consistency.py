"""Which abstractions are safe to recover with, and why: the consistency report.

:func:`check_consistency` examines every abstraction of a tabular model against
an expert data set and returns a :class:`ConsistencyReport`:

- the recovery-relevant actions ``Delta(mu, D)`` (Definition 4 of the paper,
  from :meth:`RecoveryMDP.relevant_actions`);
- **structural** model-consistency (Definition 5) from the declared DBN: under
  every relevant action, the parents of every abstracted variable lie inside
  the abstraction (:meth:`DBN.violations`);
- **empirical** model-consistency from the data: the transitions are grouped
  by ``(s_bar, a)``; under a deterministic action two ground contexts with
  different ``s_bar'`` contradict the abstraction, under a stochastic action a
  test of homogeneity across contexts does;
- the **DBN against the data**: a next-slice variable whose value, given its
  declared parents and the action, changes with another variable means the
  model file is wrong;
- coverage: ``|S_D|``, recoverable and unrecoverable ground states, and the
  share of uniformly drawn states in which an agent would have to request;
- suggested abstractions: every variable set closed under DBN parents for its
  own relevant actions, ranked.

Hard input errors raise :class:`~factored_reco.exceptions.FactoredRecoError`
subclasses; findings (an inconsistent abstraction, a contradicted DBN) go into
the report and a :class:`ConsistencyWarning`, like gymnasium's env checker.

Statistics
----------
An action is *stochastic* for a set of variables when some ground pair
``(s, a)`` of the data led to two different values of them; otherwise it is
treated as deterministic, and any disagreement between contexts is a
violation. For a stochastic action, the outcome is tested against each
variable outside the abstraction (and against all of them jointly), stratified
by the abstract state: the G statistic (log-likelihood ratio) summed over the
strata, with the chi-square p-value when every expected count is at least 5
and otherwise a Monte Carlo conditional test (tables with the observed margins
drawn by ``scipy.stats.random_table``, exact for any counts). A test with fewer
than ``min_count`` transitions gives no verdict. The p-values of one
abstraction (and those of the DBN check) are adjusted with Holm's step-down
method, so the chance of a false violation is at most ``alpha`` per
abstraction; when several variables are significant, forward selection names
the strongest and re-tests the others with it held fixed.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> # two steps east in row 0 and one in row 2 (passenger at R, going to G)
>>> data = Dataset(model, states=[[0, 0, 0, 1], [0, 1, 0, 1], [2, 1, 0, 1]], actions=[2, 2, 2],
...                next_states=[[0, 1, 0, 1], [0, 1, 0, 1], [2, 2, 0, 1]])
>>> report = check_consistency(model, data, ["x", "xy"], warn=False)
>>> report["x"].structurally_consistent, report["x"].structural_violations[0]
(False, StructuralViolation(action='east', variable='x', parent='y'))
>>> v = report["x"].empirical_violations[0]        # the wall between x=1 and x=2 in row 0
>>> v.abstract_state, v.action, [o["next"] for o in v.outcomes]
('x=1', 'east', ['x=1', 'x=2'])
>>> report["xy"].consistent, report["xy"].relevant_actions
(True, ['east'])

References
----------
Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from Expert
Demonstrations." ICAPS 2021 (Definitions 4 and 5).
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factored_reco.dataset import AbstractData, Dataset
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model import FactoredModel, load_model
from factored_reco.space import radix_multipliers

__all__ = [
    "check_consistency",
    "ConsistencyReport",
    "AbstractionCheck",
    "StructuralViolation",
    "EmpiricalViolation",
    "DBNViolation",
    "Suggestion",
    "ConsistencyWarning",
    "run_check_command",
]

#: Keys every report's :meth:`ConsistencyReport.to_dict` has (DESIGN.md).
REPORT_KEYS = (
    "model",
    "transitions",
    "states_in_data",
    "abstractions",
    "suggested_abstractions",
    "dbn_violations",
)
#: Keys of every entry of ``to_dict()["abstractions"]``.
ABSTRACTION_KEYS = (
    "variables",
    "abstract_states",
    "relevant_actions",
    "structurally_consistent",
    "structural_violations",
    "empirically_consistent",
    "empirical_violations",
    "recoverable_states",
    "unrecoverable_states",
)

_MAX_CANDIDATES = 256  # suggested abstractions examined at most
_MC_CHUNK = 20_000  # Monte Carlo tables drawn at once
_MAX_RESAMPLES = 200_000


class ConsistencyWarning(UserWarning):
    """A soft finding of the consistency check (the report has the details)."""


# ---------------------------------------------------------------------------
# Findings
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class StructuralViolation:
    """Under relevant ``action``, ``variable'`` has ``parent`` outside the abstraction."""

    action: str
    variable: str
    parent: str

    def to_dict(self) -> dict:
        return {"action": self.action, "variable": self.variable, "parent": self.parent}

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
            "statistic": self.statistic,
            "context_outcomes": list(self.context_outcomes),
            "examples": list(self.examples),
        }


@dataclass(frozen=True)
class DBNViolation:
    """The data contradicts the declared DBN: ``variable'`` under ``action`` varies with ``parent``.

    ``evidence`` holds readable lines: the outcome of ``variable'`` per value of
    ``parent`` with the declared parents held fixed, example rows, and the
    p-value for a stochastic action.
    """

    action: str
    variable: str
    parent: str
    declared_parents: tuple
    test: str
    evidence: list
    p_value: float | None = None
    adjusted_p_value: float | None = None

    def to_dict(self) -> dict:
        return {
            "action": self.action,
            "variable": self.variable,
            "parent": self.parent,
            "declared_parents": list(self.declared_parents),
            "test": self.test,
            "p_value": self.p_value,
            "adjusted_p_value": self.adjusted_p_value,
            "evidence": list(self.evidence),
        }


@dataclass(eq=False)
class AbstractionCheck:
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
    solution : RecoverySolution
        The solved recovery MDP (for plots; not serialized).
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
    solution: object = field(default=None, repr=False)

    @property
    def structurally_consistent(self) -> bool:
        return not self.structural_violations

    @property
    def empirically_consistent(self) -> bool:
        """No contradiction in the data (not a proof: unseen groups are not checked)."""
        return not self.empirical_violations

    @property
    def consistent(self) -> bool:
        return self.structurally_consistent and self.empirically_consistent

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "declared": self.declared,
            "abstract_states": self.abstract_states,
            "relevant_actions": list(self.relevant_actions),
            "structurally_consistent": self.structurally_consistent,
            "structural_violations": [v.to_dict() for v in self.structural_violations],
            "empirically_consistent": self.empirically_consistent,
            "empirical_violations": [v.to_dict() for v in self.empirical_violations],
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
        }


@dataclass(frozen=True)
class Suggestion:
    """A variable set closed under DBN parents for its own relevant actions."""

    variables: tuple
    abstract_states: int
    relevant_actions: list
    empirically_consistent: bool
    recoverable_states: int
    unrecoverable_states: int

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "abstract_states": self.abstract_states,
            "relevant_actions": list(self.relevant_actions),
            "empirically_consistent": self.empirically_consistent,
            "recoverable_states": self.recoverable_states,
            "unrecoverable_states": self.unrecoverable_states,
        }


# ---------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------


@dataclass(eq=False)
class ConsistencyReport:
    """The result of :func:`check_consistency`.

    Index it by abstraction name (``report["xy"]``); :meth:`to_dict` gives the
    JSON shape of DESIGN.md, :meth:`to_markdown` a report for people.

    Attributes
    ----------
    model : FactoredModel
    data : Dataset
    checks : dict of str to AbstractionCheck
        In the order checked: the requested abstractions, then (with
        ``suggest=True``) the suggested ones not already among them.
    suggestions : list of Suggestion
        Ranked: empirically uncontradicted first, then larger ``|S_bar|``, then
        more recoverable states.
    not_suggested : list of tuple
        Closed variable sets left out of the suggestions: no relevant action,
        or no recoverable state on this data.
    dbn_violations : list of DBNViolation
    dbn_pairs_checked : int
        ``(action, variable)`` pairs of the DBN compared with the data.
    stochastic_actions : list of str
        Actions some ground ``(s, a)`` of the data led to two different states.
    settings : dict
        ``alpha``, ``min_count``, ``n_resamples``, ``seed``, ``gamma``, ``correction``.
    """

    model: FactoredModel
    data: Dataset
    checks: dict
    suggestions: list
    not_suggested: list
    dbn_violations: list
    dbn_pairs_checked: int
    dbn_tests: int
    stochastic_actions: list
    settings: dict

    def __getitem__(self, name: str) -> AbstractionCheck:
        try:
            return self.checks[name]
        except KeyError:
            raise KeyError(
                f"no abstraction {name!r} in the report (checked: {', '.join(self.checks)})"
            ) from None

    def __iter__(self):
        return iter(self.checks.values())

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def imitation_request_share(self) -> float:
        """Share of uniformly drawn states outside ``S_D`` (Imitation requests there)."""
        return (self.n_states - self.data.n_visited) / self.n_states

    @property
    def dynamic_request_share(self) -> float | None:
        """Share of uniform states that no consistent requested abstraction recovers (Dynamic RECO).

        None when no requested abstraction is consistent.
        """
        sols = [c.solution for c in self.checks.values() if c.declared and c.consistent]
        if not sols:
            return None
        covered = np.zeros(self.n_states, dtype=bool)
        covered[self.data.visited_ids] = True
        for sol in sols:
            covered |= sol.by_ground_id("distance") > 0
        return (self.n_states - int(covered.sum())) / self.n_states

    @property
    def inconsistent(self) -> list[str]:
        """Names of the requested abstractions that are not model-consistent."""
        return [c.name for c in self.checks.values() if c.declared and not c.consistent]

    # ------------------------------------------------------------ serialize
    def to_dict(self) -> dict:
        """The report as plain JSON types (keys: see DESIGN.md)."""
        dyn = self.dynamic_request_share
        return {
            "model": self.model.name,
            "model_source": self.model.source,
            "data_source": self.data.source,
            "transitions": len(self.data),
            "episodes": self.data.n_episodes,
            "states_in_data": self.data.n_visited,
            "ground_states": self.n_states,
            "stochastic_actions": list(self.stochastic_actions),
            "coverage": {
                "imitation_request_share_uniform": self.imitation_request_share,
                "dynamic_request_share_uniform": dyn,
            },
            "abstractions": {name: c.to_dict() for name, c in self.checks.items()},
            "suggested_abstractions": [list(s.variables) for s in self.suggestions],
            "suggestions": [s.to_dict() for s in self.suggestions],
            "not_suggested": [list(v) for v in self.not_suggested],
            "dbn_violations": [v.to_dict() for v in self.dbn_violations],
            "dbn_pairs_checked": self.dbn_pairs_checked,
            "dbn_tests": self.dbn_tests,
            "settings": dict(self.settings),
        }

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as JSON text."""
        return json.dumps(self.to_dict(), indent=indent) + "\n"

    def to_markdown(self) -> str:
        """A report a person reads: the summary table first, then the evidence."""
        return _markdown(self)

    def __repr__(self) -> str:
        return (
            f"ConsistencyReport(model={self.model.name!r}, transitions={len(self.data)}, "
            f"abstractions={list(self.checks)}, inconsistent={self.inconsistent}, "
            f"dbn_violations={len(self.dbn_violations)})"
        )


# ---------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------


def check_consistency(
    model: FactoredModel | str,
    data: Dataset | str,
    abstractions=None,
    *,
    suggest: bool = False,
    alpha: float = 0.01,
    min_count: int = 10,
    n_resamples: int = 1999,
    seed: int | np.random.Generator | None = 0,
    gamma: float = 0.95,
    max_examples: int = 3,
    warn: bool = True,
) -> ConsistencyReport:
    """Check abstractions and the declared DBN of a tabular model against expert data.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model (a path or bundled name is loaded).
    data : Dataset or str
        Expert transitions of that model (a path is loaded with :meth:`Dataset.load`).
    abstractions : sequence, optional
        Declared names or variable lists; default: every abstraction the model
        declares.
    suggest : bool
        Also give the full check of every suggested abstraction (the ranked
        list of suggestions is always computed).
    alpha : float
        Family-wise level of the homogeneity tests: Holm's correction within
        each abstraction and within the DBN check (default 0.01).
    min_count : int
        Fewest transitions (in strata where both the tested variable and the
        outcome vary) for a test to give a verdict.
    n_resamples : int
        Monte Carlo tables per test; tests whose p-value is below ``alpha`` are
        redrawn with enough tables to resolve Holm's threshold.
    seed : int, Generator or None
        Randomness of the Monte Carlo tests (the same seed gives the same report).
    gamma : float
        Discount of the recovery MDPs solved for the recoverable counts.
    max_examples : int
        Example rows per finding.
    warn : bool
        Issue a :class:`ConsistencyWarning` per soft finding.

    Returns
    -------
    ConsistencyReport

    Raises
    ------
    DatasetError
        The data is empty or belongs to another model.
    ModelFileError
        The model is not tabular.
    AbstractionError
        An unknown abstraction or variable.
    ConfigError
        ``alpha``, ``min_count``, ``n_resamples``, ``gamma`` or ``max_examples``
        out of range.

    Examples
    --------
    >>> from factored_reco.baselines.expert import collect
    >>> report = check_consistency("taxi", collect("taxi", 20, seed=0), warn=False)
    >>> [(c.name, c.consistent) for c in report]
    [('y', True), ('xy', True), ('xyp', True)]
    >>> report["xy"].relevant_actions
    ['south', 'north', 'east', 'west']
    """
    from factored_reco.policies import as_rng
    from factored_reco.recovery import RecoveryMDP

    model = load_model(model)
    model.require_discrete("check_consistency")
    if isinstance(data, (str, Path)):
        data = Dataset.load(data, model)
    if not isinstance(data, Dataset):
        raise DatasetError(f"data must be a Dataset or a data set path; got {type(data).__name__}")
    if data.model.content_hash != model.content_hash:
        raise DatasetError(
            f"{data.source}: the data set belongs to model {data.model.name!r} ({data.model.source}), "
            f"not to {model.name!r} ({model.source}); load it with Dataset.load(path, model)"
        )
    if len(data) == 0:
        raise DatasetError(f"{data.source}: the data set has no transitions; nothing to check")
    if not (isinstance(alpha, (int, float)) and 0.0 < alpha < 1.0):
        raise ConfigError(f"alpha must satisfy 0 < alpha < 1; got {alpha!r}")
    for name, value, low in (
        ("min_count", min_count, 1),
        ("n_resamples", n_resamples, 99),
        ("max_examples", max_examples, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ConfigError(f"{name} must be an integer >= {low}; got {value!r}")
    if not 0.0 < gamma < 1.0:
        raise ConfigError(f"gamma must satisfy 0 < gamma < 1; got {gamma!r}")
    rng = as_rng(seed)
    settings = {
        "alpha": float(alpha),
        "min_count": int(min_count),
        "n_resamples": int(n_resamples),
        "seed": seed if isinstance(seed, (int, type(None))) else "Generator",
        "gamma": float(gamma),
        "correction": "holm",
        "max_examples": int(max_examples),
        "statistic": "G (log-likelihood ratio); chi-square p-value if every expected count >= 5, "
        "else a Monte Carlo conditional test",
    }
    ctx = _Context(
        model, data, rng, float(alpha), int(min_count), int(n_resamples), int(max_examples)
    )

    if abstractions is None:
        specs = list(model.abstractions.values())
    elif isinstance(abstractions, str):
        specs = [abstractions]
    else:
        specs = list(abstractions)
    variable_sets: list[tuple[str, ...]] = []
    for spec in specs:
        vs = model.abstraction(spec)
        if vs not in variable_sets:
            variable_sets.append(vs)

    mdps: dict[tuple, object] = {}

    def mdp_of(vs: tuple[str, ...]):
        if vs not in mdps:
            mdps[vs] = RecoveryMDP.build(model, data, list(vs))
        return mdps[vs]

    checks: dict[str, AbstractionCheck] = {}
    for vs in variable_sets:
        chk = _check_abstraction(ctx, mdp_of(vs), gamma, declared=True)
        checks[chk.name] = chk

    # suggestions: closed sets under parents for their own relevant actions
    suggestions, not_suggested, extra = [], [], {}
    for vs in _closed_candidates(
        model, lambda v: [model.actions[a] for a in mdp_of(v).relevant_actions()]
    ):
        rel = mdp_of(vs).relevant_actions()
        if not rel:
            not_suggested.append(vs)
            continue
        name = model.abstraction_name(vs)
        chk = checks.get(name) if name in checks and checks[name].variables == vs else None
        if chk is None:
            chk = _check_abstraction(ctx, mdp_of(vs), gamma, declared=False)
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
            )
        )
        if name not in checks:
            extra[name] = chk
    order = {v: i for i, v in enumerate(model.variable_names)}
    suggestions.sort(
        key=lambda s: (
            not s.empirically_consistent,
            -s.abstract_states,
            -s.recoverable_states,
            [order[v] for v in s.variables],
        )
    )
    if suggest:
        for s in suggestions:
            name = model.abstraction_name(s.variables)
            if name in extra:
                checks[name] = extra[name]

    dbn_violations, pairs_checked, dbn_tests = _dbn_check(ctx)
    stochastic = [
        model.actions[a] for a in np.flatnonzero(_stochastic_actions(data, data.next_state_ids))
    ]
    report = ConsistencyReport(
        model=model,
        data=data,
        checks=checks,
        suggestions=suggestions,
        not_suggested=not_suggested,
        dbn_violations=dbn_violations,
        dbn_pairs_checked=pairs_checked,
        dbn_tests=dbn_tests,
        stochastic_actions=stochastic,
        settings=settings,
    )
    if warn:
        _warn(report)
    return report


def _warn(report: ConsistencyReport) -> None:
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
        warnings.warn(
            f"abstraction {c.name!r} ({', '.join(c.variables)}) is not model-consistent: {'; '.join(why)}",
            ConsistencyWarning,
            stacklevel=3,
        )
    if report.dbn_violations:
        parts = [
            f"{v.variable}' under {v.action} varies with {v.parent} (declared parents: "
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


# ---------------------------------------------------------------------------
# Shared state of one check
# ---------------------------------------------------------------------------


@dataclass
class _Context:
    model: FactoredModel
    data: Dataset
    rng: np.random.Generator
    alpha: float
    min_count: int
    n_resamples: int
    max_examples: int

    def example(self, row: int) -> dict:
        d, m = self.data, self.model
        return {
            "row": int(row),
            "state": m.format_state(d.states[row]),
            "action": m.actions[int(d.actions[row])],
            "next_state": m.format_state(d.next_states[row]),
        }

    def example_line(self, row: int) -> str:
        e = self.example(row)
        return f"row {e['row']}: {e['state']} --{e['action']}--> {e['next_state']}"

    def fmt_values(self, columns, values) -> str:
        """``name=label`` pairs of some variables (columns of the state vector)."""
        parts = []
        for c, v in zip(columns, np.asarray(values).tolist()):
            var = self.model.variables[int(c)]
            parts.append(f"{var.name}={var.values[int(v)]}")
        return ", ".join(parts)


def _key(states: np.ndarray, columns, sizes) -> np.ndarray:
    """Mixed-radix key of some columns of value vectors (0 for no columns)."""
    columns = list(columns)
    if not columns:
        return np.zeros(len(states), dtype=np.int64)
    return states[:, columns] @ radix_multipliers(np.asarray(sizes)[columns])


def _stochastic_actions(data: Dataset, outcome: np.ndarray) -> np.ndarray:
    """Per action: did some ground ``(s, a)`` of the data lead to two different ``outcome`` values?"""
    pairs = np.unique(np.stack([data.state_ids, data.actions, outcome], axis=1), axis=0)
    sa, counts = np.unique(pairs[:, :2], axis=0, return_counts=True)
    out = np.zeros(data.model.n_actions, dtype=bool)
    out[np.unique(sa[counts > 1, 1])] = True
    return out


# ---------------------------------------------------------------------------
# Statistics: homogeneity tests on contingency tables
# ---------------------------------------------------------------------------


def _reduce_table(table: np.ndarray) -> np.ndarray | None:
    t = table[table.sum(axis=1) > 0][:, table.sum(axis=0) > 0]
    return t if t.shape[0] >= 2 and t.shape[1] >= 2 else None


def _g_statistic(tables: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """The G statistic (log-likelihood ratio) of tables with the given margins."""
    expected = np.outer(row, col) / row.sum()
    tables = np.asarray(tables, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(tables > 0, tables * np.log(tables / expected), 0.0)
    return 2.0 * terms.sum(axis=(-2, -1))


@dataclass
class _Test:
    """One homogeneity test: the sum of Pearson statistics over independent tables."""

    tables: list
    statistic: float = 0.0
    p_value: float = 1.0
    method: str = "none"
    resamples: int = 0
    adjusted: float = 1.0
    # chi-square approximation, to rank tests tied at the Monte Carlo floor
    asymptotic_p: float = 1.0

    @property
    def n(self) -> int:
        return int(sum(t.sum() for t in self.tables))

    def run(self, rng: np.random.Generator, n_resamples: int) -> _Test:
        from scipy.stats import chi2

        self.tables = [
            t for t in (_reduce_table(np.asarray(t)) for t in self.tables) if t is not None
        ]
        if not self.tables:
            self.statistic, self.p_value, self.method = 0.0, 1.0, "none"
            return self
        margins = [(t.sum(axis=1), t.sum(axis=0)) for t in self.tables]
        self.statistic = float(
            sum(_g_statistic(t, r, c) for t, (r, c) in zip(self.tables, margins))
        )
        min_expected = min(float(np.outer(r, c).min() / r.sum()) for r, c in margins)
        df = sum((t.shape[0] - 1) * (t.shape[1] - 1) for t in self.tables)
        self.asymptotic_p = float(chi2.sf(self.statistic, df))
        if min_expected >= 5.0:
            self.p_value, self.method = self.asymptotic_p, "chi2"
            return self
        self._monte_carlo(rng, n_resamples, margins)
        return self

    def _monte_carlo(self, rng, n_resamples: int, margins=None) -> None:
        from scipy.stats import random_table

        margins = margins or [(t.sum(axis=1), t.sum(axis=0)) for t in self.tables]
        null = np.zeros(n_resamples)
        for r, c in margins:
            dist = random_table(r, c)
            for start in range(0, n_resamples, _MC_CHUNK):
                size = min(_MC_CHUNK, n_resamples - start)
                null[start : start + size] += _g_statistic(
                    dist.rvs(size=size, random_state=rng), r, c
                )
        tol = 1e-9 * max(1.0, self.statistic)
        exceed = int(np.count_nonzero(null >= self.statistic - tol))
        self.p_value = (1 + exceed) / (n_resamples + 1)
        self.method, self.resamples = "monte-carlo", n_resamples


def _holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values.

    >>> _holm(np.array([0.01, 0.04, 0.03]))
    array([0.03, 0.06, 0.06])
    """
    p = np.asarray(p, dtype=np.float64)
    m = len(p)
    if m == 0:
        return p
    order = np.argsort(p, kind="stable")
    adj = np.maximum.accumulate((m - np.arange(m)) * p[order]).clip(max=1.0)
    out = np.empty(m)
    out[order] = adj
    return out


def _decide(tests: list[_Test], ctx: _Context) -> None:
    """Holm-adjust a family of tests; redraw Monte Carlo tests that could be rejected."""
    if not tests:
        return
    m = len(tests)
    needed = min(_MAX_RESAMPLES, max(ctx.n_resamples, math.ceil(20 * m / ctx.alpha)))
    for t in tests:
        if t.method == "monte-carlo" and t.p_value <= ctx.alpha and t.resamples < needed:
            t._monte_carlo(ctx.rng, needed)
    adj = _holm(np.array([t.p_value for t in tests]))
    for t, a in zip(tests, adj):
        t.adjusted = float(a)


# ---------------------------------------------------------------------------
# Empirical check of one abstraction
# ---------------------------------------------------------------------------


def _check_abstraction(ctx: _Context, mdp, gamma: float, declared: bool) -> AbstractionCheck:
    model = ctx.model
    ab: AbstractData = mdp.abstract
    vs = mdp.variables
    relevant = mdp.relevant_actions()
    rel_names = [model.actions[a] for a in relevant]
    structural = [StructuralViolation(*t) for t in model.dbn.violations(vs, rel_names)]
    empirical, stats = _empirical(ctx, ab, relevant)
    sol = mdp.solve(gamma)
    s, _, _, _ = ab.transition_counts()
    return AbstractionCheck(
        name=mdp.name,
        variables=tuple(vs),
        declared=declared,
        abstract_states=mdp.n_abstract,
        relevant_actions=rel_names,
        structural_violations=structural,
        empirical_violations=empirical,
        recoverable_states=sol.n_recoverable,
        unrecoverable_states=sol.n_unrecoverable,
        request_share=sol.n_unrecoverable / model.n_states,
        abstract_states_seen=int(len(np.unique(ab.states))),
        abstract_transitions=int(len(s)),
        solution=sol,
        **stats,
    )


def _empirical(ctx: _Context, ab: AbstractData, relevant: list[int]):
    model = ctx.model
    n = ab.n_abstract
    stochastic = _stochastic_actions(ctx.data, ab.next_states)
    rows = np.flatnonzero(np.isin(ab.actions, relevant))
    stats = {
        "groups_compared": 0,
        "groups_single_context": 0,
        "tests": 0,
        "tests_without_verdict": 0,
        "stochastic_actions": [model.actions[a] for a in relevant if stochastic[a]],
    }
    if len(rows) == 0:
        return [], stats
    g = ab.actions[rows] * n + ab.states[rows]
    order = np.argsort(g, kind="stable")
    rows, g = rows[order], g[order]
    groups, start, size = np.unique(g, return_index=True, return_counts=True)
    # distinct contexts and outcomes per (s_bar, a) group, vectorized
    ctx_of = np.searchsorted(groups, np.unique(np.stack([g, ab.contexts[rows]], 1), axis=0)[:, 0])
    out_of = np.searchsorted(
        groups, np.unique(np.stack([g, ab.next_states[rows]], 1), axis=0)[:, 0]
    )
    ctx_count = np.bincount(ctx_of, minlength=len(groups))
    out_count = np.bincount(out_of, minlength=len(groups))
    multi = ctx_count >= 2
    stats["groups_single_context"] = int(np.count_nonzero(~multi))
    stats["groups_compared"] = int(np.count_nonzero(multi))

    violations = []
    # deterministic actions: two contexts, two outcomes
    for i in np.flatnonzero(multi & ~stochastic[groups // n] & (out_count >= 2)):
        r = rows[start[i] : start[i] + size[i]]
        violations.append(_empirical_violation(ctx, ab, int(groups[i]), r))

    # stochastic actions: does s_bar' depend on an outside variable (or on all of them
    # jointly) given s_bar? One unit per action, forward selection names the variables.
    held = [model.variable_index(v) for v in ab.variables]
    rest = [int(c) for c in ab.index.rest]
    units = []
    for a in relevant:
        if stochastic[a]:
            ra = np.flatnonzero(ab.actions == a)
            units.append(_Unit(ra, ctx.data.states[ra], ab.next_states[ra], held, rest, joint=True))
    tests = [t for u in units for t in u.run_first(ctx)]
    stats["tests"] = len(tests)
    stats["tests_without_verdict"] = sum(u.no_verdict for u in units)
    _decide(tests, ctx)
    for u in units:
        for q, t, before in u.select(ctx, len(tests)):
            codes = u.S[:, q] if q is not None else _key(u.S, rest, model.sizes)
            tables, ids = _strata_tables(
                _key(u.S, before, model.sizes), codes, u.out, return_ids=True
            )
            # show the abstract state whose table speaks loudest
            loud = ids[int(np.argmax([_g_statistic(tb, tb.sum(1), tb.sum(0)) for tb in tables]))]
            in_s = np.flatnonzero(_key(u.S, before, model.sizes) == loud)
            group = int(ab.actions[u.rows[0]]) * n + int(ab.states[u.rows[in_s[0]]])
            violations.append(_empirical_violation(ctx, ab, group, u.rows[in_s], t, q, codes[in_s]))
    violations.sort(
        key=lambda v: (v.test != "conflict", -v.transitions, v.action, v.abstract_state)
    )
    return violations, stats


def _empirical_violation(
    ctx: _Context,
    ab: AbstractData,
    group: int,
    rows: np.ndarray,
    test: _Test | None = None,
    q: int | None = None,
    codes=None,
):
    """Evidence for one (s_bar, a) group; ``q`` is the variable a test found (None: all of the context)."""
    model = ctx.model
    n = ab.n_abstract
    cols = [model.variable_index(v) for v in ab.variables]
    decode = ab.index.abstract_space.decode
    s_bar, action = group % n, group // n
    nxt, ctxs = ab.next_states[rows], ab.contexts[rows]
    outs, inv, counts = np.unique(nxt, return_inverse=True, return_counts=True)
    by_freq = np.argsort(-counts, kind="stable")
    outcomes = []
    for k in by_freq:
        outcomes.append(
            {
                "next": ctx.fmt_values(cols, decode(outs[k])),
                "count": int(counts[k]),
                "contexts": int(len(np.unique(ctxs[inv == k]))),
            }
        )
    rest = [int(c) for c in ab.index.rest]
    if test is None:
        codes, varies_with = ctxs, None
    else:
        varies_with = (
            model.variable_names[q]
            if q is not None
            else "context (" + ", ".join(model.variable_names[c] for c in rest) + ")"
        )
    if q is not None:
        var = model.variables[q]
        label = lambda c: f"{var.name}={var.values[int(c)]}"  # noqa: E731
    else:
        decode_c = ab.index.context_space.decode
        label = lambda c: ctx.fmt_values(rest, decode_c(c))  # noqa: E731
    # the two values (contexts, or values of q) whose outcome shares differ most
    cu, ci = np.unique(codes, return_inverse=True)
    t = np.zeros((len(cu), len(outs)), dtype=np.int64)
    np.add.at(t, (ci, inv), 1)
    tot = t.sum(1)
    share = t / tot[:, None]
    weight = np.minimum(tot[:, None], tot[None, :])
    d = np.abs(share[:, None, :] - share[None, :, :]).sum(-1) * np.sqrt(weight)
    i1, i2 = np.unravel_index(np.argmax(d), d.shape)
    lines, examples = [], []
    for j in (i1, i2):
        parts = "; ".join(
            f"{ctx.fmt_values(cols, decode(outs[k]))} ({int(t[j, k])})"
            for k in np.argsort(-t[j], kind="stable")
            if t[j, k]
        )
        lines.append(f"{label(cu[j])}: {parts}")
    # example rows: the most frequent outcome of each of the two, preferring different outcomes
    k1 = int(np.argmax(t[i1]))
    k2 = int(np.argmax(np.where(np.arange(len(outs)) == k1, -1, t[i2])))
    if t[i2, k2] == 0:
        k2 = int(np.argmax(t[i2]))
    for j, k in ((i1, k1), (i2, k2)):
        examples.append(ctx.example(int(rows[np.flatnonzero((ci == j) & (inv == k))[0]])))
    return EmpiricalViolation(
        abstract_state=ctx.fmt_values(cols, decode(s_bar)),
        action=model.actions[int(action)],
        test="conflict" if test is None else test.method,
        transitions=int(len(rows)),
        contexts=int(len(np.unique(ctxs))),
        outcomes=outcomes,
        examples=examples,
        varies_with=varies_with,
        p_value=None if test is None else test.p_value,
        adjusted_p_value=None if test is None else test.adjusted,
        statistic=None if test is None else test.statistic,
        context_outcomes=lines,
    )


# ---------------------------------------------------------------------------
# The declared DBN against the data
# ---------------------------------------------------------------------------


def _dbn_check(ctx: _Context) -> tuple[list[DBNViolation], int, int]:
    model, data = ctx.model, ctx.data
    names = model.variable_names
    k = model.n_variables
    violations: list[DBNViolation] = []
    pairs = 0
    units = []  # stochastic (action, variable) pairs
    for a in range(model.n_actions):
        rows = np.flatnonzero(data.actions == a)
        if len(rows) == 0:
            continue
        S, S2 = data.states[rows], data.next_states[rows]
        for j in range(k):
            parents = [names.index(p) for p in model.dbn.parents(names[j], a)]
            others = [c for c in range(k) if c not in parents]
            if not others:
                continue
            pairs += 1
            out = S2[:, j]
            if len(np.unique(out)) < 2:
                continue
            # deterministic: one outcome per ground (s, a) in the data
            if not _conflicting_rows(data.state_ids[rows], out).any():
                violations += _deterministic_dbn(ctx, a, j, parents, others, rows, S, out)
            else:
                units.append((a, j, _Unit(rows, S, out, parents, others, joint=False)))
    tests = [t for _, _, u in units for t in u.run_first(ctx)]
    _decide(tests, ctx)
    for a, j, u in units:
        for q, t, before in u.select(ctx, len(tests)):
            selected = [c for c in before if c not in u.held]
            violations.append(_dbn_violation(ctx, a, j, u.held, selected, q, u.rows, u.S, u.out, t))
    order = {a: i for i, a in enumerate(model.actions)}
    violations.sort(key=lambda v: (order[v.action], names.index(v.variable), names.index(v.parent)))
    return violations, pairs, len(tests)


@dataclass(eq=False)
class _Unit:
    """Does ``out`` depend on a ``candidates`` column of ``S`` given the ``held`` columns?

    One action's rows and one outcome (a variable's next value, or ``s_bar'``).
    :meth:`run_first` tests every candidate (and, with ``joint``, all of them at
    once); after the family's Holm adjustment, :meth:`select` names the
    dependences by forward selection: the most significant candidate, then
    the others re-tested with it held fixed (Bonferroni with the family's size).
    """

    rows: np.ndarray
    S: np.ndarray
    out: np.ndarray
    held: list
    candidates: list
    joint: bool = False
    first: dict = field(default_factory=dict)
    no_verdict: int = 0

    def _test(self, ctx: _Context, held: list, codes: np.ndarray) -> _Test | None:
        tables = _strata_tables(_key(self.S, held, ctx.model.sizes), codes, self.out)
        if not tables:
            return None
        t = _Test(tables).run(ctx.rng, ctx.n_resamples)
        if t.n < ctx.min_count:
            self.no_verdict += 1
            return None
        return t

    def run_first(self, ctx: _Context) -> list[_Test]:
        cands = [(q, self.S[:, q]) for q in self.candidates]
        if self.joint and len(self.candidates) > 1:
            cands.append((None, _key(self.S, self.candidates, ctx.model.sizes)))
        for q, codes in cands:
            t = self._test(ctx, self.held, codes)
            if t is not None:
                self.first[q] = t
        return list(self.first.values())

    def select(self, ctx: _Context, m: int) -> list[tuple]:
        """``(column or None for jointly, test, columns held fixed)`` of each dependence found."""
        sig = {q: t for q, t in self.first.items() if q is not None and t.adjusted <= ctx.alpha}
        if not sig:
            t = self.first.get(None)
            return [(None, t, list(self.held))] if t is not None and t.adjusted <= ctx.alpha else []
        needed = min(_MAX_RESAMPLES, max(ctx.n_resamples, math.ceil(20 * max(m, 1) / ctx.alpha)))
        found, selected = [], []
        while sig:
            q = min(sig, key=lambda c: (sig[c].p_value, sig[c].asymptotic_p, c))
            found.append((q, sig[q], self.held + selected))
            selected.append(q)
            sig = {}
            for c in self.candidates:
                if c in selected:
                    continue
                t = self._test(ctx, self.held + selected, self.S[:, c])
                if t is None:
                    continue
                if t.method == "monte-carlo" and t.p_value <= ctx.alpha:
                    t._monte_carlo(ctx.rng, needed)
                t.adjusted = min(1.0, t.p_value * max(m, 1))
                if t.adjusted <= ctx.alpha:
                    sig[c] = t
        return found


def _strata_tables(
    strata: np.ndarray, rows: np.ndarray, cols: np.ndarray, return_ids: bool = False
):
    """One (row value x column value) table per stratum where both vary (and the strata ids)."""
    triples, counts = np.unique(np.stack([strata, rows, cols], 1), axis=0, return_counts=True)
    out, ids = [], []
    su, start = np.unique(triples[:, 0], return_index=True)
    bounds = list(start) + [len(triples)]
    for i in range(len(su)):
        tr, cn = triples[bounds[i] : bounds[i + 1]], counts[bounds[i] : bounds[i + 1]]
        if len(np.unique(tr[:, 1])) < 2 or len(np.unique(tr[:, 2])) < 2:
            continue
        _, ri = np.unique(tr[:, 1], return_inverse=True)
        _, ci = np.unique(tr[:, 2], return_inverse=True)
        t = np.zeros((ri.max() + 1, ci.max() + 1), dtype=np.int64)
        t[ri, ci] = cn
        out.append(t)
        ids.append(int(su[i]))
    return (out, np.array(ids, dtype=np.int64)) if return_ids else out


def _conflicting_rows(keys: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rows whose key shows two or more outcomes."""
    pairs = np.unique(np.stack([keys, out], 1), axis=0)
    ku, kc = np.unique(pairs[:, 0], return_counts=True)
    return np.isin(keys, ku[kc > 1])


def _deterministic_dbn(ctx, a, j, parents, others, rows, S, out) -> list[DBNViolation]:
    """Greedy attribution: add the non-parent that removes most conflicts, until none remain."""
    sizes = ctx.model.sizes
    selected: list[int] = []
    conflict = _conflicting_rows(_key(S, parents, sizes), out)
    found = []
    while conflict.any():
        best, best_n = None, int(conflict.sum())
        for q in others:
            if q in selected:
                continue
            n_q = int(_conflicting_rows(_key(S, parents + selected + [q], sizes), out).sum())
            if n_q < best_n:
                best, best_n = q, n_q
        if best is None:  # no single variable helps (e.g. an XOR): name every one that varies
            rest = [q for q in others if q not in selected and len(np.unique(S[conflict, q])) > 1]
            for q in rest:
                found.append(
                    _dbn_violation(
                        ctx, a, j, parents, selected, q, rows, S, out, None, jointly=rest
                    )
                )
            break
        found.append(_dbn_violation(ctx, a, j, parents, selected, best, rows, S, out, None))
        selected.append(best)
        conflict = _conflicting_rows(_key(S, parents + selected, sizes), out)
    return found


def _dbn_violation(
    ctx, a, j, parents, selected, q, rows, S, out, test: _Test | None, jointly=None
) -> DBNViolation:
    """Evidence: outcome of variable j per value of q, with parents (and earlier finds) held fixed."""
    model = ctx.model
    names = model.variable_names
    var, qname = model.variables[j], names[q]
    held = parents + selected
    keys = _key(S, held, model.sizes)
    # strata where q and the outcome both vary, largest first
    triples = np.unique(np.stack([keys, S[:, q], out], 1), axis=0)
    su, sc = np.unique(triples[:, 0], return_counts=True)
    cand = [
        s
        for s in su[sc > 1]
        if len(np.unique(triples[triples[:, 0] == s, 1])) > 1
        and len(np.unique(triples[triples[:, 0] == s, 2])) > 1
    ]
    cand.sort(key=lambda s: -int(np.count_nonzero(keys == s)))
    evidence = []
    if jointly:
        evidence.append(
            f"no single variable explains the conflicts; {var.name}' varies jointly with "
            f"{', '.join(names[c] for c in jointly)}"
        )
    if test is not None:
        evidence.append(
            f"{test.method} test of {var.name}' against {qname} given "
            f"{', '.join(names[c] for c in held) or 'nothing'}: statistic {test.statistic:.3g}, "
            f"p = {test.p_value:.3g} (Holm-adjusted {test.adjusted:.3g}, alpha {ctx.alpha})"
        )
    for s in cand[: ctx.max_examples]:
        in_s = np.flatnonzero(keys == s)
        given = ctx.fmt_values(held, S[in_s[0], held]) if held else "no declared parents"
        per_q = []
        for qv in np.unique(S[in_s, q]):
            sel = in_s[S[in_s, q] == qv]
            vals, cnt = np.unique(out[sel], return_counts=True)
            o = ", ".join(
                f"{var.name}'={var.values[int(v)]} ({int(c)})"
                for v, c in sorted(zip(vals, cnt), key=lambda x: -x[1])
            )
            per_q.append(f"{qname}={model.variables[q].values[int(qv)]}: {o}")
        evidence.append(
            f"under {model.actions[a]}, given {given}: "
            + "; ".join(per_q[:6])
            + ("; ..." if len(per_q) > 6 else "")
        )
        r1, r2 = _example_pair(S, out, in_s, q)
        evidence += ["  " + ctx.example_line(int(rows[r1])), "  " + ctx.example_line(int(rows[r2]))]
    return DBNViolation(
        action=model.actions[a],
        variable=var.name,
        parent=qname,
        declared_parents=tuple(names[c] for c in parents),
        test="conflict" if test is None else test.method,
        evidence=evidence,
        p_value=None if test is None else test.p_value,
        adjusted_p_value=None if test is None else test.adjusted,
    )


def _example_pair(S, out, in_s, q) -> tuple[int, int]:
    """Two rows of a stratum with different q and different outcome, alike elsewhere if possible."""
    others = [c for c in range(S.shape[1]) if c != q]
    rest = S[in_s][:, others]
    _, ri = np.unique(rest, axis=0, return_inverse=True)
    ri = ri.ravel()
    for g in np.unique(ri):
        m = in_s[ri == g]
        if len(np.unique(out[m])) > 1 and len(np.unique(S[m, q])) > 1:
            r1 = m[0]
            r2 = (
                next(r for r in m if out[r] != out[r1] and S[r, q] != S[r1, q])
                if any(out[r] != out[r1] and S[r, q] != S[r1, q] for r in m)
                else None
            )
            if r2 is not None:
                return int(r1), int(r2)
    r1 = in_s[0]
    cand = [r for r in in_s if out[r] != out[r1] and S[r, q] != S[r1, q]]
    if not cand:  # the first row's q matches every other outcome: pick any two that differ in both
        for r1 in in_s:
            cand = [r for r in in_s if out[r] != out[r1] and S[r, q] != S[r1, q]]
            if cand:
                break
    return int(r1), int(cand[0]) if cand else int(in_s[-1])


# ---------------------------------------------------------------------------
# Suggested abstractions
# ---------------------------------------------------------------------------


def _closed_candidates(model: FactoredModel, relevant_of) -> list[tuple[str, ...]]:
    """Every variable set closed under DBN parents for its own relevant actions.

    The closure of a set alternates ``parent_closure`` under the set's relevant
    actions until it stops growing (relevant actions only grow with the set).
    Every closed set is the closure of the union of its members' closures, so
    the closures of unions of single-variable closures are all of them.
    """
    order = {v: i for i, v in enumerate(model.variable_names)}
    cache: dict[frozenset, tuple] = {}

    def canon(vs) -> tuple[str, ...]:
        return tuple(sorted(vs, key=order.get))

    def close(vs: frozenset) -> tuple[str, ...]:
        start = vs
        if start in cache:
            return cache[start]
        while True:
            grown = frozenset(model.dbn.parent_closure(vs, relevant_of(canon(vs))))
            if grown == vs:
                break
            vs = grown
        cache[start] = canon(vs)
        return cache[start]

    atoms = sorted(
        {close(frozenset([v])) for v in model.variable_names},
        key=lambda t: (len(t), [order[v] for v in t]),
    )
    found: set[tuple[str, ...]] = set()
    for r in range(1, len(atoms) + 1):
        for combo in itertools.combinations(atoms, r):
            found.add(close(frozenset().union(*combo)))
            if len(found) >= _MAX_CANDIDATES:
                warnings.warn(
                    f"{model.source}: more than {_MAX_CANDIDATES} closed variable sets; the suggestions "
                    "list only the first ones found",
                    ConsistencyWarning,
                    stacklevel=4,
                )
                return sorted(found, key=lambda t: (len(t), [order[v] for v in t]))
    return sorted(found, key=lambda t: (len(t), [order[v] for v in t]))


# ---------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------


def _pct(x: float | None) -> str:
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
            for v in c.empirical_violations[: max(1, 2 * r.settings.get("max_examples", 3))]:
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
                    add(
                        f"    - `row {e['row']}: {e['state']} --{e['action']}--> {e['next_state']}`"
                    )
            hidden = len(c.empirical_violations) - max(1, 2 * r.settings.get("max_examples", 3))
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


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------


def run_check_command(args) -> int:
    """``factored-reco check``: write the report; returns the exit code.

    0, or 1 with ``--strict`` when a requested abstraction is not
    model-consistent. Bad input raises :class:`FactoredRecoError` (exit 2).
    """
    from factored_reco.cli import _load, _write_or_print

    model, data = _load(args.model, args.data)
    specs = None
    if getattr(args, "abstraction", None):
        specs = []
        for spec in args.abstraction:
            if spec not in model.abstractions and "," in spec:
                spec = [s.strip() for s in spec.split(",") if s.strip()]
            specs.append(spec)
    plot_dir = getattr(args, "plot", None)
    context = None
    if getattr(args, "context", None):
        if not plot_dir:
            raise ConfigError(
                "--context chooses the assignment drawn by --plot; give --plot DIR too"
            )
    if plot_dir:
        from factored_reco.plots import parse_context, require_grid

        require_grid(model)
        context = parse_context(model, args.context) if getattr(args, "context", None) else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConsistencyWarning)
        report = check_consistency(
            model, data, specs, suggest=bool(getattr(args, "suggest", False))
        )
    fmt = getattr(args, "format", "md") or "md"
    _write_or_print(
        report.to_json() if fmt == "json" else report.to_markdown(), getattr(args, "output", None)
    )
    if plot_dir:
        from factored_reco.plots import write_figures

        for p in write_figures(report, plot_dir, context):
            print(f"wrote {p}", file=sys.stderr)
    for w in caught:
        if issubclass(w.category, ConsistencyWarning):
            print(f"factored-reco check: warning: {w.message}", file=sys.stderr)
    if getattr(args, "strict", False) and report.inconsistent:
        return 1
    return 0
