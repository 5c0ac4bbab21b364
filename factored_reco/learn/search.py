"""The search behind :func:`factored_reco.learn.learner.learn_dbn`: per ``(action, node)`` parent sets.

For every action and every next-slice node (a variable's next value, the
reward, the episode end, the failure end) the smallest set of current-slice
variables the data needs:

- an action *deterministic* in the data (no ground ``(s, a)`` led to two
  outcomes) gets the exact functional test: forward, add the variable that
  removes the most conflicting transitions (same parent values, different
  outcomes) until none remain; backward, drop every parent the outcome is still
  a function of the others without (:func:`_functional_search`);
- an action *stochastic* in the data gets the homogeneity tests of the
  consistency check (the G statistic with a chi-square or Monte Carlo
  conditional p-value, Holm's correction over the first round of every
  stochastic node, Bonferroni with the same family size afterwards): forward
  selection (:class:`~factored_reco.consistency._statistics._Unit`), then backward
  elimination of the parents that lost their significance given the others;
- ``method="score"``: pgmpy's hill climbing on the two-slice data of one action
  (:func:`_score_search`), with every edge into the current slice and between
  next-slice nodes forbidden.

Every candidate edge is then classified (:func:`_edge_evidence`): *learned*
(a parent, with the evidence), *rejected* (tested: enough transitions in which
the candidate varies with the parents held fixed, and every configuration of
parents and candidate that the data shows anywhere tried under this action),
or *untestable* (too few such transitions, or configurations never tried under
this action: an expert that never drives into a wall never shows that the wall
matters).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factored_reco.consistency._empirical import _Context
from factored_reco.consistency._statistics import (
    _MC_CHUNK,
    _holm,
    _resamples_needed,
    _Test,
    _Unit,
    p_text,
)
from factored_reco.model.space import column_ids

#: Configurations named in a reason at most, and listed in an edge's ``untried`` at most.
_MAX_SHOWN = 3
_MAX_LISTED = 20


@dataclass
class _Evidence:
    """What the data says about one candidate edge ``parent -> node`` under one action."""

    parent: int
    status: str  # "learned", "rejected" or "untestable"
    test: str  # "conflict", "chi2", "monte-carlo", "bic", "bdeu", "none"
    reason: str
    transitions: int = 0  # rows in which the candidate varies with the other parents fixed
    configurations: tuple[int, int] = (0, 0)  # (tried under the action, seen in the data)
    statistic: float | None = None
    p_value: float | None = None
    adjusted_p_value: float | None = None
    score_gain: float | None = None
    p_value_is_bound: bool = False  # no Monte Carlo table as extreme as the data
    coverage: float | None = None  # share of the data's states whose configuration was tried
    untried: list = field(default_factory=list)  # configurations seen, never tried (decoded)


@dataclass
class _NodeSearch:
    """The result for one ``(action, node)``: learned parents and per-candidate evidence."""

    action: int
    node: object  # a _Node of factored_reco.consistency._empirical
    rows: np.ndarray
    stochastic: bool
    parents: list = field(default_factory=list)  # learned columns, model order
    evidence: list = field(default_factory=list)  # _Evidence of the learned parents
    absent_tests: dict = field(default_factory=dict)  # stochastic: candidate -> _Test or None
    absent_gains: dict = field(default_factory=dict)  # score: candidate -> score change


# ---------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------


def _several(keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per row: does its key show two or more distinct ``values`` (1-D sorts only)?

    >>> _several(np.array([0, 0, 1, 1, 2]), np.array([5, 6, 5, 5, 7])).tolist()
    [True, True, False, False, False]
    """
    if len(keys) == 0:
        return np.zeros(0, dtype=bool)
    ku, ki = np.unique(keys, return_inverse=True)
    vu, vi = np.unique(values, return_inverse=True)
    pairs = np.unique(ki.ravel().astype(np.int64) * len(vu) + vi.ravel())
    per_key = np.bincount(pairs // len(vu), minlength=len(ku))
    return per_key[ki.ravel()] > 1


def _conflicting_rows(keys: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rows whose key shows two or more outcomes."""
    return _several(keys, out)


def _varying_rows(S: np.ndarray, held: list, q: int, sizes) -> int:
    """Rows in strata of ``held`` where column ``q`` takes two or more values."""
    if len(S) == 0:
        return 0
    return int(np.count_nonzero(_several(column_ids(S, held, sizes), S[:, q])))


def _coverage(S_a: np.ndarray, S_all: np.ndarray, cols: list, sizes):
    """How much of the data the action's transitions cover, in the configurations of ``cols``.

    Returns ``(tried, seen, missing, untried_visits, visits)``: configurations
    tried under the action, configurations seen in the states of all the
    data, the seen ones never tried (codes, most visited first), the data's
    states in those, and the data's states; the share of the data's states
    whose configuration was tried is ``1 - untried_visits / visits``.

    >>> S_all = np.array([[0], [0], [0], [1], [2]])
    >>> tried, seen, missing, k, n = _coverage(np.array([[0], [1]]), S_all, [0], np.array([3]))
    >>> tried, seen, missing.tolist(), k, n
    (2, 3, [2], 1, 5)
    """
    ids_all = column_ids(S_all, cols, sizes)
    seen, visits = np.unique(ids_all, return_counts=True)
    tried = np.unique(column_ids(S_a, cols, sizes)) if len(S_a) else np.zeros(0, dtype=np.int64)
    ok = np.isin(seen, tried, assume_unique=True)
    order = np.argsort(-visits[~ok], kind="stable")
    missing = seen[~ok][order]
    return int(ok.sum()), len(seen), missing, int(visits[~ok].sum()), int(visits.sum())


def _decode_key(key: int, cols: list, sizes) -> list[int]:
    out = []
    for c in reversed(cols):
        out.append(int(key % sizes[c]))
        key //= int(sizes[c])
    return out[::-1]


def _conflict_evidence(ctx: _Context, S, out, node, held: list, p: int) -> tuple[int, str]:
    """Transitions that disagree once ``p`` is dropped from the parents, and one example."""
    sizes = ctx.model.sizes
    rest = [c for c in held if c != p]
    keys = column_ids(S, rest, sizes)
    bad = _conflicting_rows(keys, out)
    n_bad = int(np.count_nonzero(bad))
    if n_bad == 0:
        return 0, ""
    names = ctx.model.variable_names
    # the stratum of ``rest`` with the most conflicting rows: show two values of p, two outcomes
    ku, kc = np.unique(keys[bad], return_counts=True)
    k = ku[int(np.argmax(kc))]
    in_s = np.flatnonzero(keys == k)
    pv, pi = np.unique(S[in_s, p], return_inverse=True)
    tops = []
    for j in range(len(pv)):
        vals, cnt = np.unique(out[in_s[pi.ravel() == j]], return_counts=True)
        tops.append(int(vals[int(np.argmax(cnt))]))
    # two values of p whose usual outcomes differ (the conflict), else the first two
    pair = next(
        ((0, j) for j in range(1, len(pv)) if tops[j] != tops[0]),
        next(
            ((i, j) for i in range(len(pv)) for j in range(i + 1, len(pv)) if tops[i] != tops[j]),
            (0, min(1, len(pv) - 1)),
        ),
    )
    parts = [
        f"{names[p]}={ctx.model.variables[p].values[int(pv[j])]} -> "
        f"{node.shown}={node.labels[tops[j]]}"
        for j in pair
    ]
    given = ctx.fmt_values(rest, S[in_s[0], rest]) if rest else "nothing else"
    strata = int(len(ku))
    return n_bad, (
        f"without {names[p]}, {n_bad} transitions in {strata} "
        f"{'stratum' if strata == 1 else 'strata'} disagree (given {given}: {'; '.join(parts)})"
    )


def _edge_evidence(ctx: _Context, res: _NodeSearch, S_all: np.ndarray, min_coverage: float):
    """Classify every candidate variable for one ``(action, node)``; tests done by the caller."""
    model = ctx.model
    sizes = model.sizes
    names = model.variable_names
    S = ctx.data.states[res.rows]
    k = model.n_variables
    out = []
    for q in range(k):
        if q in res.parents:
            continue
        held = list(res.parents)
        n = _varying_rows(S, held, q, sizes)
        cols = sorted(held + [q])
        tried, seen, missing, untried_visits, visits = _coverage(S, S_all, cols, sizes)
        share = 1.0 - untried_visits / visits if visits else 1.0
        states = f"{untried_visits} of the data's {visits} states"
        ev = _Evidence(q, "rejected", "conflict", "", n, (tried, seen))
        ev.coverage = share
        ev.untried = [
            ctx.fmt_values(cols, _decode_key(int(m), cols, sizes)) for m in missing[:_MAX_LISTED]
        ]
        shown = "; ".join(ev.untried[:_MAX_SHOWN]) + (
            f" and {len(missing) - _MAX_SHOWN} more" if len(missing) > _MAX_SHOWN else ""
        )
        config = f"({', '.join(names[c] for c in cols)})"
        given = ", ".join(names[c] for c in held) or "nothing"
        if len(res.rows) == 0:
            ev.status, ev.test = "untestable", "none"
            ev.reason = f"no transitions under {model.actions[res.action]}"
        elif n < ctx.min_count:
            ev.status = "untestable"
            ev.reason = (
                f"{names[q]} never varies given {given}"
                if n == 0
                else f"only {n} transitions in which {names[q]} varies given {given} "
                f"(fewer than min_count={ctx.min_count})"
            )
        elif seen and share < min_coverage:
            ev.status = "untestable"
            ev.reason = (
                f"{seen - tried} of {seen} configurations of {config} seen in the data never "
                f"tried under {model.actions[res.action]} (e.g. {shown}); they hold {states}, "
                f"{1 - share:.1%} (min_coverage={min_coverage:g} allows {100 * (1 - min_coverage):.3g}%)"
            )
        else:
            ev.reason = f"no effect on {n} transitions in which {names[q]} varies given {given}, {tried}/{seen} configurations"
            if missing.size:
                ev.reason += f" (never tried under {model.actions[res.action]}: {shown}; {states})"
        out.append(ev)
    return out


# ---------------------------------------------------------------------------
# Deterministic actions: the exact functional test
# ---------------------------------------------------------------------------


def _functional_search(S: np.ndarray, out: np.ndarray, sizes) -> list[int]:
    """A minimal set of columns of which ``out`` is a function on the rows (forward, then backward).

    >>> S = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    >>> _functional_search(S, S[:, 0] ^ S[:, 1], np.array([2, 2, 2]))   # XOR: no single column helps
    [0, 1]
    >>> _functional_search(S, S[:, 2], np.array([2, 2, 2]))
    [2]
    """
    k = S.shape[1]
    chosen: list[int] = []
    conflict = _conflicting_rows(column_ids(S, chosen, sizes), out) if len(S) else np.zeros(0, bool)
    while conflict.any():
        best, best_n = None, int(conflict.sum())
        for q in range(k):
            if q in chosen:
                continue
            n_q = int(_conflicting_rows(column_ids(S, sorted(chosen + [q]), sizes), out).sum())
            if n_q < best_n:
                best, best_n = q, n_q
        if best is None:  # no single column helps (an XOR): take all that vary, prune below
            chosen += [
                q for q in range(k) if q not in chosen and len(np.unique(S[conflict, q])) > 1
            ]
            break
        chosen.append(best)
        conflict = _conflicting_rows(column_ids(S, sorted(chosen), sizes), out)
    # backward: drop a parent the outcome does not need given the others (earliest added first)
    changed = True
    while changed:
        changed = False
        for p in list(chosen):
            rest = sorted(c for c in chosen if c != p)
            if not _conflicting_rows(column_ids(S, rest, sizes), out).any():
                chosen.remove(p)
                changed = True
                break
    return sorted(chosen)


def _deterministic_node(ctx: _Context, res: _NodeSearch) -> None:
    S = ctx.data.states[res.rows]
    out = res.node.out[res.rows]
    res.parents = _functional_search(S, out, ctx.model.sizes) if len(S) else []
    for p in res.parents:
        n_bad, text = _conflict_evidence(ctx, S, out, res.node, res.parents, p)
        res.evidence.append(
            _Evidence(
                p,
                "learned",
                "conflict",
                text,
                _varying_rows(S, [c for c in res.parents if c != p], p, ctx.model.sizes),
                statistic=float(n_bad),
            )
        )


# ---------------------------------------------------------------------------
# Stochastic actions: homogeneity tests, forward selection and backward elimination
# ---------------------------------------------------------------------------


def _resolve(ctx: _Context, t: _Test, threshold: float, most: int) -> None:
    """Draw more Monte Carlo tables for ``t`` until its p-value is clearly on one side of ``threshold``.

    A Monte Carlo p-value ``(1 + e) / (n + 1)`` (``e`` of ``n`` null tables at
    least as extreme) is refined in chunks, doubling, while a 3-sigma band
    around ``e / n`` still holds ``threshold``, up to ``most`` tables (the
    consistency check's resolution). Tests far from the threshold stop early:
    the verdict is the same, the p-value coarser.
    """
    if t.method != "monte-carlo" or t.p_value > 2 * ctx.alpha:
        return
    n = t.resamples
    e = t.exceed  # draws as extreme, of the n made (fewer than asked if the test stopped)
    while n < most:
        band = 3.0 * np.sqrt(e + 1.0)
        if (e + band + 1) / n < threshold or (e - band) / n > threshold:
            break
        extra = min(max(n, _MC_CHUNK), most - n)
        probe = _Test(t.tables)
        probe.statistic = t.statistic
        probe._monte_carlo(ctx.rng, extra)
        e += probe.exceed
        n += extra
    t.p_value = (1 + e) / (n + 1)
    t.resamples, t.exceed, t.stopped = n, e, False


def _stochastic_nodes(ctx: _Context, results: list[_NodeSearch]) -> None:
    """Forward-backward search with homogeneity tests, per stochastic ``(action, node)``.

    The first round (every candidate alone, per node) is one family,
    Holm-adjusted; every later test is Bonferroni-adjusted with that family's
    size. Forward, the most significant candidate joins the
    parents; when no single one is significant but the remaining candidates
    jointly are (an interaction such as an XOR, where each parent alone says
    nothing), the most significant pair joins, or, failing that, every
    remaining candidate that varies. Backward, the parent least significant
    given the others leaves while one is not significant. The two alternate
    until neither changes the set.
    """
    k = ctx.model.n_variables
    sizes = ctx.model.sizes
    units = []
    for res in results:
        S = ctx.data.states[res.rows]
        units.append(_Unit(res.rows, S, res.node.out[res.rows], [], list(range(k))))
    tests = [t for u in units for t in u.run_first(ctx)]
    m = max(len(tests), 1)
    needed = _resamples_needed(ctx, m)
    for t in tests:
        _resolve(ctx, t, ctx.alpha / m, needed)
    for t, a in zip(tests, _holm(np.array([t.p_value for t in tests]))):
        t.adjusted = float(a)

    def test(u: _Unit, held: list, codes: np.ndarray) -> _Test | None:
        t = u._test(ctx, sorted(held), codes)
        if t is None:
            return None
        _resolve(ctx, t, ctx.alpha / m, needed)
        t.adjusted = min(1.0, t.p_value * m)
        return t

    def significant(t: _Test | None) -> bool:
        return t is not None and t.adjusted <= ctx.alpha

    def best(tests: dict):
        return min(tests, key=lambda q: (tests[q].p_value, tests[q].asymptotic_p, q))

    def forward(u: _Unit, chosen: list, first: bool) -> list[int]:
        """The candidates that join ``chosen`` in one forward step (none: stop)."""
        rest = [q for q in range(k) if q not in chosen]
        if not rest:
            return []
        if first:  # the Holm-adjusted first round
            single = {q: u.first.get(q) for q in rest}
        else:
            single = {q: test(u, chosen, u.S[:, q]) for q in rest}
        sig = {q: t for q, t in single.items() if significant(t)}
        if sig:
            return [best(sig)]
        if len(rest) < 2:
            return []
        # only now the joint test (a large table, often a Monte Carlo one: not in the first round)
        joint = test(u, chosen, column_ids(u.S, rest, sizes))
        if not significant(joint):
            return []
        pairs = {}
        for i, q1 in enumerate(rest):
            for q2 in rest[i + 1 :]:
                t = test(u, chosen, column_ids(u.S, [q1, q2], sizes))
                if significant(t):
                    pairs[(q1, q2)] = t
        if pairs:
            return list(best(pairs))
        return [q for q in rest if len(np.unique(u.S[:, q])) > 1]

    for res, u in zip(results, units):
        chosen: list[int] = []
        final: dict[int, _Test | None] = {}
        first = True
        for _ in range(2 * k + 2):
            added = forward(u, chosen, first)
            first = False
            if not added:
                break
            chosen += added
            # backward: drop the parent least significant given the others, while one is not
            while chosen:
                final = {p: test(u, [c for c in chosen if c != p], u.S[:, p]) for p in chosen}
                weak = [p for p in chosen if not significant(final[p])]
                if not weak:
                    break
                drop = max(weak, key=lambda p: (1.0 if final[p] is None else final[p].p_value, p))
                chosen.remove(drop)
        res.parents = sorted(chosen)
        if set(final) != set(chosen):
            final = {p: test(u, [c for c in chosen if c != p], u.S[:, p]) for p in chosen}
        for p in res.parents:
            t = final[p]
            rest = [c for c in res.parents if c != p]
            res.evidence.append(
                _Evidence(
                    p,
                    "learned",
                    t.method,
                    f"{t.method} test given {_names(ctx, rest)}: G = {t.statistic:.4g}, "
                    f"{t.p_text()} ({p_text(t.adjusted, t.p_is_bound, 'Bonferroni-adjusted')}, "
                    f"alpha {ctx.alpha})",
                    _varying_rows(u.S, rest, p, sizes),
                    statistic=t.statistic,
                    p_value=t.p_value,
                    adjusted_p_value=t.adjusted,
                    p_value_is_bound=t.p_is_bound,
                )
            )
        res.absent_tests = {
            q: test(u, res.parents, u.S[:, q]) for q in range(k) if q not in res.parents
        }


def _names(ctx: _Context, cols) -> str:
    return ", ".join(ctx.model.variable_names[c] for c in cols) or "nothing"


# ---------------------------------------------------------------------------
# Score-based: pgmpy hill climbing on the two-slice data of one action
# ---------------------------------------------------------------------------


def _score_search(ctx: _Context, results: list[_NodeSearch], score: str) -> None:
    """pgmpy's :class:`~pgmpy.causal_discovery.HillClimbSearch` per action, DBN edges only."""
    import pandas as pd
    from pgmpy.causal_discovery import ExpertKnowledge, HillClimbSearch
    from pgmpy.structure_score import BIC, BDeu

    model = ctx.model
    k = model.n_variables
    names = model.variable_names
    by_action: dict[int, list[_NodeSearch]] = {}
    for res in results:
        by_action.setdefault(res.action, []).append(res)
    cur = [f"0:{i}" for i in range(k)]
    for group in by_action.values():
        rows = group[0].rows
        if len(rows) < 2:  # pgmpy scores need two samples; fewer is no evidence (as none)
            continue
        S = ctx.data.states[rows]
        frame = {cur[i]: S[:, i] for i in range(k)}
        state_names = {cur[i]: list(range(model.variables[i].size)) for i in range(k)}
        nxt = {}
        for j, res in enumerate(group):
            col = f"1:{j}"
            nxt[col] = res
            frame[col] = res.node.out[rows]
            state_names[col] = list(range(len(res.node.labels)))
        df = pd.DataFrame(frame)
        scorer = (
            BIC(df, state_names=state_names)
            if score == "bic"
            else BDeu(df, state_names=state_names)
        )
        allowed = [(c, n) for c in cur for n in nxt]
        hc = HillClimbSearch(
            scoring_method=scorer,
            expert_knowledge=ExpertKnowledge(search_space=allowed),
            return_type="dag",
            show_progress=False,
        )
        hc.fit(df)
        g = hc.causal_graph_
        for col, res in nxt.items():
            res.parents = sorted(int(p.split(":")[1]) for p in g.predecessors(col))
            base = scorer.local_score(col, tuple(cur[p] for p in res.parents))
            for p in res.parents:
                rest = tuple(cur[c] for c in res.parents if c != p)
                gain = float(base - scorer.local_score(col, rest))
                res.evidence.append(
                    _Evidence(
                        p,
                        "learned",
                        score,
                        f"{score.upper()} gain {gain:.4g} over the parents without {names[p]}",
                        _varying_rows(S, [c for c in res.parents if c != p], p, model.sizes),
                        score_gain=gain,
                    )
                )
            res.absent_gains = {
                q: float(
                    scorer.local_score(col, tuple(cur[c] for c in sorted(res.parents + [q]))) - base
                )
                for q in range(k)
                if q not in res.parents
            }
