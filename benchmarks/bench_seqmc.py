"""Benchmark: sequential Monte Carlo (one stream per test) against the shared-stream full test.

Two parts, both comparing ``factored_reco.consistency._statistics.SEQUENTIAL`` off
(every Monte Carlo test draws all ``n_resamples`` tables from one stream shared
by every test) and on (each test its own stream, Besag & Clifford's sequential
stop):

- ``verdicts``: the verdicts of ``check_consistency`` (per abstraction, and the
  DBN violations) over seeds 0-9 on taxi, taxi_rainy, hazard_grid and
  gymnasium's FrozenLake-v1 8x8 (slippery) must be equal; the whole reports
  without p-values and resample counts are compared too, and told;
- ``timing``: ``check_consistency`` on stochastic grid taxi (10^7 states, as
  ``bench_recovery.pipeline`` builds it) at the given trajectory counts.

Run: ``python benchmarks/bench_seqmc.py verdicts`` or
``python benchmarks/bench_seqmc.py timing 300 1000`` (``timing-new`` or
``timing-old`` for one of the two).
"""

from __future__ import annotations

import gc
import sys
import time
import warnings

from factored_reco import FactoredModel, check_consistency
from factored_reco.consistency import _statistics as _stats
from factored_reco.data.collection import collect

_NUMBERS = {"p_value", "adjusted_p_value", "resamples", "settings"}


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in _NUMBERS}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _dbn(report) -> list:
    """The DBN violations found: (action, node, variable, parent, test)."""
    return [(v.action, v.node, v.variable, v.parent, v.test) for v in report.dbn_violations]


def frozen_lake_8x8() -> FactoredModel:
    """gymnasium's FrozenLake-v1 8x8, slippery, with the hand-worked DBN of the 4x4 test model."""
    return FactoredModel.from_dict(
        {
            "model": {
                "name": "frozen_lake_8x8",
                "env": "FrozenLake-v1",
                "env_kwargs": {"map_name": "8x8", "is_slippery": True},
            },
            "variables": {"row": {"size": 8}, "col": {"size": 8}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "dbn": {
                "default": {"row": ["row"], "col": ["col"]},
                "reward": ["row", "col"],
                "terminal": ["row", "col"],
                "failure": ["row", "col"],
            },
            "abstractions": {"row": ["row"], "col": ["col"], "cell": ["row", "col"]},
        }
    )


def _check(model, data, seed, sequential: bool):
    _stats.SEQUENTIAL = sequential
    try:
        t0 = time.perf_counter()
        r = check_consistency(model, data, seed=seed, warn=False)
        return r, time.perf_counter() - t0
    finally:
        _stats.SEQUENTIAL = True


def verdicts() -> int:
    cases = [
        ("taxi", 50),
        ("taxi_rainy", 50),
        ("taxi_rainy", 300),
        ("hazard_grid", 50),
        ("hazard_grid", 300),
        ("frozen_lake_8x8", 50),
        ("frozen_lake_8x8", 500),
    ]
    lake = frozen_lake_8x8()
    differ, verdicts_differ, runs, t_old, t_new = 0, 0, 0, 0.0, 0.0
    for name, n in cases:
        model = lake if name == "frozen_lake_8x8" else name
        for seed in range(10):
            data = collect(model, n, seed=seed, warn=False)
            old, a = _check(model, data, seed, False)
            new, b = _check(model, data, seed, True)
            t_old, t_new, runs = t_old + a, t_new + b, runs + 1
            same = _strip(old.to_dict()) == _strip(new.to_dict())
            verdict = [(c.name, c.verdict) for c in old], [(c.name, c.verdict) for c in new]
            if not same:
                differ += 1
            if verdict[0] != verdict[1] or _dbn(old) != _dbn(new):
                verdicts_differ += 1
            print(
                f"{name:16s} n={n:4d} seed={seed} transitions={len(data):7,d} "
                f"old {a:6.2f} s new {b:6.2f} s  reports equal: {same}"
                + ("" if same else f"  verdicts {verdict}"),
                flush=True,
            )
    print(
        f"{runs} runs, {verdicts_differ} with different verdicts, {differ} with a different report "
        f"(p-values and resample counts aside); check time old {t_old:.1f} s, new {t_new:.1f} s"
    )
    return 1 if verdicts_differ else 0


def timing(trajectories, modes=(True, False)) -> int:
    sys.path.insert(0, "benchmarks")
    from bench_recovery import SIZES

    from factored_reco.data.collection import collect_grid_taxi
    from factored_reco.envs.grid_taxi import GridTaxi

    W, H, P, G = SIZES[10**7]
    taxi = GridTaxi.random(W, H, P, G, slip=0.2, seed=0)
    model = taxi.model()
    for n_traj in trajectories:
        data = collect_grid_taxi(taxi, n_traj, seed=1)
        for sequential in modes:
            gc.collect()
            r, t = _check(model, data, 0, sequential)
            tests = [c.tests for c in r]
            print(
                f"grid taxi 10^7 slip 0.2, {n_traj} trajectories, {len(data):,} transitions: "
                f"check {'sequential' if sequential else 'shared-stream full'} {t:.1f} s "
                f"(tests {sum(tests)}, verdicts {[(c.name, c.verdict) for c in r]})",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    warnings.simplefilter("ignore")
    if sys.argv[1] == "verdicts":
        sys.exit(verdicts())
    modes = {"timing": (True, False), "timing-new": (True,), "timing-old": (False,)}[sys.argv[1]]
    sys.exit(timing([int(x) for x in sys.argv[2:]], modes))
