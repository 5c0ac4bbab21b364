"""Fuzzing continuous data: values at float32 bounds, and verdicts the data cannot support.

- Bounds: random continuous models (bounds that float32 cannot represent,
  such as ``-1.2``) get values a few float32 steps around each bound. A data
  set built from arrays, the same data read from CSV, and ``collect``'s
  observation mapping must take the same decision: within the documented
  tolerance (``max(1e-6 * range, two float32 steps)``) the value is the bound,
  farther out it is refused naming the row and variable.
- Power: synthetic tasks whose dropped variable follows the kept one, or never
  moves, must give "no verdict" (never "no contradiction"); where it varies on
  its own, a planted dependence is a violation and an honest abstraction is not.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel
from factored_reco.exceptions import DatasetError
from tests.fuzzkit import SEED, Tally


def _tolerance(low: float, high: float) -> float:
    """The documented rule, computed apart from the library."""
    ulp = max(abs(np.spacing(np.float32(low))), abs(np.spacing(np.float32(high))))
    return max(1e-6 * (high - low), 2.0 * float(ulp))


def _model(bounds) -> FactoredModel:
    names = [f"v{i}" for i in range(len(bounds))]
    return FactoredModel.from_dict(
        {
            "model": {"name": "bounds"},
            "variables": {n: {"low": lo, "high": hi} for n, (lo, hi) in zip(names, bounds)},
            "actions": {"names": ["a", "b"]},
            "dbn": {"default": {n: [n] for n in names}},
        }
    )


def _fuzz_bounds(n: int, seed: int) -> Tally:
    from factored_reco.continuous.collect import _map_obs
    from factored_reco.data._arrays import bound_tolerance

    tally = Tally("continuous data at float32 bounds", seed)
    rng = np.random.default_rng(seed)
    choices = [-1.2, 0.6, -0.07, 0.07, 1e-3, -4 * np.pi, 9 * np.pi, 0.0, 1.0, 1e6, -2.4, 0.1]
    for k in range(n):
        lo, hi = sorted(rng.choice(choices, size=2, replace=False).tolist())
        model = _model([(lo, hi), (0.0, 1.0)])
        bound = hi if rng.random() < 0.5 else lo
        steps = float(rng.choice([0.0, 0.5, 1.0, 2.0, 3.0, 10.0, 1e3]))
        sign = 1.0 if bound == hi else -1.0
        if rng.random() < 0.3:
            value = float(np.float32(bound))  # what a float32 observation space returns
        else:
            value = bound + sign * steps * float(abs(np.spacing(np.float32(bound))))
        tol = _tolerance(lo, hi)
        inside = lo - tol <= value <= hi + tol
        want = min(max(value, lo), hi)
        case = f"bounds seed={seed} case={k}: [{lo}, {hi}] value {value!r}"
        decisions = {}
        for surface in ("arrays", "csv", "collect"):
            try:
                if surface == "arrays":
                    d = Dataset(model, [[value, 0.5]], [0], [[want, 0.5]])
                    got = float(d.states[0, 0])
                elif surface == "csv":
                    text = f"v0,v1,action_index,next_v0,next_v1\n{value!r},0.5,0,{want!r},0.5\n"
                    got = float(Dataset.from_csv(text, model, source="b.csv").states[0, 0])
                else:
                    clipped = np.zeros(2, dtype=np.int64)
                    tol_lib = bound_tolerance(model)
                    got = float(_map_obs(model, [value, 0.5], tol_lib, clipped, "env")[0])
                decisions[surface] = got
            except DatasetError as exc:
                named = "v0" in str(exc)
                decisions[surface] = "refused" if named else f"unnamed: {exc}"
            except Exception as exc:
                decisions[surface] = f"{type(exc).__name__}: {exc}"
        expected = want if inside else "refused"
        if any(isinstance(v, str) and v != "refused" for v in decisions.values()):
            tally.add("traceback", case, str(decisions))
        elif all(v == expected for v in decisions.values()):
            tally.add("right answer" if inside else "clean error", case)
        else:
            tally.add("wrong answer", case, f"{decisions} (expected {expected!r}, tol {tol:.3g})")
    return tally


def test_fuzz_float32_bounds():
    _fuzz_bounds(300, SEED).check(at_least={"clean error": 15, "right answer": 60})


@pytest.mark.slow
def test_fuzz_float32_bounds_many():
    _fuzz_bounds(5000, SEED + 1000).check()


def test_data_recorded_from_a_float32_observation_space_loads(tmp_path):
    """A data set recorded straight from gymnasium's MountainCar (float32) was refused at
    ``-1.2000000476837158``, although collect clips the same value."""
    import gymnasium as gym

    from factored_reco import load_model

    env = gym.make("MountainCar-v0")
    low = env.observation_space.low.astype(np.float64)
    assert low[0] == float(np.float32(-1.2)) != -1.2
    states = np.array([low, [0.0, 0.0]])
    data = Dataset(load_model("mountain_car"), states, [0, 1], states[::-1])
    assert data.states[0, 0] == -1.2 and data.next_states[1, 0] == -1.2
    back = Dataset.load(data.save(tmp_path / "mc.csv"), "mountain_car")
    np.testing.assert_array_equal(back.states, data.states)


# ---------------------------------------------------------------- verdicts without power


def _power_data(model, rng, scenario: str, planted: bool, n_episodes: int = 40, steps: int = 10):
    S, A, S2, E = [], [], [], []
    for e in range(n_episodes):
        s = rng.random(2)
        if scenario == "follows":
            s[1] = s[0]
        elif scenario == "constant":
            s[1] = 0.3
        for _ in range(steps):
            a = int(rng.integers(2))
            nxt = s.copy()
            step = 0.04 * (1 if a == 0 else -1) + rng.normal(0, 0.01)
            if planted:
                step += 0.2 * (s[1] - 0.5)
            nxt[0] = np.clip(s[0] + step, 0.0, 1.0)
            if scenario == "follows":
                nxt[1] = nxt[0]
            S.append(s), A.append(a), S2.append(nxt), E.append(e)
            s = nxt
    return Dataset(model, np.array(S), np.array(A), np.array(S2), episode=np.array(E))


def _fuzz_power(n: int, seed: int) -> Tally:
    from factored_reco.continuous.consistency import check_continuous_consistency

    tally = Tally("continuous verdicts without power", seed)
    rng = np.random.default_rng(seed)
    model = FactoredModel.from_dict(
        {
            "model": {"name": "pair"},
            "variables": {v: {"low": 0.0, "high": 1.0} for v in ("a", "c")},
            "actions": {"names": ["up", "down"]},
            "dbn": {"default": {"a": ["a", "c"], "c": ["c"]}},
            "abstractions": {"a": ["a"]},
        }
    )
    for k in range(n):
        scenario = ["follows", "constant", "independent"][k % 3]
        planted = bool(rng.random() < 0.5)
        data = _power_data(model, rng, scenario, planted)
        chk = check_continuous_consistency(model, data, warn=False)["a"]
        verdicts = {t["verdict"] for t in chk.empirical_tests}
        case = f"power seed={seed} case={k}: {scenario}, planted={planted}: {sorted(verdicts)}"
        if scenario in ("follows", "constant"):
            ok = verdicts == {"no verdict"} and chk.empirically_consistent is None
            tally.add("clean error" if ok else "wrong answer", case)
        elif planted:
            tally.add("right answer" if "violation" in verdicts else "wrong answer", case)
        else:
            tally.add("right answer" if verdicts == {"no contradiction"} else "wrong answer", case)
    return tally


def test_fuzz_verdicts_without_power():
    _fuzz_power(9, SEED).check(at_least={"clean error": 5, "right answer": 2})


@pytest.mark.slow
def test_fuzz_verdicts_without_power_many():
    _fuzz_power(120, SEED + 1000).check()
