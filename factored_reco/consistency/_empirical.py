"""The data-side checks of the consistency report: an abstraction's transitions, and the DBN.

- :class:`_Context`: the model, data, settings and random generator of one check;
- the empirical check of one abstraction (:func:`_empirical`): conflicts under
  deterministic actions, homogeneity tests with forward selection
  (:class:`~factored_reco.consistency._statistics._Unit`) under stochastic ones;
- dropped variables that change under a relevant action (:func:`_context_changes`);
- the declared DBN against the data (:func:`_dbn_check`), and the ends of the
  data that are (possible) failures (:func:`failing_ends`, :func:`possible_failures`).

Each finding comes back as an :class:`EmpiricalViolation`,
:class:`ContextViolation` or :class:`DBNViolation` with readable evidence;
the statistics are those of :mod:`factored_reco.consistency._statistics`, and the
method is described in the docstring of :mod:`factored_reco.consistency`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factored_reco._unique import runs, stable_argsort, unique
from factored_reco.consistency._results import (
    ContextViolation,
    DBNViolation,
    EmpiricalViolation,
    _example_text,
)
from factored_reco.consistency._statistics import (
    _conflicting_rows,
    _decide,
    _g_statistic,
    _multi_outcome_groups,
    _pair_codes,
    _strata_tables,
    _Test,
    _Unit,
    p_text,
)
from factored_reco.data.abstract import AbstractData
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_source, failure_steps
from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.failure import default_failures
from factored_reco.model.space import column_ids


@dataclass
class _Context:
    model: FactoredModel
    data: Dataset
    rng: np.random.Generator
    alpha: float
    min_count: int
    n_resamples: int
    max_examples: int
    #: Per action: stochastic in the data (:func:`_stochastic_actions` over the whole outcome).
    stochastic: np.ndarray = field(default=None)
    #: Chi-square p-values below this are taken without a Monte Carlo test (0: never).
    decisive: float = 0.0
    #: Monte Carlo only over the sparse tables of a test (chi-square for the others).
    split: bool = False

    #: Per transition: ends in a (possible) failure (:func:`possible_failures`).
    failures: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.stochastic is None:
            self.stochastic = _stochastic_actions(self.data, _outcome_ids(self.data))
        if self.failures is None:
            self.failures = possible_failures(self.model, self.data)

    def end_example(self, row: int) -> dict:
        """:meth:`example` with the row's reward and end flag."""
        e = self.example(row)
        d = self.data
        e["reward"] = None if d.rewards is None else float(d.rewards[row])
        e["terminated"] = None if d.terminated is None else bool(d.terminated[row])
        return e

    def example(self, row: int) -> dict:
        d, m = self.data, self.model
        return {
            "row": int(row),
            "state": m.format_state(d.states[row]),
            "action": m.actions[int(d.actions[row])],
            "next_state": m.format_state(d.next_states[row]),
        }

    def example_line(self, row: int) -> str:
        return _example_text(self.example(row))

    def fmt_values(self, columns, values) -> str:
        """``name=label`` pairs of some variables (columns of the state vector)."""
        parts = []
        for c, v in zip(columns, np.asarray(values).tolist()):
            var = self.model.variables[int(c)]
            parts.append(f"{var.name}={var.values[int(v)]}")
        return ", ".join(parts)


def _outcome_ids(data: Dataset) -> np.ndarray:
    """One code per distinct ``(s', reward, terminated)`` of the data: a transition's whole outcome."""
    if len(data) == 0:
        return np.zeros(0, dtype=np.int64)
    cols = [data.next_state_ids.astype(np.int64)]
    if data.rewards is not None:
        cols.append(unique(data.rewards, return_inverse=True)[1].ravel().astype(np.int64))
    if data.terminated is not None:
        cols.append(data.terminated.astype(np.int64))
    codes = cols[0]
    for c in cols[1:]:  # lexicographic codes of the rows, without np.unique(axis=0)
        codes = _pair_codes(unique(codes, return_inverse=True)[1].ravel(), c)[0]
    return unique(codes, return_inverse=True)[1].ravel().astype(np.int64)


def _stochastic_actions(data: Dataset, outcome: np.ndarray) -> np.ndarray:
    """Per action: did some ground ``(s, a)`` of the data lead to two different ``outcome`` values?"""
    A = data.model.n_actions
    out = np.zeros(A, dtype=bool)
    if len(data) == 0:
        return out
    sa = _multi_outcome_groups(data.state_ids.astype(np.int64) * A + data.actions, outcome)
    out[unique(sa % A)] = True
    return out


def _action_mask(n_actions: int, actions) -> np.ndarray:
    """Bool ``(n_actions,)``: which actions are in ``actions`` (``mask[a]`` of an array: its ``isin``)."""
    mask = np.zeros(n_actions, dtype=bool)
    mask[np.asarray(actions, dtype=np.int64)] = True
    return mask


def _empirical(ctx: _Context, ab: AbstractData, relevant: list[int]):
    model = ctx.model
    n = ab.n_abstract
    # an action stochastic anywhere in the data (its whole outcome) gets the test, not
    # the "outcomes differ" rule, even where its s_bar' looks deterministic. (Two s_bar'
    # after one ground (s, a) are two s', so ctx.stochastic already holds every action
    # whose abstract outcome varies: ``ab`` abstracts ctx.data's own rows.)
    stochastic = ctx.stochastic
    # a failure leads to the recovery MDP's sink whatever s_bar' it showed: the failure
    # check (consistency._episode_ends) compares failures, this one the other outcomes
    rows = np.flatnonzero(_action_mask(ab.n_actions, relevant)[ab.actions] & ~ctx.failures)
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
    order = stable_argsort(g)
    rows, g = rows[order], g[order]
    groups, start, size = runs(g)
    # distinct contexts and outcomes per (s_bar, a) group, vectorized
    gi = np.repeat(np.arange(len(groups)), size)  # g is sorted: its group index
    ctx_codes, ctx_radix = _pair_codes(gi, ab.contexts[rows])
    out_codes, out_radix = _pair_codes(gi, ab.next_states[rows])
    ctx_count = np.bincount(unique(ctx_codes) // ctx_radix, minlength=len(groups))
    out_count = np.bincount(unique(out_codes) // out_radix, minlength=len(groups))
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
            codes = u.S[:, q] if q is not None else column_ids(u.S, rest, model.sizes)
            strata = column_ids(u.S, before, model.sizes)
            tables, ids = _strata_tables(strata, codes, u.out, return_ids=True)
            # show the abstract state whose table speaks loudest
            loud = ids[int(np.argmax([_g_statistic(tb, tb.sum(1), tb.sum(0)) for tb in tables]))]
            in_s = np.flatnonzero(strata == loud)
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
    outs, inv, counts = unique(nxt, return_inverse=True, return_counts=True)
    by_freq = np.argsort(-counts, kind="stable")
    outcomes = []
    for k in by_freq:
        outcomes.append(
            {
                "next": ctx.fmt_values(cols, decode(outs[k])),
                "count": int(counts[k]),
                "contexts": int(len(unique(ctxs[inv == k]))),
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
    cu, ci = unique(codes, return_inverse=True)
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
        contexts=int(len(unique(ctxs))),
        outcomes=outcomes,
        examples=examples,
        varies_with=varies_with,
        p_value=None if test is None else test.p_value,
        adjusted_p_value=None if test is None else test.adjusted,
        statistic=None if test is None else test.statistic,
        context_outcomes=lines,
        p_value_is_bound=test is not None and test.p_is_bound,
    )


def _context_changes(
    ctx: _Context, ab: AbstractData, relevant: list[int]
) -> tuple[list[ContextViolation], int, int]:
    """Dropped variables that change under a relevant action, per (action, variable).

    The recovery MDP copies the abstract transition onto every context, so it
    assumes that under a relevant action the variables outside the abstraction
    keep their values; every transition with ``s[v] != s'[v]`` for such a ``v``
    contradicts it. Transitions that end the episode (``terminated``) or are
    failures (absorbing in the recovery MDP: a cliff's teleport) are left
    out: nothing follows them, and no recovery continues from ``s'``.

    Returns the violations (most transitions first), the transitions checked
    and the terminal (or failure) transitions skipped.
    """
    model, data = ctx.model, ctx.data
    taken = _action_mask(model.n_actions, relevant)[data.actions]
    ends = ctx.failures & taken
    if data.terminated is not None:
        ends |= data.terminated & taken
    skipped = int(np.count_nonzero(ends))
    rows = np.flatnonzero(taken & ~ends)
    rest = [int(c) for c in ab.index.rest]
    if not rest or len(rows) == 0:
        return [], int(len(rows)), skipped
    acts = data.actions[rows]
    before, after = data.states[rows][:, rest], data.next_states[rows][:, rest]
    changed = before != after  # (rows, dropped variables)
    totals = np.bincount(acts, minlength=model.n_actions)
    R = len(rest)
    counts = np.bincount(
        (acts[:, None] * R + np.arange(R))[changed], minlength=model.n_actions * R
    ).reshape(model.n_actions, R)
    found = []
    for a, qi in zip(*np.nonzero(counts)):
        sel = np.flatnonzero((acts == a) & changed[:, qi])
        # examples: one row per distinct change (from, to), most frequent first, then the rest
        pairs = before[sel, qi] * model.sizes[rest[qi]] + after[sel, qi]
        _, first, n_pair = np.unique(pairs, return_index=True, return_counts=True)
        lead = first[np.argsort(-n_pair, kind="stable")]
        order = np.concatenate([lead, np.setdiff1d(np.arange(len(sel)), lead)])
        examples = [ctx.example(int(rows[sel[i]])) for i in order[: ctx.max_examples]]
        found.append(
            ContextViolation(
                action=model.actions[int(a)],
                variable=model.variable_names[rest[qi]],
                transitions=int(counts[a, qi]),
                action_transitions=int(totals[a]),
                share=float(counts[a, qi] / totals[a]),
                examples=examples,
            )
        )
    found.sort(key=lambda v: (-v.transitions, model.action_index(v.action), v.variable))
    return found, int(len(rows)), skipped


@dataclass(frozen=True)
class _Node:
    """A next-slice node of the DBN compared with the data: a variable or an end node."""

    name: str
    kind: str  # "variable", "reward", "terminal" or "failure"
    out: np.ndarray  # (T,) value codes
    labels: tuple  # label of each code
    parents_of: object  # action index -> declared parent columns
    rank: int  # position in the report's order

    @property
    def shown(self) -> str:
        """``x'`` for a next-slice variable, the node's name for an end node."""
        return f"{self.name}'" if self.kind == "variable" else self.name


def _nodes(model: FactoredModel, data: Dataset) -> list[_Node]:
    """The variables' next-slice nodes, then the reward, episode-end and failure nodes the data has.

    The failure node's value is :func:`~factored_reco.data.failures.failure_steps`
    (the data's ``failed`` column, the model's rule, or the default), where
    the data holds what that needs (:func:`known_failures`).
    """
    names = model.variable_names
    k = model.n_variables
    dbn = model.dbn

    def end_parents(node: str):
        return lambda a: [names.index(p) for p in dbn.end_parents(node, a)]

    nodes = [
        _Node(
            names[j],
            "variable",
            data.next_states[:, j],
            tuple(model.variables[j].values),
            lambda a, j=j: [names.index(p) for p in dbn.parents(names[j], a)],
            j,
        )
        for j in range(k)
    ]
    if data.rewards is not None:
        values, codes = unique(data.rewards, return_inverse=True)
        nodes.append(
            _Node(
                "reward",
                "reward",
                codes.ravel(),
                tuple(f"{v:g}" for v in values),
                end_parents("reward"),
                k,
            )
        )
    if data.terminated is not None:
        nodes.append(
            _Node(
                "terminal",
                "terminal",
                data.terminated.astype(np.int64),
                ("False", "True"),
                end_parents("terminal"),
                k + 1,
            )
        )
    if known_failures(data):
        nodes.append(
            _Node(
                "failure",
                "failure",
                failure_steps(data).astype(np.int64),
                ("False", "True"),
                end_parents("failure"),
                k + 2,
            )
        )
    return nodes


def failing_ends(data: Dataset) -> np.ndarray:
    """The default rule on ``data``: ends whose reward is below the best end's in the data.

    An end (``terminated``) whose reward is below the highest reward of any
    end in the data: the best end seen is taken as the goal, and an end that
    pays less may be one the user does not want (a hole, a crash). Without
    rewards every end counts; without ``terminated`` none does. Neither the
    model's ``[failure]`` nor a ``failed`` column is read here: the one
    definition is :func:`~factored_reco.data.failures.failure_steps`.

    >>> from factored_reco import load_model, Dataset
    >>> d = Dataset("taxi", [[0, 0, 0, 1]] * 3, [5, 5, 2], [[0, 0, 0, 1]] * 2 + [[0, 1, 0, 1]],
    ...             rewards=[20.0, 5.0, -1.0], terminated=[True, True, False])
    >>> failing_ends(d).tolist()
    [False, True, False]
    """
    if data.terminated is None:
        return np.zeros(len(data), dtype=bool)
    return default_failures(data.rewards, data.terminated)


def possible_failures(model: FactoredModel, data: Dataset) -> np.ndarray:
    """The failure steps the checks use: :func:`~factored_reco.data.failures.failure_steps`.

    A ``failed`` column or a declared ``[failure]`` rule is taken as it is.
    Under the default rule (a guess from the rewards), an action whose failure
    node has no parents in the DBN (``failure = []``, or ``terminal = []``)
    declares that no end under it is a failure: the checks believe the model
    there, and the DBN check (the failure node against the data) tests the
    declaration.

    >>> from factored_reco import load_model, Dataset
    >>> d = Dataset("hazard_grid", [[3, 0, 0]], [0], [[4, 0, 0]], rewards=[20.0], terminated=[True])
    >>> possible_failures(d.model, d).tolist()        # [failure] end_reward_below = 0: the goal
    [False]
    """
    out = failure_steps(data)
    if model.dbn is None or failure_source(data) != "default":
        return out
    never = np.array([not model.dbn.failure_parents(a) for a in model.actions], dtype=bool)
    if len(data):
        out &= ~never[data.actions]
    return out


def known_failures(data: Dataset) -> bool:
    """Whether the data says which steps fail: a ``failed`` column, or the columns the rule reads.

    The default rule needs rewards and ``terminated``; a declared rule the
    columns it reads (``reward_below``: rewards; the end rules: ``terminated``,
    and rewards for ``end_reward_below``).
    """
    if data.failed is not None:
        return True
    rule = data.model.failure
    if rule is None:
        return data.rewards is not None and data.terminated is not None
    return (not rule.needs_rewards or data.rewards is not None) and (
        not rule.needs_ends or data.terminated is not None
    )


def _dbn_check(ctx: _Context) -> tuple[list[DBNViolation], int, int]:
    """Does a node's value, given its declared parents and the action, change with another variable?

    Every next-slice variable, and the reward and episode-end nodes when the
    data has rewards and ``terminated`` flags (their parents are
    ``[dbn] reward`` and ``[dbn] terminal``; the action is always a parent).
    Returns the violations, the ``(action, node)`` pairs checked and the
    tests run.
    """
    model, data = ctx.model, ctx.data
    k = model.n_variables
    violations: list[DBNViolation] = []
    pairs = 0
    units = []  # stochastic (action, node) pairs
    nodes = _nodes(model, data)
    for a in range(model.n_actions):
        rows = np.flatnonzero(data.actions == a)
        if len(rows) == 0:
            continue
        S = data.states[rows]
        for node in nodes:
            parents = node.parents_of(a)
            others = [c for c in range(k) if c not in parents]
            if not others:
                continue
            pairs += 1
            out = node.out[rows]
            if len(unique(out)) < 2:
                continue
            # the "outcomes differ" rule only for an action deterministic in the data;
            # under a stochastic one a contradiction needs the homogeneity test
            if not ctx.stochastic[a]:
                violations += _deterministic_dbn(ctx, a, node, parents, others, rows, S, out)
            else:
                units.append((a, node, _Unit(rows, S, out, parents, others, joint=False)))
    tests = [t for _, _, u in units for t in u.run_first(ctx)]
    _decide(tests, ctx)
    for a, node, u in units:
        for q, t, before in u.select(ctx, len(tests)):
            selected = [c for c in before if c not in u.held]
            violations.append(
                _dbn_violation(ctx, a, node, u.held, selected, q, u.rows, u.S, u.out, t)
            )
    order = {a: i for i, a in enumerate(model.actions)}
    rank = {n.name: n.rank for n in nodes if n.kind == "variable"}
    rank.update({n.kind: n.rank for n in nodes if n.kind != "variable"})
    names = model.variable_names
    violations.sort(
        key=lambda v: (
            order[v.action],
            rank[v.variable if v.node == "variable" else v.node],
            names.index(v.parent),
        )
    )
    return violations + _always_violations(ctx), pairs, len(tests)


def _always_violations(ctx: _Context) -> list[DBNViolation]:
    """Actions declared to always end the episode (``terminal = "always"``) that the data shows going on."""
    model, data = ctx.model, ctx.data
    if data.terminated is None:
        return []
    found = []
    for name in model.dbn.always_ending():
        a = model.action_index(name)
        under = data.actions == a
        rows = np.flatnonzero(under & ~data.terminated)
        if len(rows) == 0:
            continue
        own = "terminal" in model.dbn.ends.get(name, {})
        found.append(
            DBNViolation(
                action=name,
                variable="terminal",
                parent="",
                declared_parents=(),
                test="always",
                evidence=[
                    f'declared terminal = "always", but {len(rows)} of the '
                    f"{int(np.count_nonzero(under))} transitions under {name} did not end the "
                    "episode"
                ]
                + ["  " + ctx.example_line(int(r)) for r in rows[: ctx.max_examples]],
                node="terminal",
                key=f"[dbn.ends.{name}] terminal" if own else "[dbn] terminal",
            )
        )
    return found


def _deterministic_dbn(ctx, a, node, parents, others, rows, S, out) -> list[DBNViolation]:
    """Greedy attribution: add the non-parent that removes most conflicts, until none remain."""
    sizes = ctx.model.sizes
    selected: list[int] = []
    conflict = _conflicting_rows(column_ids(S, parents, sizes), out)
    found = []
    while conflict.any():
        best, best_n = None, int(conflict.sum())
        for q in others:
            if q in selected:
                continue
            n_q = int(_conflicting_rows(column_ids(S, parents + selected + [q], sizes), out).sum())
            if n_q < best_n:
                best, best_n = q, n_q
        if best is None:  # no single variable helps (e.g. an XOR): name every one that varies
            rest = [q for q in others if q not in selected and len(unique(S[conflict, q])) > 1]
            for q in rest:
                found.append(
                    _dbn_violation(
                        ctx, a, node, parents, selected, q, rows, S, out, None, jointly=rest
                    )
                )
            break
        found.append(_dbn_violation(ctx, a, node, parents, selected, best, rows, S, out, None))
        selected.append(best)
        conflict = _conflicting_rows(column_ids(S, parents + selected, sizes), out)
    return found


def _dbn_violation(
    ctx, a, node: _Node, parents, selected, q, rows, S, out, test: _Test | None, jointly=None
) -> DBNViolation:
    """Evidence: outcome of a node per value of q, with parents (and earlier finds) held fixed."""
    model = ctx.model
    names = model.variable_names
    qname = names[q]
    held = parents + selected
    keys = column_ids(S, held, model.sizes)
    # strata where q and the outcome both vary, largest first
    _, strata = _strata_tables(keys, S[:, q], out, return_ids=True)
    cand = list(strata)
    cand.sort(key=lambda s: -int(np.count_nonzero(keys == s)))
    evidence = []
    if jointly:
        evidence.append(
            f"no single variable explains the conflicts; {node.shown} varies jointly with "
            f"{', '.join(names[c] for c in jointly)}"
        )
    if test is not None:
        evidence.append(
            f"{test.method} test of {node.shown} against {qname} given "
            f"{', '.join(names[c] for c in held) or 'nothing'}: statistic {test.statistic:.3g}, "
            f"{test.p_text()} ({p_text(test.adjusted, test.p_is_bound, 'Holm-adjusted')}, "
            f"alpha {ctx.alpha})"
        )
    for s in cand[: ctx.max_examples]:
        in_s = np.flatnonzero(keys == s)
        given = ctx.fmt_values(held, S[in_s[0], held]) if held else "no declared parents"
        per_q = []
        for qv in unique(S[in_s, q]):
            sel = in_s[S[in_s, q] == qv]
            vals, cnt = unique(out[sel], return_counts=True)
            o = ", ".join(
                f"{node.shown}={node.labels[int(v)]} ({int(c)})"
                for v, c in sorted(zip(vals, cnt), key=lambda x: -x[1])
            )
            per_q.append(f"{qname}={model.variables[q].values[int(qv)]}: {o}")
        evidence.append(
            f"under {model.actions[a]}, given {given}: "
            + "; ".join(per_q[:6])
            + ("; ..." if len(per_q) > 6 else "")
        )
        for r in _example_pair(S, out, in_s, q):
            line = "  " + ctx.example_line(int(rows[r]))
            if node.kind != "variable":  # the row's next state does not show the node's value
                line += f" ({node.shown}={node.labels[int(out[r])]})"
            evidence.append(line)
    return DBNViolation(
        action=model.actions[a],
        variable=node.name,
        parent=qname,
        declared_parents=tuple(names[c] for c in parents),
        test="conflict" if test is None else test.method,
        evidence=evidence,
        p_value=None if test is None else test.p_value,
        adjusted_p_value=None if test is None else test.adjusted,
        p_value_is_bound=test is not None and test.p_is_bound,
        node=node.kind,
        key=_model_key(model, model.actions[a], node),
    )


def _model_key(model: FactoredModel, action: str, node: _Node) -> str:
    """Where the model file declares the parents of ``node`` under ``action`` (where to add one)."""
    if node.kind == "variable":
        return f"[dbn.action.{action}] {node.name}"
    dbn = model.dbn
    if node.kind not in dbn.ends.get(action, {}) and dbn.declares(node.kind):
        top = {"reward": dbn.reward, "terminal": dbn.terminal, "failure": dbn.failure}[node.kind]
        if top is not None:
            return f"[dbn] {node.kind}"
    return f"[dbn.ends.{action}] {node.kind}"


def _example_pair(S, out, in_s, q) -> tuple[int, int]:
    """Two rows of a stratum with different q and different outcome, alike elsewhere if possible."""

    def partners(r1, rows) -> list:
        return [r for r in rows if out[r] != out[r1] and S[r, q] != S[r1, q]]

    others = [c for c in range(S.shape[1]) if c != q]
    rest = S[in_s][:, others]
    _, ri = np.unique(rest, axis=0, return_inverse=True)
    ri = ri.ravel()
    for g in unique(ri):
        m = in_s[ri == g]
        if len(unique(out[m])) > 1 and len(unique(S[m, q])) > 1:
            cand = partners(m[0], m)
            if cand:
                return int(m[0]), int(cand[0])
    # else the first row whose q and outcome both differ from another row's
    for r1 in in_s:
        cand = partners(r1, in_s)
        if cand:
            break
    return int(r1), int(cand[0]) if cand else int(in_s[-1])
