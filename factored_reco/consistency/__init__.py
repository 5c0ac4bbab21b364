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
- **context changes**: the recovery MDP keeps the variables outside the
  abstraction at their values (Definition 1), so a transition of the data
  under a relevant action in which one of them changes contradicts it too
  (transitions that end the episode are not counted: nothing follows them).
  The DBN cannot express "keeps its value", so this is a data check; the DBN
  only gives a hint (``structural_context_warnings``): a dropped variable
  whose parents under a relevant action include a kept one;
- the **DBN against the data**: a next-slice variable whose value, given its
  declared parents and the action, changes with another variable means the
  model file is wrong; the same for the reward, the episode end and the
  failure end (``[dbn] reward``, ``terminal``, ``failure`` and their
  per-action ``[dbn.ends.ACTION]`` overrides) when the data has rewards and
  ``terminated`` (the failure node's value: the failure steps of
  :func:`~factored_reco.data.failures.failure_steps`);
- **failure** consistency: the failure node's declared parents are kept
  under every relevant action, and the failure outcome of no ``(s_bar, a)``
  changes with the dropped variables (a conflict under a deterministic
  action, a homogeneity test under a stochastic one, a Holm family of its
  own);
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
violation. An action stochastic anywhere in the data (some ``(s, a)`` led to
two different next states, rewards or ends) gets the test for every node and
abstraction, never the "outcomes differ" rule, even where one node looks
deterministic on few transitions. For a stochastic action, the outcome is tested against each
variable outside the abstraction (and against all of them jointly), stratified
by the abstract state: the G statistic (log-likelihood ratio) summed over the
strata, with the chi-square p-value when every expected count is at least 5
and otherwise a Monte Carlo conditional test (tables with the observed margins
drawn by ``scipy.stats.random_table``, exact for any counts) over the sparse
tables, the dense tables' G taken as chi-square distributed (Cochran's rule per
table; docs/consistency-report.md, "Stochastic domains"). The Monte Carlo test
is sequential (Besag & Clifford 1991): each test draws from its own random
stream (the seed and the test's tables) and stops once enough draws are as
extreme as the data that it could not be significant. A test with fewer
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


Layout
------
The report flows from the inputs to its renderings:

- ``_report``: :func:`check_consistency` and :func:`check_abstractions`
  validate the inputs, build and solve each abstraction's recovery MDP
  (:class:`~factored_reco.recovery.mdp.RecoveryMDP`), run the checks and
  assemble the :class:`ConsistencyReport`;
- ``_suggestions``: the closed variable sets that recover a state, checked
  and ranked (the report's suggestions);
- ``_empirical``: the data-side checks (an abstraction's transitions, the
  dropped variables that change, the DBN against the data);
- ``_statistics``: their statistics (homogeneity tests on contingency tables,
  Holm's correction, forward selection);
- ``_episode_ends``: the failure consistency of an abstraction (conflicts
  and homogeneity tests of the failure outcome across contexts);
- ``_structural``: the data-free report (:func:`check_model`, :class:`ModelReport`)
  and the closed variable sets of the DBN
  (:meth:`DBN.closed_abstractions <factored_reco.model.dbn.DBN.closed_abstractions>`);
- ``_results``: the records every part returns (violations,
  :class:`AbstractionCheck`, :class:`Suggestion`) and
  :class:`ConsistencyWarning`;
- ``_warnings``: the one warning per unsafe or inconsistent abstraction;
- ``_markdown``: :meth:`ConsistencyReport.to_markdown`;
- :mod:`factored_reco.consistency.plots`: the grid figures (the paper's
  Figures 2 and 3).

References
----------
Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from Expert
Demonstrations." ICAPS 2021 (Definitions 4 and 5).
"""

from factored_reco.consistency._empirical import failing_ends, possible_failures
from factored_reco.consistency._report import (
    ABSTRACTION_KEYS,
    REPORT_KEYS,
    ConsistencyReport,
    check_abstractions,
    check_consistency,
)
from factored_reco.consistency._results import (
    AbstractionCheck,
    ConsistencyWarning,
    ContextViolation,
    DBNViolation,
    EmpiricalViolation,
    StructuralContextWarning,
    StructuralViolation,
    Suggestion,
    TerminalViolation,
)
from factored_reco.consistency._structural import ModelReport, check_model

__all__ = [
    "check_consistency",
    "check_abstractions",
    "check_model",
    "ConsistencyReport",
    "ModelReport",
    "AbstractionCheck",
    "StructuralViolation",
    "EmpiricalViolation",
    "ContextViolation",
    "StructuralContextWarning",
    "DBNViolation",
    "TerminalViolation",
    "Suggestion",
    "ConsistencyWarning",
    "failing_ends",
    "possible_failures",
    "REPORT_KEYS",
    "ABSTRACTION_KEYS",
]
