"""Fuzzing outputs that name inputs: no command may write over what it reads.

For every command, each case points one output (``-o``, ``--report``,
``--record``, ``--save-data``, ``--out``, ``--plot``, a generated file) at one
of the command's inputs or at another output, spelled as the same string,
``./name``, ``sub/../name``, an absolute path, through a symbolic or a hard
link, or in another case (the same file only where the file system ignores
case). The command must refuse with one line before any work, every input
byte for byte as it was; where the two names are really two files (another
case on a case-sensitive file system) it runs and leaves the input alone.
The commands and their inputs and outputs are the CLI's own tables
(``factored_reco.cli._common.INPUTS``/``OUTPUTS``): a new command is fuzzed
once it declares them, and a test fails until it does.
"""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from factored_reco.cli import main
from tests.clitools import ROOT
from tests.fuzzkit import SEED, Tally, one_line_error

#: Per command: a cheap invocation, its input slots and its output slots. A slot is
#: (flag or position, the file it names in the world); ``MODEL`` is the first argument.
COMMANDS = {
    "check": (
        ["check", "m.toml", "--data", "d.npz", "--explore", "e.npz", "-o", "r.md"],
        {"MODEL": "m.toml", "--data": "d.npz", "--explore": "e.npz"},
        {"-o": "r.md"},
    ),
    "check-plot": (
        ["check", "taxi", "--data", "d.npz", "--plot", "plots", "-o", "r.md"],
        {},  # its inputs are check's (above); here the two outputs meet
        {"-o": "r.md", "--plot": "plots/"},
    ),
    "solve": (
        ["solve", "m.toml", "--data", "d.npz", "--abstraction", "xy", "-o", "s.npz"],
        {"MODEL": "m.toml", "--data": "d.npz"},
        {"-o": "s.npz"},
    ),
    "collect": (
        ["collect", "m.csv", "--trajectories", "2", "-o", "c.csv"],
        {"MODEL": "m.csv"},
        {"-o": "c.csv"},
    ),
    "learn-dbn": (
        ["learn-dbn", "m.toml", "--data", "d.npz", "-o", "l.toml", "--report", "l.json"],
        {"MODEL": "m.toml", "--data": "d.npz"},
        {"-o": "l.toml", "--report": "l.json"},
    ),
    "play": (
        [
            "play", "m.csv", "--data", "d.npz", "--agent", "imitation", "--episodes", "1",
            "--max-steps", "3", "--replay", "rec.npz", "--record", "o.npz", "--save-data", "n.npz",
        ],
        {"MODEL": "m.csv", "--data": "d.npz", "--replay": "rec.npz"},
        {"--record": "o.npz", "--save-data": "n.npz"},
    ),
    "grid-taxi": (
        # the model file named like a data set, so that either can name the other
        ["grid-taxi", "g.npz", "--width", "3", "--height", "2", "--trajectories", "1", "--data", "g.csv"],
        {},
        {"OUT": "g.npz", "--data": "g.csv"},
    ),
    "experiment": (
        [
            "experiment", "exp/results.csv", "--out", "exp", "--trials", "1", "--trajectories", "1",
            "--episodes", "1", "--no-progress", "--set", "agents=expert,imitation",
        ],
        {"MODEL": "exp/results.csv"},
        {"--out": "exp/"},
    ),
}  # fmt: skip

SPELLINGS = ["same", "dot", "updown", "absolute", "symlink", "hardlink", "case"]


@pytest.fixture(scope="module")
def world_files(tmp_path_factory, taxi_data):
    """The bytes of every input: a model file (also named ``m.csv``), data, a recording."""
    folder = tmp_path_factory.mktemp("alias-inputs")
    model = (ROOT / "models" / "taxi.toml").read_bytes()
    data = taxi_data.select(np.arange(60))
    files = {
        "m.toml": model,
        "m.csv": model,
        "d.npz": data.save(folder / "d.npz").read_bytes(),
        "e.npz": taxi_data.select(np.arange(60, 90)).save(folder / "e.npz").read_bytes(),
    }
    # a recording of three answered steps (play with answers on standard input)
    old = sys.stdin
    sys.stdin = io.StringIO("0\n" * 50)
    try:
        main(
            [
                "play", "taxi", "--data", str(folder / "d.npz"), "--agent", "imitation",
                "--episodes", "1", "--max-steps", "3", "--record", str(folder / "rec.npz"),
            ]
        )  # fmt: skip
    finally:
        sys.stdin = old
    files["rec.npz"] = (folder / "rec.npz").read_bytes()
    return files


def test_the_fuzzed_commands_are_every_command():
    """Every command of the CLI is here (a new one must be added with its slots)."""
    from factored_reco.cli import COMMANDS as CLI_COMMANDS
    from factored_reco.cli._common import INPUTS, OUTPUTS

    fuzzed = {args[0] for args, _, _ in COMMANDS.values()}
    assert fuzzed | {"demo"} == set(CLI_COMMANDS) == set(INPUTS) == set(OUTPUTS)
    for name, (args, _inputs, outputs) in COMMANDS.items():
        declared_out = {a for a, kind, _, _ in OUTPUTS[args[0]]}
        for flag in outputs:
            attr = {"-o": "output", "OUT": "output"}.get(flag, flag.lstrip("-").replace("-", "_"))
            assert attr in declared_out, (name, flag)


def _spell(folder: Path, target: str, spelling: str, k: int) -> str:
    """A name for the file ``target`` of ``folder`` (relative to it), spelled ``spelling``."""
    if spelling == "same":
        return target
    if spelling == "dot":
        return f"./{target}"
    if spelling == "updown":
        return f"nowhere{k}/../{target}"
    if spelling == "absolute":
        return str(folder / target)
    if spelling == "symlink":
        link = f"link{k}{Path(target).suffix}"
        (folder / link).symlink_to(folder / target)
        return link
    if spelling == "hardlink":
        link = f"hard{k}{Path(target).suffix}"
        os.link(folder / target, folder / link)
        return link
    return _other_case(target)


def _other_case(target: str) -> str:
    """``target`` with its name (not its suffix) in the other case."""
    p = Path(target)
    return str(p.with_name(p.stem.swapcase() + p.suffix))


def _cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    names = list(COMMANDS)
    for k in range(n):
        name = names[k % len(names)] if k < 2 * len(names) else names[int(rng.integers(len(names)))]
        args, inputs, outputs = COMMANDS[name]
        out_flag = list(outputs)[int(rng.integers(len(outputs)))]
        targets = [("input", f, v) for f, v in inputs.items()]
        targets += [("output", f, v) for f, v in outputs.items() if f != out_flag]
        if not targets:
            continue
        kind, flag, target = targets[int(rng.integers(len(targets)))]
        spelling = SPELLINGS[int(rng.integers(len(SPELLINGS)))]
        yield k, name, out_flag, kind, flag, target, spelling


def _point(args: list[str], flag: str, value: str) -> list[str]:
    """``args`` with the file of ``flag`` (``OUT``: the first argument) replaced by ``value``."""
    args = list(args)
    if flag == "OUT":
        args[1] = value
    else:
        args[args.index(flag) + 1] = value
    return args


#: What an output folder writes, per command, that a case points another path at.
WRITTEN = {"check-plot": "consistency_coverage.png", "experiment": "results.csv"}


def _argv(
    folder: Path, k: int, name: str, out_flag: str, kind: str, flag: str, target: str, spelling: str
):
    """The command line of a case and whether its two names are really one file."""
    args, _, outputs = COMMANDS[name]
    out_slot = outputs[out_flag]
    if out_slot.endswith("/"):  # the output is a folder: spell the folder
        spelled = _spell(
            folder, out_slot.rstrip("/"), "symlink" if spelling == "hardlink" else spelling, k
        )
        argv = _point(args, out_flag, spelled)
        if kind == "output":  # the other output names a file the folder gets
            argv = _point(argv, flag, f"{out_slot}{WRITTEN[name]}")
        elif not target.startswith(out_slot):  # an input outside the folder: no clash
            return argv, False
        one = spelling != "case" or os.path.exists(folder / _other_case(out_slot.rstrip("/")))
        return argv, one
    if target.endswith("/"):  # the other output is a folder: name a file it writes
        target = f"{target}{WRITTEN[name]}"
        spelling = "dot" if spelling in ("symlink", "hardlink") else spelling
    spelled = _spell(folder, target, spelling, k)
    one = spelling != "case" or os.path.exists(folder / _other_case(target))
    return _point(args, out_flag, spelled), one


def _fuzz_aliases(tmp_path: Path, capsys, world_files, n: int, seed: int) -> Tally:
    tally = Tally("outputs that name inputs", seed)
    for k, name, out_flag, kind, flag, target, spelling in _cases(n, seed):
        folder = tmp_path / f"a{k}"
        (folder / "exp").mkdir(parents=True)
        (folder / "plots").mkdir()
        for fname, content in world_files.items():
            (folder / fname).write_bytes(content)
        (folder / "exp" / "results.csv").write_bytes(world_files["m.toml"])
        if kind == "output" and spelling in ("symlink", "hardlink") and not target.endswith("/"):
            (folder / target).write_bytes(b"an earlier output")  # links need a file
        argv, one_file = _argv(folder, k, name, out_flag, kind, flag, target, spelling)
        _, inputs, _ = COMMANDS[name]
        case = (
            f"aliases seed={seed} case={k}: {name} {out_flag} -> {kind} {flag} {target} "
            f"as {spelling}: {argv}"
        )
        watched = [folder / v for v in inputs.values()]
        before = {str(p): p.read_bytes() for p in watched}
        cwd = os.getcwd()
        os.chdir(folder)
        old_stdin = sys.stdin
        sys.stdin = io.StringIO("q\n")
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        except BaseException as exc:  # the contract: nothing escapes main
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        finally:
            sys.stdin = old_stdin
            os.chdir(cwd)
        out = capsys.readouterr()
        after = {str(p): p.read_bytes() if p.is_file() else None for p in watched}
        command = argv[0]
        if after != before:
            tally.add("data loss", case, f"an input changed (exit {code})")
        elif "Traceback" in out.err:
            tally.add("traceback", case, out.err[-300:])
        elif code == 2 and one_line_error(out.err, command):
            tally.add("clean error" if one_file else "wrong answer", case, out.err.strip())
        elif code == 0 and not one_file:
            tally.add("right answer", case)
        else:
            tally.add("wrong answer", case, f"exit {code}: {out.err.strip()[-300:]}")
    return tally


def test_fuzz_outputs_that_name_inputs(tmp_path, capsys, world_files):
    _fuzz_aliases(tmp_path, capsys, world_files, 28, SEED).check(at_least={"clean error": 18})


@pytest.mark.slow
def test_fuzz_outputs_that_name_inputs_many(tmp_path, capsys, world_files):
    _fuzz_aliases(tmp_path, capsys, world_files, 400, SEED + 1000).check()
