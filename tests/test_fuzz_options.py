"""Fuzzing every option: command-line flags, ``--set`` fields, reset options, huge values.

The generators find their surfaces themselves, so a new flag or config field
is fuzzed without a line here:

- every typed flag of every command (read from the parser) gets hostile text;
  it must be refused with one argparse line, or read as the strict number it
  spells within the bound it declares (``1_0``, ``٣``, ``10.0`` and
  ``99999999999999999999`` are not accepted as numbers they resemble);
- every numeric field of every experiment config gets the same text through
  ``--set`` (and the field's bound, when one is declared, is the flag's);
- out-of-range values run end to end as real commands in one subprocess under
  a memory limit and a time limit per case: each must exit 2 with one line
  before any work (no hang, no allocation until the memory is gone, no file
  written);
- ``--reset-option`` keys for gymnasium's MountainCar: a key its reset reads
  works, any other is refused before the first episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import subprocess
import sys
import textwrap
from decimal import Decimal

import numpy as np
import pytest

from factored_reco._validation import FIELDS
from factored_reco.cli._parser import build_parser
from factored_reco.exceptions import ConfigError
from tests.clitools import ENV, ROOT
from tests.fuzzkit import HOSTILE_NUMBERS, SEED, Tally, hostile_numbers, one_line_error

_INT = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)


def expected_value(text: str, bound):
    """The oracle: the number ``text`` spells, if it is one within ``bound``, else None.

    Written apart from the library: the grammar is the documented one (ASCII
    digits, an optional sign; floats as Python writes them, no ``nan``/``inf``),
    the range the bound's ends.
    """
    if bound.kind == "int":
        if not _INT.fullmatch(text):
            return None
        value = Decimal(text)
    else:
        if not _FLOAT.fullmatch(text):
            return None
        f = float(text)
        if not math.isfinite(f):
            return None
        value = Decimal(f)
    lo, hi = bound.low, bound.high
    if lo is not None and (value < Decimal(lo) or (bound.low_open and value == Decimal(lo))):
        return None
    if hi is not None and (value > Decimal(hi) or (bound.high_open and value == Decimal(hi))):
        return None
    if bound.kind == "int":
        v = int(value)
        return None if v in bound.exclude else v
    return float(text)


def typed_flags() -> list[tuple[str, str, object]]:
    """Every (command, flag, type function) of the parser whose value is typed."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for command, p in sub.choices.items():
        for action in p._actions:
            if action.type is not None and action.option_strings:
                out.append((command, action.option_strings[-1], action.type))
    return out


def test_every_typed_flag_declares_its_bound():
    """A new typed flag is fuzzed by default: its type must say what it accepts."""
    flags = typed_flags()
    assert len(flags) >= 25
    for command, flag, parse in flags:
        assert hasattr(parse, "bound"), f"{command} {flag}: type {parse!r} declares no bound"


def _classify_flag(parse, text: str) -> tuple[str, str]:
    bound = parse.bound
    try:
        got = parse(text)
    except argparse.ArgumentTypeError as exc:
        msg = str(exc)
        ok = msg.startswith("expected ") and msg.isprintable() and len(msg) < 300
        if getattr(parse, "is_list", False):
            items = [x.strip() for x in text.split(",") if x.strip()]
            want = [expected_value(x, bound) for x in items]
            wrong = items and all(w is not None for w in want)
        else:
            wrong = expected_value(text, bound) is not None
        if wrong:
            return "wrong answer", f"refused a valid value: {msg}"
        return ("clean error", "") if ok else ("wrong answer", f"message: {msg!r}")
    except Exception as exc:  # anything else escapes argparse as a traceback
        return "traceback", f"{type(exc).__name__}: {exc}"
    if getattr(parse, "is_list", False):
        items = [x.strip() for x in text.split(",") if x.strip()]
        want = [expected_value(x, bound) for x in items]
        ok = bool(items) and want == list(got)
    else:
        want = expected_value(text, bound)
        ok = want is not None and got == want and type(got) is type(want)
    return ("right answer", "") if ok else ("wrong answer", f"accepted as {got!r}")


def _fuzz_flags(n_per_flag: int, seed: int) -> Tally:
    tally = Tally("options: command-line flags", seed)
    rng = np.random.default_rng(seed)
    for command, flag, parse in typed_flags():
        texts = hostile_numbers(rng, n_per_flag)
        if getattr(parse, "is_list", False):
            texts += [f"1,{t}" for t in texts[:10]] + ["1,,5", ",", "5,5"]
        for text in texts:
            outcome, detail = _classify_flag(parse, text)
            tally.add(outcome, f"{command} {flag} {text[:40]!r}", detail)
    return tally


def test_fuzz_command_line_flags():
    _fuzz_flags(len(HOSTILE_NUMBERS) + 5, SEED).check(
        at_least={"clean error": 500, "right answer": 100}
    )


@pytest.mark.slow
def test_fuzz_command_line_flags_many():
    _fuzz_flags(400, SEED + 1000).check()


# ------------------------------------------------------------------- --set fields


def config_classes():
    """Every experiment configuration class (the ones ``--set`` writes to)."""
    from factored_reco.experiments.continuous import ContinuousConfig
    from factored_reco.experiments.deployment import DeploymentConfig
    from factored_reco.experiments.navigation import NavigationConfig
    from factored_reco.experiments.tabular import TabularConfig
    from factored_reco.experiments.taxi import TaxiConfig

    return [TabularConfig, TaxiConfig, DeploymentConfig, ContinuousConfig, NavigationConfig]


def _numeric_fields(cls):
    for f in dataclasses.fields(cls):
        ann = f.type if isinstance(f.type, str) else str(f.type)
        if ann in ("int", "float", "tuple[int, ...]") and not f.name.startswith("_"):
            yield f.name, ann


def _fuzz_set_fields(n_per_field: int, seed: int) -> Tally:
    from factored_reco._validation import Bound
    from factored_reco.experiments.config import apply_overrides

    tally = Tally("options: --set fields", seed)
    rng = np.random.default_rng(seed)
    for cls in config_classes():
        base = cls()
        for name, ann in _numeric_fields(cls):
            bound = FIELDS.get(name) or Bound("int" if "int" in ann else "float")
            for text in hostile_numbers(rng, n_per_field):
                case = f"{cls.__name__} --set {name}={text[:40]!r}"
                items = [x.strip() for x in text.split(",") if x.strip()]
                if ann.startswith("tuple"):
                    want = [expected_value(x, bound) for x in items]
                    valid = bool(items) and all(w is not None for w in want)
                else:
                    want = expected_value(text, bound)
                    valid = want is not None
                try:
                    cfg = apply_overrides(base, [f"{name}={text}"])
                    if hasattr(cfg, "check_fields"):
                        cfg.check_fields()
                except ConfigError as exc:
                    msg = str(exc)
                    clean = msg.isprintable() and len(msg) < 400 and f"{name}" in msg
                    if valid:
                        tally.add("wrong answer", case, f"refused a valid value: {msg}")
                    else:
                        tally.add("clean error" if clean else "wrong answer", case, msg)
                    continue
                except Exception as exc:
                    tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
                    continue
                got = getattr(cfg, name)
                if not valid:
                    tally.add("wrong answer", case, f"accepted as {got!r}")
                elif ann.startswith("tuple"):
                    tally.add(
                        "right answer" if list(got) == want else "wrong answer", case, f"{got!r}"
                    )
                else:
                    tally.add("right answer" if got == want else "wrong answer", case, f"{got!r}")
    return tally


def test_fuzz_set_fields():
    _fuzz_set_fields(len(HOSTILE_NUMBERS), SEED).check(
        at_least={"clean error": 500, "right answer": 100}
    )


@pytest.mark.slow
def test_fuzz_set_fields_many():
    _fuzz_set_fields(300, SEED + 1000).check()


def test_a_setting_and_its_flag_share_one_bound():
    """``--trials`` and ``--set trials=`` (and every other pair) accept the same values."""
    flags = {flag.lstrip("-").replace("-", "_"): parse for _, flag, parse in typed_flags()}
    for cls in config_classes():
        for name, _ in _numeric_fields(cls):
            if name in flags and name in FIELDS and name not in ("max_steps", "trajectories"):
                assert flags[name].bound is FIELDS[name], name


# ------------------------------------------------------- end to end, as real commands

E2E_SCRIPT = textwrap.dedent(
    """
    import contextlib, io, json, os, resource, signal, sys, time
    limit, seconds = int(sys.argv[1]), float(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from factored_reco.cli import main

    class Hang(Exception):
        pass

    def expire(signum, frame):
        raise Hang()

    signal.signal(signal.SIGALRM, expire)
    me = os.getpid()
    out = os.fdopen(os.dup(1), "w")
    for line in sys.stdin:
        k, args, cwd = json.loads(line)
        os.chdir(cwd)
        err = io.StringIO()
        signal.setitimer(signal.ITIMER_REAL, seconds)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(args)
        except Hang:
            code = "hang"
        except SystemExit as exc:
            code = exc.code
        except BaseException as exc:
            code = f"{type(exc).__name__}: {exc}"
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        if os.getpid() != me:  # a process a case forked: not ours to report
            os._exit(0)
        out.write("CASE " + json.dumps([k, code, err.getvalue(), sorted(os.listdir(cwd))]) + "\\n")
        out.flush()
    """
)


def _run_cases(lines: list[str]) -> dict[int, list]:
    """Run the cases in subprocesses; a case that kills its process is reported, the rest go on."""
    results: dict[int, list] = {}
    todo = list(range(len(lines)))
    while todo:
        res = subprocess.run(
            [sys.executable, "-c", E2E_SCRIPT, str(4 * 2**30), "30"],
            input="".join(lines[k] + "\n" for k in todo),
            capture_output=True,
            text=True,
            timeout=1800,
            cwd=ROOT,
            env=ENV,
        )
        for line in res.stdout.splitlines():
            if line.startswith("CASE "):
                k, *rest = json.loads(line[5:])
                results[k] = rest
        left = [k for k in todo if k not in results]
        if left:  # the process died in the first case without a result
            results[left[0]] = [
                f"the process died (exit {res.returncode}): {res.stderr[-300:]}",
                "",
                [],
            ]
        todo = [k for k in todo if k not in results]
    return results


#: Cheap invocations of each command; ``{V}`` is replaced by the value under test.
BASES = {
    "collect": ["collect", "taxi", "-o", "out.npz"],
    "collect-continuous": [
        "collect", "mountain_car", "--expert", "factored_reco.experts:mountain_car_expert",
        "-o", "out.npz",
    ],
    "solve": ["solve", "taxi", "--data", "{DATA}", "--abstraction", "xy", "-o", "out.npz"],
    "experiment": [
        "experiment", "taxi", "--out", "out", "--trials", "1", "--trajectories", "1",
        "--episodes", "1", "--no-progress",
    ],
    "experiment-continuous": [
        "experiment", "mountain_car", "--out", "out", "--no-progress",
        "--set", "expert=factored_reco.experts:mountain_car_expert",
    ],
    "learn-dbn": ["learn-dbn", "taxi", "--data", "{DATA}", "-o", "out.toml"],
    "play": ["play", "taxi", "--data", "{DATA}", "--episodes", "1"],
    "grid-taxi": ["grid-taxi", "out.toml", "--width", "3", "--height", "2"],
}  # fmt: skip
#: Flags a base invocation needs (they are replaced rather than added).
REQUIRED = {"collect": {"--trajectories": "2"}, "collect-continuous": {"--trajectories": "1"}}


def _with(base: list[str], flag: str, value: str) -> list[str]:
    args = list(base)
    if flag in args:
        args[args.index(flag) + 1] = value
    else:
        args += [flag, value]
    return args


def _e2e_cases(rng: np.random.Generator, n: int | None):
    """Out-of-range values for every typed flag of every command, and the issue's own cases."""
    cases = []
    by_command = {}
    for command, flag, parse in typed_flags():
        by_command.setdefault(command, []).append((flag, parse.bound))
    for base_name, base in BASES.items():
        command = base[0]
        base = list(base)
        for flag, value in REQUIRED.get(base_name, {}).items():
            base = _with(base, flag, value)
        for flag, bound in by_command.get(command, []):
            values = ["99999999999999999999", "1_0", "\u0663"]
            if bound.high is not None:
                values.append(str(bound.high * 10 if bound.kind == "int" else bound.high * 2 + 1))
            for v in values:
                cases.append((f"{base_name} {flag} {v}", _with(base, flag, v), flag))
    for cls_name, base_name in (("tabular", "experiment"), ("continuous", "experiment-continuous")):
        from factored_reco.experiments.continuous import ContinuousConfig
        from factored_reco.experiments.tabular import TabularConfig

        cls = TabularConfig if cls_name == "tabular" else ContinuousConfig
        for name, _ in _numeric_fields(cls):
            for v in ("99999999999999999999", "1_0"):
                cases.append(
                    (
                        f"{base_name} --set {name}={v}",
                        BASES[base_name] + ["--set", f"{name}={v}"],
                        name,
                    )
                )
    # the issue's own: continuous collect of 10^13 trajectories, a mistyped reset option
    cc = _with(BASES["collect-continuous"], "--trajectories", "10000000000000")
    cases.append(("collect-continuous 10^13 trajectories", cc, "--trajectories"))
    cc = _with(BASES["collect-continuous"], "--trajectories", "1") + ["--reset-option", "lwo=-0.5"]
    cases.append(("collect-continuous --reset-option lwo", cc, "lwo"))
    if n is not None and n < len(cases):
        keep = sorted(rng.choice(len(cases), size=n, replace=False).tolist())
        cases = [cases[i] for i in keep]
    return cases


def _fuzz_end_to_end(tmp_path, taxi_data, n: int | None, seed: int) -> Tally:
    tally = Tally("options: out-of-range values, end to end", seed)
    data = taxi_data.select(np.arange(80)).save(tmp_path / "d.npz")
    cases = _e2e_cases(np.random.default_rng(seed), n)
    lines = []
    for k, (_, args, _) in enumerate(cases):
        cwd = tmp_path / f"c{k}"
        cwd.mkdir()
        lines.append(json.dumps([k, [a.replace("{DATA}", str(data)) for a in args], str(cwd)]))
    results = _run_cases(lines)
    for k, (case, args, what) in enumerate(cases):
        code, err, files = results[k]
        command = args[0]
        if code == "hang":
            tally.add("hang", case, "still running after 30 s")
        elif isinstance(code, str):
            tally.add("traceback", case, code)
        elif code != 2:
            tally.add("wrong answer", case, f"exit {code}: {err[-300:]}")
        elif not one_line_error(err, command):
            tally.add("traceback" if "Traceback" in err else "wrong answer", case, err[-300:])
        elif files:
            tally.add("data loss", case, f"wrote {files} although it failed")
        elif what.lstrip("-").replace("-", "_") not in err.replace("-", "_"):
            tally.add("wrong answer", case, f"does not name {what}: {err}")
        else:
            tally.add("clean error", case)
    return tally


def test_fuzz_out_of_range_values_end_to_end(tmp_path, taxi_data):
    _fuzz_end_to_end(tmp_path, taxi_data, 40, SEED).check(at_least={"clean error": 40})


@pytest.mark.slow
def test_fuzz_out_of_range_values_end_to_end_all(tmp_path, taxi_data):
    _fuzz_end_to_end(tmp_path, taxi_data, None, SEED + 1000).check()


# ------------------------------------------------------------------ reset options


def _fuzz_reset_options(n: int, seed: int) -> Tally:
    """MountainCar-v0 reads ``low`` and ``high``; any other key must be refused."""
    from factored_reco.continuous.collect import collect_continuous
    from factored_reco.experts import mountain_car_expert

    tally = Tally("options: reset options", seed)
    rng = np.random.default_rng(seed)
    keys = ["low", "high", "lwo", "Low", "start", "state", "hgih", "seed", "options", "x"]
    for k in range(n):
        chosen = list(rng.choice(keys, size=int(rng.integers(1, 3)), replace=False))
        options = {}
        for key in chosen:
            options[str(key)] = -0.55 if key == "low" else -0.45 if key == "high" else 1
        case = f"reset options {options}"
        known = set(options) <= {"low", "high"}
        try:
            data, _ = collect_continuous(
                "mountain_car", mountain_car_expert, 1, seed=k, reset_options=options, max_steps=5
            )
        except ConfigError as exc:
            unknown = sorted(set(options) - {"low", "high"})
            ok = not known and all(u in str(exc) for u in unknown)
            tally.add("clean error" if ok else "wrong answer", case, str(exc))
            continue
        except Exception as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        start = float(data.states[0, 0])
        lo, hi = options.get("low", -0.6), options.get("high", -0.4)
        right = known and lo <= start <= hi
        tally.add("right answer" if right else "wrong answer", case, f"start {start}")
    return tally


def test_fuzz_reset_options():
    _fuzz_reset_options(16, SEED).check(at_least={"clean error": 3, "right answer": 1})


def test_epsilon_explores_a_continuous_model_too(tmp_path, capsys):
    """``--epsilon`` was ignored for continuous models (no explored column)."""
    from factored_reco import Dataset
    from factored_reco.cli import main

    out = tmp_path / "mc.npz"
    args = [
        "collect", "mountain_car", "--expert", "factored_reco.experts:mountain_car_expert",
        "--trajectories", "2", "--epsilon", "0.5", "-o", str(out),
    ]  # fmt: skip
    assert main(args) == 0
    assert "explored: epsilon 0.5" in capsys.readouterr().out
    data = Dataset.load(out, "mountain_car")
    assert data.explored is not None and 0.3 < data.n_explored / len(data) < 0.7
    plain = tmp_path / "plain.npz"
    assert main(_with(args, "--epsilon", "0")[:-1] + [str(plain)]) == 0
    again = Dataset.load(plain, "mountain_car")
    np.testing.assert_array_equal(again.states[0], data.states[0])  # the same starts


def test_the_documented_bounds_are_the_declared_ones():
    """docs/robustness.md lists every setting with the range it is checked against."""
    from factored_reco._validation import settings_table

    text = (ROOT / "docs" / "robustness.md").read_text()
    assert settings_table() in text
