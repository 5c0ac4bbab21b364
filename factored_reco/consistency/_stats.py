"""Statistics and data-side checks behind :func:`factored_reco.consistency.check_consistency`.

- :class:`_Context`: the model, data, settings and random generator of one check;
- homogeneity tests on contingency tables (:class:`_Test`: the G statistic with
  a chi-square or Monte Carlo conditional p-value), Holm's correction
  (:func:`_holm`, :func:`_decide`);
- the empirical check of one abstraction (:func:`_empirical`): conflicts under
  deterministic actions, homogeneity tests with forward selection
  (:class:`_Unit`) under stochastic ones;
- dropped variables that change under a relevant action (:func:`_context_changes`);
- the declared DBN against the data (:func:`_dbn_check`).

Each finding comes back as an :class:`EmpiricalViolation`,
:class:`ContextViolation` or :class:`DBNViolation` with readable evidence;
the method is described in the docstring of :mod:`factored_reco.consistency`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from factored_reco.consistency._records import (
    ContextViolation,
    DBNViolation,
    EmpiricalViolation,
    _example_text,
)
from factored_reco.dataset import AbstractData, Dataset
from factored_reco.model import FactoredModel
from factored_reco.space import column_ids

_MC_CHUNK = 20_000  # Monte Carlo tables drawn at once
_MAX_RESAMPLES = 200_000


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
        cols.append(np.unique(data.rewards, return_inverse=True)[1].ravel().astype(np.int64))
    if data.terminated is not None:
        cols.append(data.terminated.astype(np.int64))
    codes = cols[0]
    for c in cols[1:]:  # lexicographic codes of the rows, without np.unique(axis=0)
        codes = _pair_codes(np.unique(codes, return_inverse=True)[1].ravel(), c)[0]
    return np.unique(codes, return_inverse=True)[1].ravel().astype(np.int64)


def _pair_codes(major: np.ndarray, minor: np.ndarray) -> tuple[np.ndarray, int]:
    """int64 codes of ``(major, minor)`` pairs of non-negative ints, in lexicographic order.

    Returns ``(codes, radix)`` with ``codes = major * radix + minor'``, where
    ``minor'`` is ``minor`` itself when that fits in int64, else its ranks
    (so ``codes // radix`` is ``major`` again). A 1-D sort of the codes is
    many times faster than ``np.unique(..., axis=0)`` on the stacked pairs.

    >>> codes, radix = _pair_codes(np.array([1, 0, 1]), np.array([5, 7, 0]))
    >>> codes.tolist(), radix
    ([13, 7, 8], 8)
    """
    major = np.asarray(major, dtype=np.int64)
    minor = np.asarray(minor, dtype=np.int64)
    if len(minor) == 0:
        return major.copy(), 1
    radix = int(minor.max()) + 1
    if (int(major.max()) + 1) * radix >= 2**62:
        minor = np.unique(minor, return_inverse=True)[1].ravel().astype(np.int64)
        radix = int(minor.max()) + 1
    return major * radix + minor, radix


def _multi_outcome_groups(keys: np.ndarray, outcome: np.ndarray) -> np.ndarray:
    """The distinct ``keys`` (sorted) under which two or more distinct ``outcome`` values occur.

    >>> _multi_outcome_groups(np.array([3, 3, 1, 1, 2]), np.array([0, 1, 4, 4, 0])).tolist()
    [3]
    """
    ku, ki = np.unique(keys, return_inverse=True)
    codes, radix = _pair_codes(ki.ravel(), outcome)
    g = np.unique(codes) // radix
    return ku[np.unique(g[1:][g[1:] == g[:-1]])]


def _stochastic_actions(data: Dataset, outcome: np.ndarray) -> np.ndarray:
    """Per action: did some ground ``(s, a)`` of the data lead to two different ``outcome`` values?"""
    A = data.model.n_actions
    out = np.zeros(A, dtype=bool)
    if len(data) == 0:
        return out
    sa = _multi_outcome_groups(data.state_ids.astype(np.int64) * A + data.actions, outcome)
    out[np.unique(sa % A)] = True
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


def _g_null(tables: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """:func:`_g_statistic` of integer tables that all have the margins ``row`` and ``col``.

    With the margins fixed, ``sum t log E = sum_i r_i log r_i + sum_j c_j log c_j
    - n log n`` is the same for every table, so ``G = 2 (sum t log t - that)``,
    and ``t log t`` is a table look-up (the counts are integers ``<= n``):
    a few times faster than :func:`_g_statistic`, equal to it up to rounding.

    >>> t = np.array([[[2, 0], [1, 3]], [[1, 1], [2, 2]]])
    >>> r, c = np.array([2, 4]), np.array([3, 3])
    >>> bool(np.allclose(_g_null(t, r, c), _g_statistic(t, r, c)))
    True
    """
    n = int(row.sum())
    k = np.arange(n + 1, dtype=np.float64)
    xlogx = k * np.log(np.maximum(k, 1.0))
    const = xlogx[row].sum() + xlogx[col].sum() - xlogx[n]
    return 2.0 * (xlogx[tables].sum(axis=(-2, -1)) - const)


def _table_sampler(row: np.ndarray, col: np.ndarray):
    """``draw(size, rng)``: random tables with these margins, as ``scipy.stats.random_table``.

    The same draws as ``random_table(row, col).rvs(size=size, random_state=rng)``
    (scipy's own method choice and generator, called directly: the
    per-call argument checks cost more than small tables take to draw).
    """
    from scipy.stats import random_table

    r = np.asarray(row, dtype=np.int64)
    c = np.asarray(col, dtype=np.int64)
    try:
        from scipy.stats import _rcont

        n = int(r.sum())
        # scipy's rule (random_table_gen._rvs_select): Patefield when n > log(n + 1) * cells
        fast = _rcont.rvs_rcont2 if n > np.log(n + 1) * (len(r) * len(c)) else _rcont.rvs_rcont1
        shape = (len(r), len(c))

        def draw(size, rng):
            return fast(r, c, n, size, rng).reshape((size,) + shape)

        return draw
    except (ImportError, AttributeError):  # another scipy: the public sampler
        dist = random_table(r, c)
        return lambda size, rng: dist.rvs(size=size, random_state=rng)


@dataclass
class _Test:
    """One homogeneity test: the sum of G statistics over independent tables."""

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

    @property
    def margins(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(row sums, column sums)`` of each table."""
        return [(t.sum(axis=1), t.sum(axis=0)) for t in self.tables]

    def run(
        self,
        rng: np.random.Generator,
        n_resamples: int,
        decisive: float = 0.0,
        split: bool = False,
    ) -> _Test:
        """Compute the statistic and p-value (Cochran's rule, per table).

        Every table with all expected counts at least 5: the chi-square
        p-value. Otherwise the Monte Carlo conditional test, unless the
        chi-square p-value is below ``decisive`` (so far below any threshold in
        use that the Monte Carlo p-value could only be its floor). With
        ``split``, the Monte Carlo test draws only the sparse tables (some
        expected count below 5) and the dense tables' G, chi-square
        distributed, is added exactly: the p-value is
        ``(1 + sum_i F(G_obs - G_i)) / (n + 1)`` with ``G_i`` the sparse
        tables' G in draw ``i`` and ``F`` the chi-square survival function with
        the dense tables' degrees of freedom. A test without a dense table is
        the plain Monte Carlo test, with the same draws as without ``split``.
        """
        from scipy.special import chdtrc

        self.tables = [
            t for t in (_reduce_table(np.asarray(t)) for t in self.tables) if t is not None
        ]
        if not self.tables:
            self.statistic, self.p_value, self.method = 0.0, 1.0, "none"
            return self
        margins = self.margins
        self.statistic = float(
            sum(_g_statistic(t, r, c) for t, (r, c) in zip(self.tables, margins))
        )
        expected = [float(np.outer(r, c).min() / r.sum()) for r, c in margins]
        df = sum((t.shape[0] - 1) * (t.shape[1] - 1) for t in self.tables)
        self.asymptotic_p = float(chdtrc(df, self.statistic))  # chi2.sf(statistic, df)
        if min(expected) >= 5.0 or self.asymptotic_p < decisive:
            self.p_value, self.method = self.asymptotic_p, "chi2"
            return self
        if split:
            dense = [i for i, e in enumerate(expected) if e >= 5.0]
            if dense:
                self.dense = dense
                self.dense_df = sum(
                    (self.tables[i].shape[0] - 1) * (self.tables[i].shape[1] - 1) for i in dense
                )
        self._monte_carlo(rng, n_resamples, margins)
        return self

    #: Tables (indices) whose G is taken as chi-square distributed (``split``), and their df.
    dense: tuple = ()
    dense_df: int = 0

    def _monte_carlo(self, rng, n_resamples: int, margins=None) -> None:
        margins = margins or self.margins
        dense = set(self.dense)
        null = np.zeros(n_resamples)
        observed = 0.0
        for i, (r, c) in enumerate(margins):
            if i in dense:
                continue
            draw = _table_sampler(r, c)
            observed += float(_g_null(self.tables[i], r, c))
            for start in range(0, n_resamples, _MC_CHUNK):
                size = min(_MC_CHUNK, n_resamples - start)
                null[start : start + size] += _g_null(draw(size, rng), r, c)
        tol = 1e-9 * max(1.0, self.statistic)
        if dense:
            from scipy.special import chdtrc

            # the dense tables' G of the observed data, computed as the draws' are
            rest = self.statistic - sum(
                float(_g_statistic(self.tables[i], *margins[i])) for i in dense
            )
            gap = self.statistic - tol - (null - observed + rest)
            exceed = float(chdtrc(self.dense_df, np.maximum(gap, 0.0)).sum())
            self.p_value = (1 + exceed) / (n_resamples + 1)
        else:
            exceed = int(np.count_nonzero(null >= observed - tol))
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


def _resamples_needed(ctx: _Context, m: int) -> int:
    """Monte Carlo tables that resolve Holm's (or Bonferroni's) threshold in a family of ``m`` tests."""
    return min(_MAX_RESAMPLES, max(ctx.n_resamples, math.ceil(20 * max(m, 1) / ctx.alpha)))


def _decide(tests: list[_Test], ctx: _Context) -> None:
    """Holm-adjust a family of tests; redraw Monte Carlo tests that could be rejected."""
    if not tests:
        return
    needed = _resamples_needed(ctx, len(tests))
    for t in tests:
        if t.method == "monte-carlo" and t.p_value <= ctx.alpha and t.resamples < needed:
            t._monte_carlo(ctx.rng, needed)
    adj = _holm(np.array([t.p_value for t in tests]))
    for t, a in zip(tests, adj):
        t.adjusted = float(a)


def _empirical(ctx: _Context, ab: AbstractData, relevant: list[int]):
    model = ctx.model
    n = ab.n_abstract
    # an action stochastic anywhere in the data (its whole outcome) gets the test, not
    # the "outcomes differ" rule, even where its s_bar' looks deterministic
    stochastic = ctx.stochastic | _stochastic_actions(ctx.data, ab.next_states)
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
    gi = np.repeat(np.arange(len(groups)), size)  # g is sorted: its group index
    ctx_codes, ctx_radix = _pair_codes(gi, ab.contexts[rows])
    out_codes, out_radix = _pair_codes(gi, ab.next_states[rows])
    ctx_count = np.bincount(np.unique(ctx_codes) // ctx_radix, minlength=len(groups))
    out_count = np.bincount(np.unique(out_codes) // out_radix, minlength=len(groups))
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
# Context changes: dropped variables that change under a relevant action
# ---------------------------------------------------------------------------


def _context_changes(
    ctx: _Context, ab: AbstractData, relevant: list[int]
) -> tuple[list[ContextViolation], int, int]:
    """Dropped variables that change under a relevant action, per (action, variable).

    The recovery MDP copies the abstract transition onto every context, so it
    assumes that under a relevant action the variables outside the abstraction
    keep their values; every transition with ``s[v] != s'[v]`` for such a ``v``
    contradicts it. Transitions that end the episode (``terminated``) are left
    out: the episode is over there, and no recovery continues from ``s'``.

    Returns the violations (most transitions first), the transitions checked
    and the terminal transitions skipped.
    """
    model, data = ctx.model, ctx.data
    rows = np.flatnonzero(np.isin(data.actions, relevant))
    skipped = 0
    if data.terminated is not None:
        ends = data.terminated[rows]
        skipped = int(np.count_nonzero(ends))
        rows = rows[~ends]
    rest = [int(c) for c in ab.index.rest]
    if not rest or len(rows) == 0:
        return [], int(len(rows)), skipped
    acts = data.actions[rows]
    before, after = data.states[rows][:, rest], data.next_states[rows][:, rest]
    changed = before != after  # (rows, dropped variables)
    totals = np.bincount(acts, minlength=model.n_actions)
    counts = np.zeros((model.n_actions, len(rest)), dtype=np.int64)
    np.add.at(counts, acts, changed.astype(np.int64))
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


# ---------------------------------------------------------------------------
# The declared DBN against the data
# ---------------------------------------------------------------------------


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

    The failure node needs both rewards and ``terminated``: its value is
    :func:`failing_ends` (the data has no failure flag of its own).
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
        values, codes = np.unique(data.rewards, return_inverse=True)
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
        if data.rewards is not None:
            nodes.append(
                _Node(
                    "failure",
                    "failure",
                    failing_ends(data).astype(np.int64),
                    ("False", "True"),
                    end_parents("failure"),
                    k + 2,
                )
            )
    return nodes


def failing_ends(data: Dataset) -> np.ndarray:
    """Transitions of the data that end the episode as a (possible) failure, by their reward.

    An end (``terminated``) whose reward is below the highest reward of any
    end in the data: the best end seen is taken as the goal, and an end that
    pays less may be one the user does not want (a hole, a crash). Without
    rewards every end counts; without ``terminated`` none does. The model's
    declarations are not used here (see :func:`possible_failures`).

    >>> from factored_reco import load_model, Dataset
    >>> d = Dataset("taxi", [[0, 0, 0, 1]] * 3, [5, 5, 2], [[0, 0, 0, 1]] * 2 + [[0, 1, 0, 1]],
    ...             rewards=[20.0, 5.0, -1.0], terminated=[True, True, False])
    >>> failing_ends(d).tolist()
    [False, True, False]
    """
    if data.terminated is None:
        return np.zeros(len(data), dtype=bool)
    ends = data.terminated.astype(bool)
    if data.rewards is None or not ends.any():
        return ends.copy()
    return ends & (data.rewards < data.rewards[ends].max())


def possible_failures(model: FactoredModel, data: Dataset) -> np.ndarray:
    """:func:`failing_ends`, except under actions whose failure node has no parents.

    ``failure = []`` (or ``terminal = []``) for an action declares that no end
    under it is a failure; the episode-end check believes the model there and
    the DBN check (the failure node against the data) tests the declaration.
    """
    out = failing_ends(data)
    if model.dbn is None:  # nothing declared: every end is a possible failure
        return out
    never = np.array([not model.dbn.failure_parents(a) for a in model.actions], dtype=bool)
    if len(data):
        out &= ~never[data.actions]
    return out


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
            if len(np.unique(out)) < 2:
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
        tables = _strata_tables(column_ids(self.S, held, ctx.model.sizes), codes, self.out)
        if not tables:
            return None
        t = _Test(tables).run(ctx.rng, ctx.n_resamples, ctx.decisive, ctx.split)
        if t.n < ctx.min_count:
            self.no_verdict += 1
            return None
        return t

    def run_first(self, ctx: _Context) -> list[_Test]:
        cands = [(q, self.S[:, q]) for q in self.candidates]
        if self.joint and len(self.candidates) > 1:
            cands.append((None, column_ids(self.S, self.candidates, ctx.model.sizes)))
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
        needed = _resamples_needed(ctx, m)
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


def _unique_triples(strata: np.ndarray, rows: np.ndarray, cols: np.ndarray):
    """``np.unique(np.stack([strata, rows, cols], 1), axis=0, return_counts=True)`` by 1-D sorts.

    Each column is ranked, the ranks are combined into int64 codes (two steps
    keep them below ``T**2``), and the sorted distinct codes decode back to
    the triples in the same (lexicographic) order.

    >>> t, n = _unique_triples(np.array([1, 0, 1, 1]), np.array([7, 7, 3, 7]), np.array([0, 0, 0, 0]))
    >>> t.tolist(), n.tolist()
    ([[0, 7, 0], [1, 3, 0], [1, 7, 0]], [1, 1, 2])
    """
    if len(strata) == 0:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    su, si = np.unique(strata, return_inverse=True)
    ru, ri = np.unique(rows, return_inverse=True)
    cu, ci = np.unique(cols, return_inverse=True)
    si, ri, ci = (x.ravel().astype(np.int64) for x in (si, ri, ci))
    rc_u, rc = np.unique(ri * len(cu) + ci, return_inverse=True)
    codes, counts = np.unique(si * len(rc_u) + rc.ravel(), return_counts=True)
    rc_of = rc_u[codes % len(rc_u)]
    triples = np.stack(
        [su[codes // len(rc_u)], ru[rc_of // len(cu)], cu[rc_of % len(cu)]], axis=1
    ).astype(np.int64)
    return triples, counts


def _strata_tables(
    strata: np.ndarray, rows: np.ndarray, cols: np.ndarray, return_ids: bool = False
):
    """One (row value x column value) table per stratum where both vary (and the strata ids).

    Rows and columns of a table are the stratum's distinct row and column
    values in increasing order. Vectorized over the strata: only the
    (small) tables themselves are filled one by one, and the distinct
    (stratum, row, column) triples come from 1-D sorts of int64 codes
    (:func:`_unique_triples`; ``np.unique(..., axis=0)`` sorts rows far slower).

    >>> tables, ids = _strata_tables(np.array([0, 0, 0, 1, 1]), np.array([0, 1, 1, 0, 1]),
    ...                              np.array([5, 5, 6, 5, 5]), return_ids=True)
    >>> ids.tolist(), tables[0].tolist()          # stratum 1: the column never varies
    ([0], [[1, 0], [1, 1]])
    """
    triples, counts = _unique_triples(strata, rows, cols)
    if len(triples) == 0:
        return ([], np.zeros(0, dtype=np.int64)) if return_ids else []
    s, r, c = triples[:, 0], triples[:, 1], triples[:, 2]
    # sorted by (stratum, row, column): a stratum's triples, and its rows, are contiguous
    s_new = np.r_[True, s[1:] != s[:-1]]
    s_id = np.cumsum(s_new) - 1
    s_first = np.flatnonzero(s_new)
    sr_id = np.cumsum(s_new | np.r_[True, r[1:] != r[:-1]]) - 1
    ri = sr_id - sr_id[s_first][s_id]
    n_rows = np.maximum.reduceat(ri, s_first) + 1
    # column ranks: the same in (stratum, column) order, where each stratum keeps its positions
    order = np.lexsort((c, s))
    cs = c[order]
    sc_id = np.cumsum(s_new | np.r_[True, cs[1:] != cs[:-1]]) - 1
    ci = np.empty(len(c), dtype=np.int64)
    ci[order] = sc_id - sc_id[s_first][s_id]
    n_cols = np.maximum.reduceat(ci, s_first) + 1
    bounds = np.r_[s_first, len(triples)]
    out, ids = [], []
    for i in np.flatnonzero((n_rows >= 2) & (n_cols >= 2)):
        a, b = bounds[i], bounds[i + 1]
        t = np.zeros((n_rows[i], n_cols[i]), dtype=np.int64)
        t[ri[a:b], ci[a:b]] = counts[a:b]
        out.append(t)
        ids.append(int(s[a]))
    return (out, np.array(ids, dtype=np.int64)) if return_ids else out


def _conflicting_rows(keys: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rows whose key shows two or more outcomes."""
    return np.isin(keys, _multi_outcome_groups(keys, out))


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
            rest = [q for q in others if q not in selected and len(np.unique(S[conflict, q])) > 1]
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
    for g in np.unique(ri):
        m = in_s[ri == g]
        if len(np.unique(out[m])) > 1 and len(np.unique(S[m, q])) > 1:
            cand = partners(m[0], m)
            if cand:
                return int(m[0]), int(cand[0])
    # else the first row whose q and outcome both differ from another row's
    for r1 in in_s:
        cand = partners(r1, in_s)
        if cand:
            break
    return int(r1), int(cand[0]) if cand else int(in_s[-1])
