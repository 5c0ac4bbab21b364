"""Homogeneity tests on contingency tables: the G statistic, its p-value, Holm's correction, forward selection.

- the tables: one per stratum where both the row and the column value vary
  (:func:`_strata_tables`, from 1-D sorts of int64 codes, :func:`_pair_codes`);
- one test (:class:`_Test`): the G statistic (log-likelihood ratio) summed
  over independent tables, with the chi-square p-value when every expected
  count is at least 5 and otherwise a Monte Carlo conditional test (tables
  with the observed margins drawn as ``scipy.stats.random_table`` draws them,
  :func:`_table_sampler`), sequential with one stream per test
  (``SEQUENTIAL``, :class:`_Streams`, :func:`_stop_count`);
- a family of tests: Holm's step-down adjustment (:func:`_holm`), Monte Carlo
  tests redrawn where they could be rejected (:func:`_decide`), and forward
  selection of the variables an outcome depends on (:class:`_Unit`).

The checks of :mod:`factored_reco.consistency._empirical`,
:mod:`factored_reco.consistency._episode_ends` and :func:`factored_reco.learn.learner.learn_dbn`
run these; the ``ctx`` they pass is a
:class:`~factored_reco.consistency._empirical._Context` (its random generator,
``alpha``, ``min_count``, ``n_resamples``, ``split`` and model). The method is
described in the docstring of :mod:`factored_reco.consistency`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from factored_reco._unique import unique
from factored_reco.model.space import column_ids

_MC_CHUNK = 20_000  # Monte Carlo tables drawn at once
_MAX_RESAMPLES = 200_000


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
        minor = unique(minor, return_inverse=True)[1].ravel().astype(np.int64)
        radix = int(minor.max()) + 1
    return major * radix + minor, radix


def _multi_outcome_groups(keys: np.ndarray, outcome: np.ndarray) -> np.ndarray:
    """The distinct ``keys`` (sorted) under which two or more distinct ``outcome`` values occur.

    >>> _multi_outcome_groups(np.array([3, 3, 1, 1, 2]), np.array([0, 1, 4, 4, 0])).tolist()
    [3]
    """
    keys = np.asarray(keys, dtype=np.int64)
    outcome = np.asarray(outcome, dtype=np.int64)
    if len(keys) == 0:
        return keys.copy()
    if int(keys.min()) >= 0 and (int(keys.max()) + 1) * (int(outcome.max()) + 1) < 2**62:
        ku, ki = None, keys  # the keys themselves are the major digit: no ranking pass
    else:
        ku, ki = unique(keys, return_inverse=True)
    codes, radix = _pair_codes(ki.ravel(), outcome)
    g = unique(codes) // radix
    multi = unique(g[1:][g[1:] == g[:-1]])
    return multi if ku is None else ku[multi]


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


def _table_sampler(row: np.ndarray, col: np.ndarray, n: int | None = None):
    """``draw(size, rng)``: random tables with these margins, as ``scipy.stats.random_table``.

    The same draws as ``random_table(row, col).rvs(size=size, random_state=rng)``
    (scipy's own method choice and generator, called directly: the
    per-call argument checks cost more than small tables take to draw).
    ``n`` is the table's total when the caller knows it. The draws come as
    ``(size, rows * columns)``.
    """
    r = np.asarray(row, dtype=np.int64)
    c = np.asarray(col, dtype=np.int64)
    rcont = _rcont_module()
    if rcont is None:  # another scipy: the public sampler
        from scipy.stats import random_table

        dist = random_table(r, c)
        return lambda size, rng: dist.rvs(size=size, random_state=rng).reshape(size, -1)
    n = int(r.sum()) if n is None else n
    # scipy's rule (random_table_gen._rvs_select): Patefield when n > log(n + 1) * cells
    cells = len(r) * len(c)
    fast = rcont.rvs_rcont2 if n > math.log(n + 1) * cells else rcont.rvs_rcont1
    return lambda size, rng: fast(r, c, n, size, rng).reshape(size, cells)


_RCONT = []


def _rcont_module():
    """scipy's private table samplers (``scipy.stats._rcont``), or None in a scipy without them."""
    if not _RCONT:
        try:
            from scipy.stats import _rcont

            _RCONT.append(_rcont if hasattr(_rcont, "rvs_rcont2") else None)
        except ImportError:
            _RCONT.append(None)
    return _RCONT[0]


def _table_summaries(tables: list) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """``(margins, G, smallest expected count, total)`` of each table, vectorized over tables of one shape.

    >>> m, g, e, n = _table_summaries([np.array([[2, 0], [1, 3]]), np.array([[1, 1, 2], [2, 2, 0]])])
    >>> [r.tolist() for r, _ in m], bool(np.isclose(g[0], _g_statistic(np.array([[2, 0], [1, 3]]),
    ...     np.array([2, 4]), np.array([3, 3])))), e.round(2).tolist()
    ([[2, 4], [4, 4]], True, [1.0, 1.0])
    >>> n.tolist()
    [6, 8]
    """
    k = len(tables)
    margins: list = [None] * k
    totals = np.zeros(k, dtype=np.int64)
    g = np.zeros(k)
    emin = np.zeros(k)
    groups: dict = {}
    for i, t in enumerate(tables):
        groups.setdefault(t.shape, []).append(i)
    for idx in groups.values():
        T = np.stack([tables[i] for i in idx])
        R, C = T.sum(axis=2), T.sum(axis=1)
        n = R.sum(axis=1)
        E = R[:, :, None] * C[:, None, :] / n[:, None, None]
        Tf = T.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(Tf > 0, Tf * np.log(Tf / E), 0.0)
        g[idx] = 2.0 * terms.sum(axis=(1, 2))
        emin[idx] = E.min(axis=(1, 2))
        totals[idx] = n
        for j, i in enumerate(idx):
            margins[i] = (R[j], C[j])
    return margins, g, emin, totals


@dataclass
class _Test:
    """One homogeneity test: the sum of G statistics over independent tables."""

    tables: list
    #: The tables have no empty row or column and at least 2 of each (as :func:`_strata_tables` makes them).
    reduced: bool = False
    statistic: float = 0.0
    p_value: float = 1.0
    method: str = "none"
    resamples: int = 0
    adjusted: float = 1.0
    # chi-square approximation, to rank tests tied at the Monte Carlo floor
    asymptotic_p: float = 1.0

    #: Observations over the tables, and per table (set by :meth:`run`).
    _n: int | None = None
    _totals: list = field(default_factory=list)

    @property
    def n(self) -> int:
        if self._n is None:
            self._n = int(sum(t.sum() for t in self.tables))
        return self._n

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

        if not self.reduced:
            self.tables = [
                t for t in (_reduce_table(np.asarray(t)) for t in self.tables) if t is not None
            ]
        if not self.tables:
            self.statistic, self.p_value, self.method = 0.0, 1.0, "none"
            return self
        margins, g, expected, totals = _table_summaries(self.tables)
        self._n = int(totals.sum())
        self._totals = totals.tolist()
        self.statistic = float(sum(g.tolist()))
        expected = expected.tolist()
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
        """Draw up to ``n_resamples`` table sets (the sparse tables only with ``split``); set the p-value.

        With the margins fixed, a table's G is ``2 (sum t log t - const)`` with
        ``const`` the same for every draw (:func:`_g_null`), so the draws are
        compared with the observed tables by ``sum t log t`` alone, a table
        look-up summed by one matrix product per table.

        ``rng`` is a generator (every draw from it, in table order: the
        shared stream of ``SEQUENTIAL = False``) or a :class:`_Streams`: then
        the test draws from its own stream, in batches, and stops once the
        draws as extreme as the observed tables reach ``_stop_count`` (the
        sequential test of Besag & Clifford, 1991; the p-value at the stop
        is ``h / l``, ``l`` the draws made). Without a stop the p-value is
        ``(1 + k) / (1 + n)`` as before.
        """
        margins = margins or self.margins
        dense = set(self.dense)
        sparse = [i for i in range(len(margins)) if i not in dense]
        top = max((int(margins[i][0].sum()) for i in sparse), default=0)
        k = np.arange(top + 1, dtype=np.float64)
        xlogx = k * np.log(np.maximum(k, 1.0))  # t log t of every count up to the largest n
        totals = self._totals if len(self._totals) == len(margins) else [None] * len(margins)
        draws = [_table_sampler(*margins[i], totals[i]) for i in sparse]
        ones_of: dict = {}  # one vector of ones per cell count
        ones = [
            ones_of.setdefault(m, np.ones(m))
            for m in (margins[i][0].size * margins[i][1].size for i in sparse)
        ]
        observed = sum(
            float(np.take(xlogx, self.tables[i].ravel()) @ o) for i, o in zip(sparse, ones)
        )
        tol = 1e-9 * max(1.0, self.statistic)
        if dense:
            from scipy.special import chdtrc

            # the sparse tables' observed G, computed as the statistic's terms are
            rest = self.statistic - sum(
                float(_g_statistic(self.tables[i], *margins[i])) for i in dense
            )

        def exceedances(null: np.ndarray) -> float:
            if dense:
                gap = self.statistic - tol - (2.0 * (null - observed) + rest)
                return float(chdtrc(self.dense_df, np.maximum(gap, 0.0)).sum())
            return float(np.count_nonzero(2.0 * (null - observed) >= -tol))

        if isinstance(rng, _Streams):
            gen, h = rng.generator(self.tables), _stop_count(rng.alpha, n_resamples)
            batches = _batches(n_resamples, h)
        else:
            gen, h = rng, math.inf
            batches = [
                (s, min(_MC_CHUNK, n_resamples - s)) for s in range(0, n_resamples, _MC_CHUNK)
            ]
        exceed, made, self.stopped = 0.0, 0, False
        if batches and not isinstance(rng, _Streams):
            # the shared stream: each table's draws together, as before the sequential test
            null = np.zeros(n_resamples)
            for draw, o in zip(draws, ones):
                for start, size in batches:
                    null[start : start + size] += np.take(xlogx, draw(size, gen)) @ o
            exceed, made = exceedances(null), n_resamples
        else:
            for _, size in batches:
                null = np.zeros(size)
                for draw, o in zip(draws, ones):
                    null += np.take(xlogx, draw(size, gen)) @ o
                e = exceedances(null)
                if exceed + e >= h:
                    # stop at the draw where the count reaches h
                    if dense:
                        gap = self.statistic - tol - (2.0 * (null - observed) + rest)
                        each = chdtrc(self.dense_df, np.maximum(gap, 0.0))
                    else:
                        each = (2.0 * (null - observed) >= -tol).astype(np.float64)
                    at = int(np.searchsorted(exceed + np.cumsum(each), h - 1e-12))
                    made += at + 1
                    exceed = float(exceed + each[: at + 1].sum())
                    self.stopped = made < n_resamples
                    break
                exceed += e
                made += size
        self.exceed = exceed
        if self.stopped:
            self.p_value = min(1.0, exceed / made)
        else:
            self.p_value = (1 + exceed) / (n_resamples + 1)
        self.method, self.resamples = "monte-carlo", made

    #: Draws as extreme as the observed tables (fractional with dense tables), and whether
    #: the sequential test stopped before ``n_resamples`` draws.
    exceed: float = 0.0
    stopped: bool = False

    @property
    def p_is_bound(self) -> bool:
        """Whether :attr:`p_value` is an upper bound, not an estimate.

        A Monte Carlo test none of whose tables (less than one, with dense
        tables) was as extreme as the data reports its floor ``(1 + e) / (1 +
        n)``: the p-value may be anything below it; more tables would only lower it.
        """
        return self.method == "monte-carlo" and not self.stopped and self.exceed < 1.0

    def p_text(self) -> str:
        """``p = 0.0123``, or ``p <= 1/6000`` for a bound (:func:`p_text`)."""
        return p_text(self.p_value, self.p_is_bound)


#: Monte Carlo tests: ``True``, each test draws from its own stream (from the
#: check's seed and the test's tables) and stops early (Besag & Clifford's
#: sequential test); ``False``, one stream shared by every test, every draw made.
SEQUENTIAL = True


def _stop_count(alpha: float, n_resamples: int) -> int:
    """Draws as extreme as the observed at which the sequential test stops (``h``).

    ``h = max(10, ceil(alpha (n + 1)))``: a test stopped within ``n`` draws has
    ``k >= h`` extremes among all ``n``, so its full Monte Carlo p-value
    ``(1 + k) / (n + 1)`` would have been above ``alpha`` too: stopping never
    changes a verdict at ``alpha`` or any stricter threshold (Holm, Bonferroni),
    and ``h >= 10`` keeps the p-value ``h / l`` at the stop within about a
    third of its value (Besag & Clifford 1991).

    >>> _stop_count(0.01, 1999), _stop_count(0.01, 200_000), _stop_count(0.05, 99)
    (20, 2001, 10)
    """
    return max(10, math.ceil(alpha * (n_resamples + 1) - 1e-9))


def _batches(n: int, first: int) -> list[tuple[int, int]]:
    """``(start, size)`` of the sequential test's batches: ``first``, twice that, ... up to ``n`` draws.

    The first batch is the stop count ``h``: no test can stop before ``h``
    draws, and a test that is clearly not significant stops within about
    ``h`` (nearly every draw is as extreme as the observed), so it draws
    little more than it needs.

    >>> _batches(1999, 20)
    [(0, 20), (20, 40), (60, 80), (140, 160), (300, 320), (620, 640), (1260, 739)]
    """
    out, start, size = [], 0, max(1, first)
    while start < n:
        size = min(size, n - start, _MC_CHUNK)
        out.append((start, size))
        start += size
        size *= 2
    return out


class _Streams:
    """One random stream per Monte Carlo test: from the check's entropy and the test's tables.

    A test's p-value depends only on the seed and its own tables, not on which
    tests ran before it; a test redrawn with more tables replays its stream
    and continues it (so it is the sequential test with the larger ``n``).
    """

    def __init__(self, entropy: int, alpha: float):
        self.entropy, self.alpha = int(entropy), float(alpha)

    def generator(self, tables) -> np.random.Generator:
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for t in tables:
            t = np.ascontiguousarray(t, dtype=np.int64)
            h.update(np.array(t.shape, dtype=np.int64).tobytes())
            h.update(t.tobytes())
        key = np.frombuffer(h.digest(), dtype=np.uint32).tolist()
        return np.random.default_rng(np.random.SeedSequence(self.entropy, spawn_key=key))


def _mc_rng(ctx):
    """The Monte Carlo randomness of ``ctx``: its :class:`_Streams` (``SEQUENTIAL``) or its generator."""
    if not SEQUENTIAL:
        return ctx.rng
    streams = ctx.__dict__.get("_mc_streams")
    if streams is None:
        streams = _Streams(int(ctx.rng.integers(2**63)), ctx.alpha)
        ctx.__dict__["_mc_streams"] = streams
    return streams


def p_text(p: float, bound: bool = False, name: str = "p") -> str:
    """A p-value for a report: ``p = 0.0123``; a bound as ``p <= 1/6000`` (``p <= 0.00065``).

    A bound that is the floor of a Monte Carlo test, ``1 / (1 + tables)``, is
    written as that fraction.

    Examples
    --------
    >>> p_text(0.01234), p_text(1 / 6000, bound=True), p_text(1.3 / 2000, bound=True)
    ('p = 0.0123', 'p <= 1/6000', 'p <= 0.00065')
    >>> p_text(0.003, bound=True, name="Holm-adjusted")
    'Holm-adjusted <= 0.003'
    """
    if not bound:
        return f"{name} = {p:.3g}" if name == "p" else f"{name} {p:.3g}"
    n = round(1.0 / p) if p > 0 else 0
    if n > 1 and abs(n * p - 1.0) < 1e-9:
        return f"{name} <= 1/{n}"
    return f"{name} <= {p:.3g}"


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


def _resamples_needed(ctx, m: int) -> int:
    """Monte Carlo tables that resolve Holm's (or Bonferroni's) threshold in a family of ``m`` tests."""
    return min(_MAX_RESAMPLES, max(ctx.n_resamples, math.ceil(20 * max(m, 1) / ctx.alpha)))


def _decide(tests: list[_Test], ctx) -> None:
    """Holm-adjust a family of tests; redraw Monte Carlo tests that could be rejected."""
    if not tests:
        return
    needed = _resamples_needed(ctx, len(tests))
    for t in tests:
        if t.method == "monte-carlo" and t.p_value <= ctx.alpha and t.resamples < needed:
            t._monte_carlo(_mc_rng(ctx), needed)
    adj = _holm(np.array([t.p_value for t in tests]))
    for t, a in zip(tests, adj):
        t.adjusted = float(a)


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

    def _test(self, ctx, held: list, codes: np.ndarray) -> _Test | None:
        tables = _strata_tables(column_ids(self.S, held, ctx.model.sizes), codes, self.out)
        if not tables:
            return None
        t = _Test(tables, reduced=True).run(_mc_rng(ctx), ctx.n_resamples, ctx.decisive, ctx.split)
        if t.n < ctx.min_count:
            self.no_verdict += 1
            return None
        return t

    def run_first(self, ctx) -> list[_Test]:
        cands = [(q, self.S[:, q]) for q in self.candidates]
        if self.joint and len(self.candidates) > 1:
            cands.append((None, column_ids(self.S, self.candidates, ctx.model.sizes)))
        for q, codes in cands:
            t = self._test(ctx, self.held, codes)
            if t is not None:
                self.first[q] = t
        return list(self.first.values())

    def select(self, ctx, m: int) -> list[tuple]:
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
                    t._monte_carlo(_mc_rng(ctx), needed)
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
    cols3 = [np.asarray(x, dtype=np.int64) for x in (strata, rows, cols)]
    lows = [int(x.min()) for x in cols3]
    spans = [int(x.max()) - lo + 1 for x, lo in zip(cols3, lows)]
    if spans[0] * spans[1] * spans[2] < 2**62:
        # mixed-radix codes of the triples themselves: one sort, decoded back
        codes = cols3[0] - lows[0]
        for x, lo, span in zip(cols3[1:], lows[1:], spans[1:]):
            codes = codes * span + (x - lo)
        codes, counts = unique(codes, return_counts=True)
        c = codes % spans[2] + lows[2]
        codes //= spans[2]
        r = codes % spans[1] + lows[1]
        codes //= spans[1]
        return np.stack([codes + lows[0], r, c], axis=1), counts
    su, si = unique(strata, return_inverse=True)
    ru, ri = unique(rows, return_inverse=True)
    cu, ci = unique(cols, return_inverse=True)
    si, ri, ci = (x.ravel().astype(np.int64) for x in (si, ri, ci))
    rc_u, rc = unique(ri * len(cu) + ci, return_inverse=True)
    codes, counts = unique(si * len(rc_u) + rc.ravel(), return_counts=True)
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
