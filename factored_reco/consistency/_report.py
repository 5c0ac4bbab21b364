"""The consistency report of a tabular model: its entry points, its verdicts and its suggestions.

:func:`check_consistency` validates the model, the expert data and the
settings, builds and solves the recovery MDP of every abstraction asked for,
runs the data-side checks of :mod:`factored_reco.consistency._empirical` and
:mod:`factored_reco.consistency._episode_ends` on each, ranks the suggested
abstractions (the variable sets closed under the DBN's parents for their own
relevant actions) and returns a :class:`ConsistencyReport`, with a
:class:`ConsistencyWarning` per finding. :func:`check_abstractions` gives the
per-abstraction verdicts alone. The method is described in the docstring of
:mod:`factored_reco.consistency`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factored_reco._unique import unique
from factored_reco._validation import DISCOUNT, FIELDS, Bound, as_rng
from factored_reco.consistency import _statistics as _stats
from factored_reco.consistency._empirical import (
    _Context,
    _context_changes,
    _dbn_check,
    _empirical,
    _stochastic_actions,
)
from factored_reco.consistency._episode_ends import _end_empirical
from factored_reco.consistency._markdown import _markdown
from factored_reco.consistency._results import (
    AbstractionCheck,
    StructuralContextWarning,
    StructuralViolation,
    TerminalViolation,
    _ChecksByName,
)
from factored_reco.consistency._structural import _variable_sets, dbn_table
from factored_reco.consistency._suggestions import rank_suggestions
from factored_reco.consistency._warnings import _warn
from factored_reco.data.abstract import AbstractData
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_definition
from factored_reco.exceptions import DatasetError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model

__all__ = [
    "check_consistency",
    "check_abstractions",
    "ConsistencyReport",
    "REPORT_KEYS",
    "ABSTRACTION_KEYS",
]

#: Keys every report's :meth:`ConsistencyReport.to_dict` has (docs/consistency-report.md, "JSON").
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
    "context_violations",
    "structural_context_warnings",
    "recoverable_states",
    "unrecoverable_states",
    "terminal_consistent",
    "terminal_violations",
    "safe",
)

#: Cochran's rule per table: in a test with sparse tables, the dense ones (every expected
#: count >= 5) by their chi-square distribution, the sparse ones by Monte Carlo
#: (docs/consistency-report.md, "Stochastic domains"); False: Monte Carlo over every table of such
#: a test (the rule before, which the tests compare with).
_SPLIT_DENSE = True


# ---------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------


@dataclass(eq=False)
class ConsistencyReport(_ChecksByName):
    """The result of :func:`check_consistency`.

    Index it by abstraction name (``report["xy"]``); :meth:`to_dict` gives the
    JSON shape of docs/consistency-report.md, :meth:`to_markdown` a report for people.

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
    #: Every transition the data-driven checks used: the expert data's, and the exploration data's.
    dynamics: Dataset | None = None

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
    def safe_request_share(self) -> float:
        """Share of uniform states that no safe requested abstraction recovers (Safe Dynamic RECO).

        With no safe abstraction this is Imitation's share (the full-state fallback
        recovers nothing).
        """
        covered = np.zeros(self.n_states, dtype=bool)
        covered[self.data.visited_ids] = True
        for sol in (c.solution for c in self.checks.values() if c.declared and c.safe):
            covered |= sol.by_ground_id("distance") > 0
        return (self.n_states - int(covered.sum())) / self.n_states

    @property
    def inconsistent(self) -> list[str]:
        """Names of the requested abstractions that are not model-consistent."""
        return [c.name for c in self.checks.values() if c.declared and not c.consistent]

    @property
    def safe(self) -> list[str]:
        """Names of the requested abstractions that are safe (what ``reco_safe`` recovers with)."""
        return [c.name for c in self.checks.values() if c.declared and c.safe]

    @property
    def unsafe(self) -> list[str]:
        """Names of the requested abstractions that are not safe."""
        return [c.name for c in self.checks.values() if c.declared and not c.safe]

    def failures_summary(self) -> dict:
        """What counts as a failure here, where the flags come from, and how many steps fail.

        ``definition`` (in words), ``source`` (``"column"``: the data's
        ``failed`` column, ``"rule"``: the model's ``[failure]``, ``"default"``),
        ``failure_steps`` and ``episodes_with_failure`` (over every transition
        the checks used).
        """
        from factored_reco.data.failures import episode_failures, failure_source, failure_steps

        dyn = self.dynamics if self.dynamics is not None else self.data
        flags = failure_steps(dyn)
        return {
            "definition": self.settings.get("failure", ""),
            "source": failure_source(dyn),
            "failure_steps": int(np.count_nonzero(flags)),
            "episodes_with_failure": int(np.count_nonzero(episode_failures(flags, dyn.episode)))
            if len(dyn)
            else 0,
        }

    # ------------------------------------------------------------ serialize
    def to_dict(self) -> dict:
        """The report as plain JSON types (keys: docs/consistency-report.md, "JSON")."""
        dyn = self.dynamic_request_share
        return {
            "model": self.model.name,
            "model_source": self.model.source,
            "data_source": self.data.source,
            "transitions": len(self.data),
            "episodes": self.data.n_episodes,
            "dynamics_transitions": len(self.dynamics)
            if self.dynamics is not None
            else len(self.data),
            "dynamics_source": (self.dynamics or self.data).source,
            "states_in_data": self.data.n_visited,
            "ground_states": self.n_states,
            "stochastic_actions": list(self.stochastic_actions),
            "failures": self.failures_summary(),
            "coverage": {
                "imitation_request_share_uniform": self.imitation_request_share,
                "dynamic_request_share_uniform": dyn,
                "safe_request_share_uniform": self.safe_request_share,
            },
            "safe_abstractions": self.safe,
            "abstractions": {name: c.to_dict() for name, c in self.checks.items()},
            "suggested_abstractions": [list(s.variables) for s in self.suggestions],
            "suggestions": [s.to_dict() for s in self.suggestions],
            "not_suggested": [list(v) for v in self.not_suggested],
            "dbn_violations": [v.to_dict() for v in self.dbn_violations],
            "dbn": dbn_table(self.model),
            "dbn_pairs_checked": self.dbn_pairs_checked,
            "dbn_tests": self.dbn_tests,
            "settings": dict(self.settings),
        }

    def to_markdown(self) -> str:
        """A report a person reads: the summary table first, then the evidence."""
        return _markdown(self)

    def __repr__(self) -> str:
        return (
            f"ConsistencyReport(model={self.model.name!r}, transitions={len(self.data)}, "
            f"abstractions={list(self.checks)}, inconsistent={self.inconsistent}, safe={self.safe}, "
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
    explore=None,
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
    explore : Dataset, path or a list of them, optional
        More transitions of the same environment (e.g. ``collect --epsilon``).
        They inform every data-driven test (empirical, context, episode-end
        and DBN checks) with the expert data's, and so do the expert data's
        own ``explored`` steps; only the expert's steps
        (:meth:`Dataset.expert_steps`) define ``S_D``, the recovery MDPs and
        the relevant actions.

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
    >>> from factored_reco.data.collection import collect
    >>> report = check_consistency("taxi", collect("taxi", 20, seed=0), warn=False)
    >>> [(c.name, c.consistent) for c in report]
    [('y', True), ('xy', True), ('xyp', True)]
    >>> report["xy"].relevant_actions
    ['south', 'north', 'east', 'west']
    """
    from factored_reco.recovery.mdp import RecoveryMDP, always_ending, relevant_actions_of

    model, data, ctx, settings = _setup(
        model,
        data,
        alpha,
        min_count,
        n_resamples,
        seed,
        gamma,
        max_examples,
        "check_consistency",
        explore,
    )
    dynamics = ctx.data
    variable_sets = _variable_sets(model, abstractions)

    mdps: dict[tuple, object] = {}

    def mdp_of(vs: tuple[str, ...]):
        if vs not in mdps:
            mdps[vs] = RecoveryMDP.build(model, data, list(vs))
        return mdps[vs]

    relevant: dict[tuple, list[int]] = {}
    expert = data.expert_steps()

    def relevant_of(vs: tuple[str, ...]) -> list[int]:
        """A candidate's relevant actions, without building its MDP (most are never checked)."""
        if vs not in relevant:
            relevant[vs] = (
                mdps[vs].relevant_actions()
                if vs in mdps
                else relevant_actions_of(expert.abstract(list(vs)), always_ending(model))
            )
        return relevant[vs]

    checks: dict[str, AbstractionCheck] = {}
    for vs in variable_sets:
        chk = _check_abstraction(ctx, mdp_of(vs), gamma, declared=True)
        checks[chk.name] = chk

    suggestions, not_suggested, extra = rank_suggestions(
        model,
        checks,
        relevant_of,
        lambda vs: _check_abstraction(ctx, mdp_of(vs), gamma, declared=False),
    )
    if suggest:
        checks.update(extra)
    dbn_violations, pairs_checked, dbn_tests = _dbn_check(ctx) if model.dbn else ([], 0, 0)
    moves = _stochastic_actions(dynamics, dynamics.next_state_ids)
    stochastic = [model.actions[a] for a in np.flatnonzero(moves)]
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
        dynamics=dynamics,
    )
    if warn:
        _warn(report)
    return report


def _as_data(model: FactoredModel, data) -> Dataset:
    if isinstance(data, (str, Path)):
        data = Dataset.load(data, model)
    if not isinstance(data, Dataset):
        raise DatasetError(f"data must be a Dataset or a data set path; got {type(data).__name__}")
    require_same_model(
        data.model, model, where=data.source, fix="load it with Dataset.load(path, model)"
    )
    return data


def _setup(
    model,
    data,
    alpha,
    min_count,
    n_resamples,
    seed,
    gamma,
    max_examples,
    caller: str,
    explore=None,
):
    """Validate the inputs of a check; returns ``(model, expert data, context, settings)``.

    The context's data (every data-driven test) holds the expert data with its
    explored steps and the exploration data; the expert data returned holds
    the expert's steps only (``S_D``).
    """

    model = load_model(model)
    model.require_discrete(caller)
    data = _as_data(model, data)
    if len(data) == 0:
        raise DatasetError(f"{data.source}: the data set has no transitions; nothing to check")
    if isinstance(explore, (Dataset, str, Path)):
        explore = [explore]
    extra = [_as_data(model, e) for e in (explore or [])]
    dynamics = data
    if extra:
        dynamics = Dataset.concatenate([data, *extra])
        dynamics.source = " + ".join(d.source for d in [data, *extra])
    data = data.expert_steps()
    if len(data) == 0:
        raise DatasetError(
            f"{dynamics.source}: every step of the data is marked explored; S_D needs the "
            "expert's own steps (give them with --data and the exploration with --explore)"
        )
    alpha = FIELDS["alpha"].check("alpha", alpha)
    min_count = FIELDS["min_count"].check("min_count", min_count)
    n_resamples = Bound("int", 99, 10**7).check("n_resamples", n_resamples)
    max_examples = Bound("int", 1, 10**6).check("max_examples", max_examples)
    gamma = DISCOUNT.check("gamma", gamma)
    rng = as_rng(seed)
    settings = {
        "alpha": float(alpha),
        "min_count": int(min_count),
        "n_resamples": int(n_resamples),
        "seed": seed if isinstance(seed, (int, type(None))) else "Generator",
        "gamma": float(gamma),
        "correction": "holm",
        "max_examples": int(max_examples),
        "failure": failure_definition(model, dynamics),
        "statistic": "G (log-likelihood ratio); chi-square p-value if every expected count >= 5, "
        + (
            "else a sequential Monte Carlo conditional test (Besag & Clifford; one random stream per test)"
            if _stats.SEQUENTIAL
            else "else a Monte Carlo conditional test"
        ),
    }
    ctx = _Context(
        model, dynamics, rng, float(alpha), int(min_count), int(n_resamples), int(max_examples)
    )
    ctx.split = _SPLIT_DENSE
    return model, data, ctx, settings


def check_abstractions(
    model: FactoredModel | str,
    data: Dataset | str,
    abstractions=None,
    *,
    alpha: float = 0.01,
    min_count: int = 10,
    n_resamples: int = 1999,
    seed: int | np.random.Generator | None = 0,
    gamma: float = 0.95,
    method: str = "auto",
    max_examples: int = 3,
    solutions=None,
) -> dict[str, AbstractionCheck]:
    """The per-abstraction verdicts of :func:`check_consistency`, and nothing else.

    What :class:`~factored_reco.agents.reco.RecoAgent` uses with
    ``abstractions="safe"``: no DBN check, no suggestions, no warnings. Each
    check carries its solved recovery MDP (``check.solution``), solved with
    ``gamma`` and ``method`` (see :meth:`RecoveryMDP.solve`), so an agent
    reuses it. The arguments are those of :func:`check_consistency`, and:

    solutions : mapping of tuple of str to RecoverySolution, optional
        Recovery solutions already solved on ``data`` (with ``gamma``), by
        the abstraction's variables (model order); they are used instead of
        solving again (what :meth:`RecoAgent.update` passes).

    Returns
    -------
    dict of str to AbstractionCheck
        By abstraction name, in the order given.

    Examples
    --------
    >>> from factored_reco.data.collection import collect
    >>> checks = check_abstractions("taxi", collect("taxi", 20, seed=0))
    >>> [(name, c.safe) for name, c in checks.items()]
    [('y', True), ('xy', True), ('xyp', True)]
    """
    from factored_reco.recovery.mdp import RecoveryMDP

    model, data, ctx, _ = _setup(
        model, data, alpha, min_count, n_resamples, seed, gamma, max_examples, "check_abstractions"
    )
    out: dict[str, AbstractionCheck] = {}
    given = dict(solutions or {})
    for vs in _variable_sets(model, abstractions):
        sol = given.get(tuple(vs))
        mdp = sol.mdp if sol is not None else RecoveryMDP.build(model, data, list(vs))
        chk = _check_abstraction(ctx, mdp, gamma, declared=True, method=method, solution=sol)
        out[chk.name] = chk
    return out


# ---------------------------------------------------------------------------
# Empirical check of one abstraction
# ---------------------------------------------------------------------------


def _check_abstraction(
    ctx: _Context, mdp, gamma: float, declared: bool, method: str = "auto", solution=None
) -> AbstractionCheck:
    model = ctx.model
    ab: AbstractData = mdp.abstract
    vs = mdp.variables
    relevant = mdp.relevant_actions()
    # the tests see every transition (exploration too); the recovery MDP the expert's only
    seen = ab if len(ctx.data) == len(ab.states) else ctx.data.abstract(list(vs))
    rel_names = [model.actions[a] for a in relevant]
    dbn = model.dbn
    structural, ends, context_warnings = _declared_findings(model, tuple(vs), tuple(rel_names))
    empirical, stats = _empirical(ctx, seen, relevant)
    context, checked, skipped = _context_changes(ctx, seen, relevant)
    if solution is not None or mdp.deterministic or method == "bfs":
        # given, or a reverse BFS (cheap): solved now
        sol = solution if solution is not None else mdp.solve(gamma, method=method)
        distance = sol.distance
    else:
        # the recoverable counts need only the exact reachability (the solution's
        # distances); value iteration runs when the policy is first needed
        from factored_reco.recovery.solve import _support_reach

        distance = _support_reach(mdp.transitions, mdp.goal)
        sol = _Deferred(mdp, gamma, method)
    found, end_stats = _end_empirical(ctx, seen, relevant)
    s, _, _, _ = ab.transition_counts()
    return AbstractionCheck(
        name=mdp.name,
        variables=tuple(vs),
        declared=declared,
        abstract_states=mdp.n_abstract,
        relevant_actions=rel_names,
        structural_violations=structural,
        empirical_violations=empirical,
        context_violations=context,
        structural_context_warnings=context_warnings,
        context_transitions_checked=checked,
        terminal_transitions_skipped=skipped,
        recoverable_states=int(np.count_nonzero(distance > 0)),
        unrecoverable_states=int(np.count_nonzero(distance < 0)),
        request_share=int(np.count_nonzero(distance < 0)) / model.n_states,
        abstract_states_seen=int(len(unique(ab.states))),
        abstract_transitions=int(len(s)),
        terminal_violations=ends + found,
        solution=sol,
        dbn_declared=dbn is not None,
        **stats,
        **end_stats,
    )


#: What the declared DBN says of an abstraction and its relevant actions, per model (the
#: experiments check the same abstractions on thousands of data sets).
_DECLARED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _declared_findings(model: FactoredModel, variables: tuple, actions: tuple) -> tuple:
    """``(structural violations, failure-node violations, structural context warnings)``.

    The findings of the declared DBN alone (no data) for the abstraction
    ``variables`` under the relevant ``actions`` (names), each a new list of
    frozen records; computed once per model and arguments.
    """
    cache = _DECLARED.setdefault(model, {})
    key = (variables, actions)
    found = cache.get(key)
    if found is None:
        dbn = model.dbn
        if dbn is None:
            found = ((), (), ())
        else:
            found = (
                tuple(StructuralViolation(*t) for t in dbn.violations(variables, actions)),
                tuple(
                    TerminalViolation(a, outside)
                    for a, outside in dbn.end_violations(variables, actions, node="failure")
                ),
                tuple(_structural_context_warnings(model, variables, list(actions))),
            )
        cache[key] = found
    return [list(f) for f in found]


class _Deferred:
    """``mdp.solve(gamma, method=method)`` on the first call, the same solution after."""

    def __init__(self, mdp, gamma: float, method: str):
        self.mdp, self.gamma, self.method, self.solution = mdp, gamma, method, None

    def __call__(self):
        if self.solution is None:
            self.solution = self.mdp.solve(self.gamma, method=self.method)
        return self.solution


def _structural_context_warnings(model: FactoredModel, variables, actions) -> list:
    """Dropped variables whose parents under a relevant action include a kept variable.

    >>> m = load_model("taxi_rainy")
    >>> _structural_context_warnings(m, ("y",), ["east"])
    [StructuralContextWarning(action='east', variable='x', parent='y')]
    """
    keep = set(variables)
    if model.dbn is None:
        return []
    return [
        StructuralContextWarning(a, v, p)
        for a in actions
        for v in model.variable_names
        if v not in keep
        for p in model.dbn.parents(v, a)
        if p in keep
    ]
