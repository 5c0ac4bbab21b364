"""Sequential Monte Carlo tests (Besag & Clifford 1991) with one random stream per test."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import random_table

from factored_reco.consistency import _statistics as _stats
from factored_reco.consistency._statistics import _stop_count, _Streams, _Test

ROW, COL = np.array([6, 9, 15]), np.array([5, 10, 7, 8])  # a sparse 3 x 4 table: Monte Carlo


def _null_tables(seed: int, k: int = 3) -> list[np.ndarray]:
    """``k`` tables drawn with the margins fixed: the exact (conditional) null of the test."""
    rng = np.random.default_rng(seed)
    return [random_table(ROW, COL).rvs(random_state=rng) for _ in range(k)]


def _run(tables, n, entropy=0, alpha=0.05):
    return _Test([t.copy() for t in tables]).run(_Streams(entropy, alpha), n)


def test_the_sequential_p_value_is_valid_under_the_null():
    """P(p <= x) <= x (up to binomial error) for the sequential p-value on null tables."""
    n, reps = 199, 400
    ps = np.array([_run(_null_tables(s), n, entropy=s).p_value for s in range(reps)])
    assert any(_run(_null_tables(s), n, entropy=s).stopped for s in range(20))
    for x in (0.05, 0.1, 0.2, 0.5):
        bound = x * reps + 3 * math.sqrt(reps * x * (1 - x))
        assert np.count_nonzero(ps <= x) <= bound, (x, np.count_nonzero(ps <= x))
    # and it is not degenerate: null p-values spread over (0, 1]
    assert np.count_nonzero(ps <= 0.5) >= 0.3 * reps


def test_a_test_that_does_not_stop_has_the_full_monte_carlo_p_value(monkeypatch):
    """A dependence strong enough never to reach h extremes: every draw made, the same p-value."""
    tables = [np.array([[6, 0, 0, 0], [0, 8, 1, 0], [0, 2, 6, 7]]) for _ in range(2)]
    seq = _run(tables, 999)
    assert seq.method == "monte-carlo" and not seq.stopped and seq.resamples == 999
    monkeypatch.setattr(_stats, "_stop_count", lambda alpha, n: math.inf)
    full = _run(tables, 999)
    assert full.p_value == seq.p_value == (1 + full.exceed) / 1000


def test_stopping_early_never_changes_the_verdict_at_alpha(monkeypatch):
    """Stopped after h extremes: the full test's p-value would have been above alpha too."""
    stopped = [s for s in range(30) if _run(_null_tables(s), 999, entropy=s).stopped]
    assert len(stopped) > 20
    for s in stopped:
        seq = _run(_null_tables(s), 999, entropy=s)
        assert seq.resamples < 999 and seq.p_value == _stop_count(0.05, 999) / seq.resamples
        monkeypatch.setattr(_stats, "_stop_count", lambda alpha, n: math.inf)
        full = _run(_null_tables(s), 999, entropy=s)
        monkeypatch.undo()
        assert seq.p_value > 0.05 and full.p_value > 0.05, s
        assert full.exceed >= seq.exceed


def test_a_test_p_value_does_not_depend_on_the_tests_before_it():
    streams = _Streams(7, 0.01)
    alone = _Test(_null_tables(1)).run(streams, 1999).p_value
    for s in range(3):
        _Test(_null_tables(10 + s)).run(streams, 1999)
    assert _Test(_null_tables(1)).run(streams, 1999).p_value == alone
    # another seed, another stream
    assert _Test(_null_tables(1)).run(_Streams(8, 0.01), 1999).resamples > 0


@pytest.mark.parametrize("sequential", [True, False])
def test_the_switch_selects_the_randomness(monkeypatch, sequential):
    monkeypatch.setattr(_stats, "SEQUENTIAL", sequential)
    ctx = SimpleNamespace(rng=np.random.default_rng(0), alpha=0.01)
    got = _stats._mc_rng(ctx)
    assert isinstance(got, _Streams) if sequential else got is ctx.rng
    if sequential:
        assert _stats._mc_rng(ctx) is got  # one entropy per check
