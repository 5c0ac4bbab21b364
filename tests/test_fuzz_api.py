"""Fuzzing the Python API: one exception family at every public boundary.

- Every public callable of ``factored_reco`` (its ``__all__``) has a runner here
  that builds and uses it on a small valid input, or a reason it has none
  (:data:`NOT_FUZZED`); a new public name fails the test until it has one. Each
  numeric parameter of a runner's target (read from its signature, so a new
  parameter is fuzzed by default) gets hostile values one at a time. A text,
  NaN, infinity, a list or a boolean where a number belongs, and a fraction or
  ``10**30`` where an integer belongs, must raise a ``FactoredRecoError``
  (anything else escaping is a traceback; accepting it a wrong answer).
- :class:`~factored_reco.FactoredSpace` against a brute-force enumeration of
  every state: ids of valid states are exact, anything else (out of range,
  fractions, NaN, the wrong shape) is refused, never aliased.
- ``collect`` and ``Dataset.select`` with hostile counts, seeds, steps, masks.
- Continuous agent archives whose metadata was edited and re-signed:
  ``PersistenceError`` or a loaded agent, never another exception.
"""

from __future__ import annotations

import inspect
import itertools
import json
import math

import numpy as np
import pytest

import factored_reco as fr
from factored_reco import FactoredSpace
from factored_reco.exceptions import FactoredRecoError, PersistenceError
from tests.fuzzkit import SEED, Tally

#: Values that are never a number, for any numeric parameter.
NOT_A_NUMBER = ["3", float("nan"), float("inf"), [], True, {"x": 1}]
#: Values that are never an integer, for a parameter whose default is an int.
NOT_AN_INTEGER = [2.5, 10**30]
#: Values not judged (a sentinel somewhere, or a valid extreme): they must only not escape.
OTHER = [None, -1, 0, -1e-300, 1e308]


@pytest.fixture(scope="module")
def base(taxi_model, taxi_data):
    data = taxi_data.select(np.arange(120))
    return {"model": taxi_model, "data": data, "states": data.states[:5]}


def _runners(b):
    """Per public name: (the callable whose signature is fuzzed, a runner taking overrides)."""
    from factored_reco.envs.taxi import taxi_dynamics

    m, d, s = b["model"], b["data"], b["states"]
    mdp = fr.RecoveryMDP.build(m, d, "xy")
    return {
        "RecoAgent": (fr.RecoAgent, lambda **kw: fr.RecoAgent(m, d, ["xy"], **kw).act_batch(s)),
        "DynamicReco": (fr.DynamicReco, lambda **kw: fr.DynamicReco(m, d, **kw).act_batch(s)),
        "ImitationPolicy": (
            fr.ImitationPolicy,
            lambda **kw: fr.ImitationPolicy(**kw).fit(d).act_batch(s),
        ),
        "NearestNeighborPolicy": (
            fr.NearestNeighborPolicy,
            lambda **kw: fr.NearestNeighborPolicy(m, **kw).fit(d).act_batch(s),
        ),
        "FactoredBatchRL": (
            fr.FactoredBatchRL,
            lambda **kw: fr.FactoredBatchRL(m, **kw).fit(d).act_batch(s),
        ),
        "OptimalExpert": (
            fr.OptimalExpert,
            lambda **kw: fr.OptimalExpert(taxi_dynamics(), **kw).bind(m).act_batch(s),
        ),
        "RecoveryMDP": (mdp.solve, lambda **kw: mdp.solve(**kw).value(s)),
        "collect": (fr.collect, lambda **kw: fr.collect(m, **{"n_trajectories": 2, **kw})),
        "check_consistency": (
            fr.check_consistency,
            lambda **kw: fr.check_consistency(m, d, ["xy"], warn=False, **kw),
        ),
        "learn_dbn": (fr.learn_dbn, lambda **kw: fr.learn_dbn(m, d, **kw)),
        "check_policy": (
            fr.check_policy,
            lambda **kw: fr.check_policy(fr.ImitationPolicy(seed=0).fit(d), m, **kw),
        ),
        "value_iteration": (
            fr.value_iteration,
            lambda **kw: fr.value_iteration(mdp.transitions, **{"gamma": 0.9, **kw}),
        ),
        "WeightedL1": (
            fr.WeightedL1,
            lambda **kw: fr.WeightedL1(np.ones(2), **kw).fit(
                np.random.default_rng(0).random((20, 2))
            ),
        ),
        "NavigationExpert": (
            fr.NavigationExpert,
            lambda **kw: fr.NavigationExpert(**kw).act_batch(
                np.array([[10.0, 10.0, 0, 0, 55.0, 55.0]])
            ),
        ),
        "Variable": (fr.Variable, lambda **kw: fr.Variable("v", **{"low": 0.0, "high": 1.0, **kw})),
        "FailureRule": (
            fr.FailureRule,
            lambda **kw: fr.FailureRule(**kw).flags(d.rewards, d.terminated),
        ),
        "failure_steps": (fr.failure_steps, lambda **kw: fr.failure_steps(d, **kw)),
        "FactoredSpace": (fr.FactoredSpace, None),  # by its own oracle below
        "Dataset": (fr.Dataset, None),  # the bad-input corpus and test_fuzz's data sets
    }


#: Public names without a runner here, and why.
NOT_FUZZED = {
    "AbstractData": "built by Dataset.abstract (fuzzed through the recovery MDPs)",
    "AbstractionIndex": "built by RecoveryMDP.build from a checked model",
    "ConsistencyReport": "a result, built by check_consistency",
    "DBN": "built from a model file (the model-file fuzzer)",
    "FactoredModel": "built from a model file (the model-file fuzzer)",
    "LearnedDBN": "a result, built by learn_dbn",
    "LearnedEdge": "a result, built by learn_dbn",
    "RecoverySolution": "a result, built by RecoveryMDP.solve and load_solution",
    "PolicyCheck": "a result, built by check_policy",
    "Policy": "a protocol",
    "REQUEST": "a constant",
    "__version__": "a constant",
    "Supervisor": "wraps an expert (the user's-expert checks)",
    "SupervisedPolicy": "wraps an agent and a supervisor (deployment tests)",
    "NavigationEnv": "a gymnasium environment (gymnasium's env_checker in its tests)",
    "RecoveryEnv": "a gymnasium environment (gymnasium's env_checker in its tests)",
    "RecoverySimulator": "built by ContinuousReco.fit from checked parameters",
    "ContinuousReco": "its parameters are the experiment's FIELDS (test_fuzz_options) and the "
    "archive fuzzer below; a fit per case would take seconds",
    "DynamicContinuousReco": "as ContinuousReco",
    "ContinuousImitation": "fitted by ContinuousReco",
    "ContinuousImitationAgent": "fitted by ContinuousReco's imitation",
    "AbstractTransition": "fitted by ContinuousReco",
    "PPORecovery": "fitted by ContinuousReco (its hyperparameters: check_ppo_params)",
    "DensityScore": "fitted by ContinuousReco's density measure",
    "bundled_models": "no arguments",
    "load_model": "the model-file fuzzer",
    "load_solution": "the archive fuzzer (test_fuzz)",
    "load_agent": "the archive fuzzer (test_fuzz)",
    "save_solution": "writes what it is given (output-path fuzzer)",
    "save_agent": "writes what it is given (output-path fuzzer)",
    "to_minari": "writes what it is given; its id is checked before any work",
    "from_minari": "reads a Minari folder (test_minari_io)",
    "shortest_path_lengths": "a graph routine fed by the recovery MDPs",
}


def test_every_public_name_is_fuzzed_or_says_why(base):
    runners = _runners(base)
    public = [
        n
        for n in fr.__all__
        if not (inspect.isclass(getattr(fr, n)) and issubclass(getattr(fr, n), BaseException))
    ]
    missing = [n for n in public if n not in runners and n not in NOT_FUZZED]
    assert not missing, f"public names neither fuzzed nor excluded with a reason: {missing}"
    assert not set(runners) & set(NOT_FUZZED)


def _numeric_params(target) -> list[tuple[str, object]]:
    """Parameters with a number for default, or annotated as a number (``float | None``)."""
    out = []
    for p in inspect.signature(target).parameters.values():
        d = p.default
        ann = str(p.annotation)
        numeric = isinstance(d, (int, float)) and not isinstance(d, bool)
        numeric = numeric or (d is None and ("float" in ann or "int" in ann) and "bool" not in ann)
        if numeric or p.name == "seed" or p.name in ("n_trajectories", "max_steps"):
            out.append((p.name, d))
    return out


def _fuzz_parameters(base, names, seed: int) -> Tally:
    tally = Tally("API: numeric parameters", seed)
    for name, (target, run) in _runners(base).items():
        if run is None or (names is not None and name not in names):
            continue
        for param, default in _numeric_params(target):
            integer = isinstance(default, int) and not isinstance(default, bool)
            integer = integer or param in ("n_trajectories", "max_steps", "seed")
            must_refuse = list(NOT_A_NUMBER)
            if integer:
                must_refuse += [v for v in NOT_AN_INTEGER if not (param == "seed" and v == 10**30)]
            for value in must_refuse + OTHER:
                case = f"{name}({param}={value!r})"
                try:
                    run(**{param: value})
                except FactoredRecoError as exc:
                    text = str(exc)
                    named = param in text or value in OTHER
                    tally.add("clean error" if named else "wrong answer", case, text[:200])
                    continue
                except Exception as exc:
                    tally.add("traceback", case, f"{type(exc).__name__}: {exc}"[:300])
                    continue
                if any(value is v for v in must_refuse) or (
                    isinstance(value, float) and math.isnan(value) and param != "fixed_values"
                ):
                    tally.add("wrong answer", case, "accepted")
                else:
                    tally.add("right answer", case)
    return tally


def test_fuzz_numeric_parameters(base):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _fuzz_parameters(base, None, SEED).check(at_least={"clean error": 150})


# ------------------------------------------------------------- FactoredSpace, brute force


def _brute_ids(sizes):
    """Every state of ``sizes`` with its id, by enumeration (the first variable most significant)."""
    states = list(itertools.product(*[range(n) for n in sizes]))
    return {s: i for i, s in enumerate(states)}


def _fuzz_space(n: int, seed: int) -> Tally:
    tally = Tally("API: FactoredSpace", seed)
    rng = np.random.default_rng(seed)
    hostile_sizes = [[2.5], [True, 2], [0], [-1], [[2, 2]], "ab", None, [2**40, 2**40],
                     [np.uint64(2**63)], [3.0], [float("nan")], [2, 3], [1], []]  # fmt: skip
    for sizes in hostile_sizes:
        case = f"FactoredSpace({sizes!r})"
        valid = (
            isinstance(sizes, list)
            and all(
                isinstance(v, (int, float, np.integer))
                and not isinstance(v, bool)
                and not (isinstance(v, float) and (math.isnan(v) or not v.is_integer()))
                and v >= 1
                for v in sizes
            )
            and math.prod(int(v) for v in sizes) < 2**62
        )
        try:
            space = FactoredSpace(sizes)
        except FactoredRecoError:
            tally.add("wrong answer" if valid else "clean error", case)
            continue
        except Exception as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        ok = valid and space.sizes.tolist() == [int(v) for v in sizes]
        tally.add("right answer" if ok else "wrong answer", case, repr(space))
    for _ in range(n):
        sizes = [int(v) for v in rng.integers(1, 5, size=int(rng.integers(1, 4)))]
        space, ids = FactoredSpace(sizes), _brute_ids(sizes)
        rows = int(rng.integers(1, 5))
        kind = int(rng.integers(6))
        if kind == 0:  # valid states
            states = np.array([[int(rng.integers(s)) for s in sizes] for _ in range(rows)])
        elif kind == 1:  # a value out of range (one above, or negative)
            states = np.array([[int(rng.integers(-2, s + 2)) for s in sizes] for _ in range(rows)])
        elif kind == 2:  # floats, some fractional or NaN
            states = rng.choice([0.0, 1.0, 0.5, np.nan, 2.0], size=(rows, len(sizes)))
        elif kind == 3:  # the wrong number of values
            states = np.zeros((rows, len(sizes) + int(rng.choice([-1, 1]))), dtype=int)
        elif kind == 4:  # ids for decode
            states = rng.integers(-2, space.n + 2, size=rows)
        else:  # fractional ids
            states = rng.choice([0.0, 1.0, 0.5, np.nan, float(space.n)], size=rows)
        case = f"space {sizes} kind {kind}: {np.asarray(states).tolist()}"
        method = space.decode if kind in (4, 5) else space.encode
        try:
            got = method(states)
        except FactoredRecoError:
            got = None
        except Exception as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        arr = np.asarray(states, dtype=float)
        if kind not in (4, 5):
            valid = arr.ndim == 2 and arr.shape[1] == len(sizes) and np.all(np.isfinite(arr))
            valid = valid and np.all(arr == np.round(arr)) and np.all((arr >= 0) & (arr < sizes))
            want = [ids[tuple(int(v) for v in row)] for row in arr] if valid else None
        else:
            valid = np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))
            valid = valid and np.all((arr >= 0) & (arr < space.n))
            inverse = {i: list(s) for s, i in ids.items()}
            want = [inverse[int(v)] for v in arr] if valid else None
        if got is None:
            tally.add("wrong answer" if valid else "clean error", case)
        else:
            ok = valid and np.asarray(got).tolist() == want
            tally.add("right answer" if ok else "wrong answer", case, f"{np.asarray(got).tolist()}")
    return tally


def test_fuzz_factored_space():
    _fuzz_space(300, SEED).check(at_least={"clean error": 100, "right answer": 40})


@pytest.mark.slow
def test_fuzz_factored_space_many():
    _fuzz_space(5000, SEED + 1000).check()


# ------------------------------------------------------------------ Dataset.select


def _fuzz_select(base, n: int, seed: int) -> Tally:
    tally = Tally("API: Dataset.select", seed)
    rng = np.random.default_rng(seed)
    d = base["data"].select(np.arange(10))
    for _ in range(n):
        kind = int(rng.integers(6))
        if kind == 0:
            sel, valid = rng.random(10) < 0.5, True
        elif kind == 1:
            m = int(rng.choice([0, 1, 9, 11, 100]))
            sel, valid = rng.random(m) < 0.5, False
        elif kind == 2:
            sel = rng.integers(-12, 12, size=int(rng.integers(0, 6)))
            valid = bool(np.all((sel >= -10) & (sel < 10)))
        elif kind == 3:
            sel, valid = rng.random(3) * 5, False
        elif kind == 4:
            sel, valid = [[True] * 10], False
        else:
            sel, valid = [None, "x", {1: 2}, 2.5][int(rng.integers(4))], False
        case = f"select kind {kind}: {sel!r}"
        try:
            got = d.select(sel)
        except FactoredRecoError:
            tally.add("wrong answer" if valid else "clean error", case)
            continue
        except Exception as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        want = d.states[np.asarray(sel)] if valid else None
        ok = valid and np.array_equal(got.states, want)
        tally.add("right answer" if ok else "wrong answer", case)
    return tally


def test_fuzz_dataset_select(base):
    _fuzz_select(base, 120, SEED).check(at_least={"clean error": 40, "right answer": 20})


# --------------------------------------------------------- continuous agent archives


@pytest.fixture(scope="module")
def continuous_archive(tmp_path_factory):
    pytest.importorskip("torch")
    from factored_reco.continuous.agent import ContinuousReco
    from factored_reco.continuous.collect import collect_continuous
    from factored_reco.experts import mountain_car_expert

    data, _ = collect_continuous("mountain_car", mountain_car_expert, 2, seed=0)
    agent = ContinuousReco(
        "mountain_car", ["position", "velocity"], ppo_timesteps=64, imitation_epochs=2,
        transition_epochs=2, ppo_kwargs={"n_envs": 1, "n_steps": 32, "batch_size": 32}, seed=1,
    ).fit(data)  # fmt: skip
    return agent.save(tmp_path_factory.mktemp("carchive") / "agent.npz")


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    else:
        yield path, obj


def _fuzz_continuous_archive(tmp_path, path, n: int, seed: int) -> Tally:
    from factored_reco.agents.persistence import META_KEY, content_checksum
    from factored_reco.continuous.agent import ContinuousReco

    tally = Tally("API: continuous agent archives (re-signed metadata edits)", seed)
    rng = np.random.default_rng(seed)
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    meta = json.loads(content.pop(META_KEY).tobytes())
    leaves = [p for p, _ in _leaves(meta) if p and p[0] != "checksum"]
    values = [None, -1, 0, 1.5, 1e308, "x", [], {}, True, [1, 2], -1e-300, 10**30]
    for k in range(n):
        where = leaves[int(rng.integers(len(leaves)))]
        value = values[int(rng.integers(len(values)))]
        edited = json.loads(json.dumps(meta))
        node = edited
        for key in where[:-1]:
            node = node[key]
        node[where[-1]] = value
        edited["checksum"]["digest"] = content_checksum(edited, content)
        arrays = dict(content)
        arrays[META_KEY] = np.frombuffer(json.dumps(edited).encode(), dtype=np.uint8)
        out = tmp_path / f"e{k}.npz"
        np.savez(out, **arrays)
        case = f"archive seed={seed} case={k}: {'.'.join(map(str, where))} = {value!r}"
        try:
            ContinuousReco.load(out)
            tally.add("right answer", case)
        except PersistenceError as exc:
            tally.add("clean error" if out.name in str(exc) else "wrong answer", case, str(exc))
        except Exception as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}"[:300])
    return tally


def test_fuzz_continuous_archives(tmp_path, continuous_archive):
    _fuzz_continuous_archive(tmp_path, continuous_archive, 60, SEED).check(
        at_least={"clean error": 20}
    )


@pytest.mark.slow
def test_fuzz_continuous_archives_many(tmp_path, continuous_archive):
    _fuzz_continuous_archive(tmp_path, continuous_archive, 1500, SEED + 1000).check()
