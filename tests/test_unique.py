"""factored_reco._unique against numpy: the same values, inverse, counts and order, on every path."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import _unique
from factored_reco._unique import runs, stable_argsort, unique

DTYPES = [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint32, np.uint64]


def _arrays():
    rng = np.random.default_rng(0)
    yield np.array([], dtype=np.int64)
    yield np.array([7])
    yield np.array([2**63 - 1, -(2**63), 0, 2**63 - 1])  # the extremes of int64: sorted path
    yield np.array([2**64 - 1, 0, 2**64 - 1], dtype=np.uint64)
    for dtype in DTYPES:
        info = np.iinfo(dtype)
        for hi in (3, min(1000, int(info.max)), int(info.max)):
            lo = max(int(info.min), -hi)
            yield rng.integers(lo, hi, size=500, dtype=dtype, endpoint=True)
    yield rng.integers(0, 50, size=(30, 4))  # 2-D: flattened, the inverse keeps the shape
    yield rng.integers(-(10**12), 10**12, size=2000)  # a wide range: the sorting path
    yield np.array([0.5, 0.5, -1.0])  # not integers: numpy itself
    yield np.array([True, False, True])


@pytest.mark.parametrize("x", list(_arrays()), ids=lambda x: f"{x.dtype}-{x.shape}")
@pytest.mark.parametrize("inverse", [False, True])
@pytest.mark.parametrize("counts", [False, True])
def test_unique_equals_numpy(x, inverse, counts):
    want = np.unique(x, return_inverse=inverse, return_counts=counts)
    got = unique(x, return_inverse=inverse, return_counts=counts)
    want = want if isinstance(want, tuple) else (want,)
    got = got if isinstance(got, tuple) else (got,)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def test_both_paths_are_taken(monkeypatch):
    """The counting path and the sorting path agree on the same data (the threshold moved)."""
    x = np.random.default_rng(1).integers(0, 10**6, size=3000)
    dense = unique(x, return_inverse=True, return_counts=True)
    monkeypatch.setattr(_unique, "_DENSE_MIN", 0)
    monkeypatch.setattr(_unique, "_DENSE_FACTOR", 0)
    sorted_ = unique(x, return_inverse=True, return_counts=True)
    for a, b in zip(dense, sorted_):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("hi", [1, 5, 10**6, 2**62])
def test_stable_argsort_equals_numpy(hi):
    x = np.random.default_rng(2).integers(0, hi, size=4000, endpoint=True)
    np.testing.assert_array_equal(stable_argsort(x), np.argsort(x, kind="stable"))


def test_stable_argsort_of_large_unsigned_values():
    x = np.array([2**64 - 1, 2**64 - 3, 2**64 - 1, 5], dtype=np.uint64)
    np.testing.assert_array_equal(stable_argsort(x), np.argsort(x, kind="stable"))
    y = np.array([3, -2, 3, 0], dtype=np.int8)
    np.testing.assert_array_equal(stable_argsort(y), np.argsort(y, kind="stable"))


def test_runs_equal_unique_with_index():
    x = np.sort(np.random.default_rng(3).integers(0, 30, size=300))
    v, first, n = runs(x)
    wv, wfirst, wn = np.unique(x, return_index=True, return_counts=True)
    for a, b in ((v, wv), (first, wfirst), (n, wn)):
        np.testing.assert_array_equal(a, b)
    assert [len(a) for a in runs(np.array([], dtype=np.int64))] == [0, 0, 0]


def test_unique_triples_equal_numpy_rows():
    """The consistency check's triple grouping (codes or ranks) equals np.unique(axis=0)."""
    from factored_reco.consistency._statistics import _unique_triples

    rng = np.random.default_rng(4)
    for _ in range(100):
        n = int(rng.integers(1, 300))
        his = [int(rng.choice([2, 5, 1000, 10**9, 2**40])) for _ in range(3)]
        s, r, c = (rng.integers(-(h // 3) if h < 2**40 else 0, h, n) for h in his)
        got, counts = _unique_triples(s, r, c)
        want, wcounts = np.unique(np.stack([s, r, c], 1), axis=0, return_counts=True)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(counts, wcounts)


def test_multi_outcome_groups_brute_force():
    """Keys with two or more distinct outcomes, against a dictionary, on small and huge keys."""
    from factored_reco.consistency._statistics import _multi_outcome_groups

    rng = np.random.default_rng(5)
    for hi in (4, 10**6, 2**61):
        keys = rng.integers(0, hi, 400)
        keys[::3] = keys[0]
        outcome = rng.integers(0, 3, 400)
        seen: dict = {}
        for k, o in zip(keys.tolist(), outcome.tolist()):
            seen.setdefault(k, set()).add(o)
        want = sorted(k for k, v in seen.items() if len(v) >= 2)
        assert _multi_outcome_groups(keys, outcome).tolist() == want


def _lake_with_a_wrong_dbn():
    """gymnasium's FrozenLake-v1 8x8, slippery, declaring that episodes end by the column only."""
    from factored_reco import FactoredModel

    return FactoredModel.from_dict(
        {
            "model": {
                "name": "lake_8x8_wrong_ends",
                "env": "FrozenLake-v1",
                "env_kwargs": {"map_name": "8x8", "is_slippery": True},
            },
            "variables": {"row": {"size": 8}, "col": {"size": 8}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "dbn": {
                "default": {"row": ["row"], "col": ["row", "col"]},
                "terminal": ["col"],
                "failure": ["col"],
            },
            "abstractions": {"row": ["row"], "col": ["col"]},
        }
    )


def test_the_check_report_is_the_same_with_numpy_grouping(monkeypatch):
    """The speed-up changes no report: the check with numpy's own unique / stable argsort, and
    with the sorting path forced, gives the same JSON (a slippery domain with Monte Carlo
    tests, DBN violations and unsafe abstractions, so every grouping is used)."""
    import importlib

    from factored_reco import check_consistency
    from factored_reco.data.collection import collect

    model = _lake_with_a_wrong_dbn()
    data = collect(model, 30, seed=1)
    fast = check_consistency(model, data, seed=0, warn=False)
    assert fast.dbn_violations and any(v.test == "monte-carlo" for v in fast.dbn_violations)
    want = fast.to_json()
    with monkeypatch.context() as mp:  # the counting and sorting paths of _unique itself
        mp.setattr(_unique, "_DENSE_MIN", 0)
        mp.setattr(_unique, "_DENSE_FACTOR", 0)
        assert check_consistency(model, data, seed=0, warn=False).to_json() == want
    with monkeypatch.context() as mp:  # numpy's own functions everywhere they are used
        for name in (
            "factored_reco.data.dataset",
            "factored_reco.recovery.mdp",
            "factored_reco.consistency._report",
            "factored_reco.consistency._empirical",
            "factored_reco.consistency._statistics",
            "factored_reco.consistency._episode_ends",
        ):
            module = importlib.import_module(name)
            mp.setattr(module, "unique", np.unique, raising=False)
            mp.setattr(
                module, "stable_argsort", lambda x: np.argsort(x, kind="stable"), raising=False
            )
            mp.setattr(
                module,
                "runs",
                lambda x: np.unique(x, return_index=True, return_counts=True),
                raising=False,
            )
        assert check_consistency(model, data, seed=0, warn=False).to_json() == want
