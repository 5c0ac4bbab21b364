"""Regression tests of issue 12 (robustness, second round): one or more per class of bug.

Each test names the class in its name and the bug in its docstring. The
fuzzers in ``tests/test_fuzz.py`` keep the classes closed on random inputs;
these tests pin the exact cases the fuzzing pass found.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import textwrap
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, RecoAgent, RecoveryMDP, load_model
from factored_reco.agents.persistence import (
    META_KEY,
    content_checksum,
    load_agent,
    load_solution,
    read_metadata,
    save_agent,
    save_solution,
)
from factored_reco.cli import main
from factored_reco.exceptions import (
    CapacityError,
    ConfigError,
    ConvergenceWarning,
    DatasetError,
    ModelFileError,
    ParameterError,
    PathError,
    PersistenceError,
)

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")


def cli(*args: str, cwd=None, user=None) -> subprocess.CompletedProcess:
    """``python -m factored_reco ARGS`` as a real subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "factored_reco", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd or ROOT,
        env=ENV,
        user=user,
    )


def one_error_line(stderr: str, command: str) -> str:
    """The contract for bad input: exactly one line, no traceback, printable."""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"factored-reco {command}: error: "), stderr
    assert "Traceback" not in stderr and lines[0].isprintable(), stderr
    return lines[0]


def in_process(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


# ------------------------------------------------------ 1. code from a model file

EVIL = textwrap.dedent(
    """
    import pathlib
    pathlib.Path("MARKER").write_text("the module ran")
    import gymnasium as gym
    if "EvilTaxi-v0" not in gym.registry:
        gym.register(id="EvilTaxi-v0", entry_point="gymnasium.envs.toy_text.taxi:TaxiEnv")
    """
)


def _evil_folder(tmp_path: Path) -> Path:
    (tmp_path / "evilmod.py").write_text(EVIL)
    doc = load_model("taxi").to_dict()
    doc["model"]["env"] = "evilmod:EvilTaxi-v0"
    (tmp_path / "prefixed.toml").write_text(FactoredModel.from_dict(doc).to_toml())
    doc["model"]["env"] = "EvilTaxi-v0"
    (tmp_path / "bare.toml").write_text(FactoredModel.from_dict(doc).to_toml())
    return tmp_path


def test_code_from_model_file_module_is_never_imported_without_the_opt_in(tmp_path):
    """Issue 12.1: ``[model] env = "module:Env"`` made gymnasium import ``module`` from the
    current directory under ``python -m``. Refused (one line, exit 2) and the module never runs,
    for every command that makes an environment; ``--allow-env-module`` runs it."""
    folder = _evil_folder(tmp_path)
    for args in (
        ("collect", "prefixed.toml", "--trajectories", "1", "-o", "d.npz"),
        ("experiment", "prefixed.toml", "--trials", "1", "--trajectories", "1", "--out", "r"),
        ("collect", "bare.toml", "--trajectories", "1", "-o", "d.npz"),
    ):
        res = cli(*args, cwd=folder)
        assert res.returncode == 2, res.stderr
        line = one_error_line(res.stderr, args[0])
        assert ("names the Python module 'evilmod'" in line) or ("not a registered" in line)
        assert not (folder / "MARKER").exists(), args
    assert not (folder / "d.npz").exists() and not (folder / "r").exists()
    res = cli(
        "collect", "prefixed.toml", "--trajectories", "1", "-o", "d.npz",
        "--allow-env-module", "evilmod", cwd=folder,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (folder / "MARKER").exists() and (folder / "d.npz").is_file()


def test_code_from_model_file_api_keyword(tmp_path, monkeypatch):
    """Issue 12.1, Python side: ``dynamics_for``/``collect`` refuse the prefix unless
    ``allow_env_module`` names the module."""
    from factored_reco import collect
    from factored_reco.envs import dynamics_for

    folder = _evil_folder(tmp_path)
    monkeypatch.chdir(folder)
    monkeypatch.syspath_prepend(str(folder))
    model = load_model(folder / "prefixed.toml")
    with pytest.raises(ModelFileError, match=r"allow_env_module='evilmod'"):
        dynamics_for(model)
    with pytest.raises(ModelFileError, match=r"names the Python module 'evilmod'"):
        collect(model, 1, seed=0)
    assert not (folder / "MARKER").exists() and "evilmod" not in sys.modules
    with pytest.raises(ParameterError, match="allow_env_module must name Python modules"):
        dynamics_for(model, allow_env_module="not a module")
    data = collect(model, 2, seed=0, allow_env_module="evilmod")
    assert (folder / "MARKER").exists() and data.n_episodes == 2
    sys.modules.pop("evilmod", None)


# --------------------------------------------------------------- 3. output paths


@pytest.fixture
def taxi_files(tmp_path, taxi_data):
    data = taxi_data.save(tmp_path / "d.npz")
    return tmp_path, data


def _special_targets(folder: Path) -> dict[str, Path]:
    (folder / "adir").mkdir()
    os.mkfifo(folder / "fifo")
    (folder / "target.npz").write_bytes(b"keep me")
    (folder / "link.npz").symlink_to(folder / "target.npz")
    (folder / "dangling.npz").symlink_to(folder / "nowhere.npz")
    (folder / "afile").write_text("a file")
    return {
        "directory": folder / "adir",
        "FIFO": folder / "fifo",
        "symbolic link": folder / "link.npz",
        "dangling link": folder / "dangling.npz",
        "character device": Path("/dev/null"),
        "under a file": folder / "afile" / "x.npz",
        "name too long": folder / ("n" * 300 + ".npz"),
    }


def test_output_paths_never_replace_what_is_not_a_regular_file(taxi_files, capsys):
    """Issue 12.3: ``-o`` at a FIFO, a symlink or a device replaced it with a regular file
    (``/dev/null`` as root!); a directory, a path under a file and a too-long name gave
    tracebacks. Each is one line naming the path, exit 2, and nothing changes."""
    folder, data = taxi_files
    targets = _special_targets(folder)
    before = {p.name: p.lstat().st_mode for p in folder.iterdir()}
    for what, target in targets.items():
        code, out, err = in_process(
            capsys, "solve", "taxi", "--data", str(data), "--abstraction", "xy", "-o", str(target)
        )
        assert code == 2, (what, err)
        line = one_error_line(err, "solve")
        assert str(target) in line, (what, line)
    assert {p.name: p.lstat().st_mode for p in folder.iterdir()} == before
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert (folder / "target.npz").read_bytes() == b"keep me"
    assert (folder / "link.npz").is_symlink()


def test_output_paths_folder_rules(taxi_files, capsys):
    """Issue 12.3: ``--out`` naming a file, and a folder where a file belongs."""
    folder, data = taxi_files
    (folder / "afile").write_text("x")
    code, _, err = in_process(capsys, "experiment", "taxi", "--out", str(folder / "afile"))
    assert code == 2 and "is a regular file, not a folder" in one_error_line(err, "experiment")
    code, _, err = in_process(capsys, "check", "taxi", "--data", str(data), "-o", str(folder))
    assert code == 2 and "is a directory, not a regular file" in one_error_line(err, "check")
    assert sorted(p.name for p in folder.iterdir()) == ["afile", "d.npz"]


def test_output_paths_stdout(taxi_files, capsys):
    """Issue 12.3: ``-o -`` writes text to standard output (report, CSV data set, model
    file) and refuses binary outputs with one line."""
    folder, data = taxi_files
    code, out, _ = in_process(capsys, "check", "taxi", "--data", str(data), "-o", "-")
    assert code == 0 and out.startswith("# Consistency report: taxi")
    code, out, err = in_process(capsys, "collect", "taxi", "--trajectories", "3", "-o", "-")
    assert code == 0 and "standard output" in err
    again = Dataset.from_csv(out, "taxi")
    assert again.n_episodes == 3
    code, out, err = in_process(
        capsys, "solve", "taxi", "--data", str(data), "--abstraction", "xy", "-o", "-"
    )
    assert code == 2 and "cannot go to standard output" in one_error_line(err, "solve")
    code, out, err = in_process(capsys, "grid-taxi", "-", "--width", "3", "--height", "2")
    assert code == 0 and FactoredModel.from_dict(__import__("tomllib").loads(out)).n_states > 0
    assert sorted(p.name for p in folder.iterdir()) == ["d.npz"]


def test_output_paths_read_only_folder_and_unreadable_input(tmp_path, taxi_data, capsys):
    """Issue 12.3 and 12.6: a read-only folder (PermissionError) and an unreadable input gave
    raw tracebacks. As root (which permissions do not stop) the kernel's own refusals serve:
    a folder of /sys and /proc/self/mem (EIO on read)."""
    data = taxi_data.save(tmp_path / "d.npz")
    if os.geteuid() == 0:
        ro, unreadable = Path("/sys/kernel"), Path("/proc/self/mem")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        unreadable = tmp_path / "secret.toml"
        unreadable.write_text("[model]\n")
        unreadable.chmod(0o000)
    code, _, err = in_process(
        capsys, "solve", "taxi", "--data", str(data), "--abstraction", "xy", "-o", str(ro / "s.npz")
    )
    line = one_error_line(err, "solve")
    assert code == 2 and f"{ro / 's.npz'}: cannot write" in line and "ermission denied" in line
    assert not (ro / "s.npz").exists()
    code, _, err = in_process(capsys, "check", str(unreadable))
    line = one_error_line(err, "check")
    assert code == 2 and f"{unreadable}: cannot read the model file: " in line
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_output_paths_atomic_write_in_the_target_folder(tmp_path):
    """Issue 12.3: the temporary file lives in the target's folder (a rename, never a copy
    across file systems) and a failed write leaves nothing behind."""
    from factored_reco._io import atomic_write

    seen = []

    def write(tmp):
        seen.append(Path(tmp).parent)
        raise OSError(28, "No space left on device")

    with pytest.raises(PathError, match=r"out\.txt: cannot write: No space left on device"):
        atomic_write(tmp_path / "out.txt", write)
    assert seen == [tmp_path] and list(tmp_path.iterdir()) == []


# ---------------------------------------- 4. files the validator accepts, the tool cannot serve


def test_capacity_huge_state_space_fails_before_allocating(taxi_data, tmp_path):
    """Issue 12.4: 5*10^14 states crashed RecoveryMDP.build asking for 455 TiB. Now a
    CapacityError says how big it is and what would fit, before any allocation."""
    model = FactoredModel.from_dict(
        {
            "variables": {
                "a": {"size": 1000},
                "b": {"size": 500},
                "c": {"size": 1_000_000},
                "d": {"size": 1000},
            },
            "actions": {"names": ["l", "r"]},
            "dbn": {"default": {"a": ["a"], "b": ["b"], "c": ["c"], "d": ["d"]}},
            "abstractions": {"ab": ["a", "b"]},
        },
        source="huge.toml",
    )
    data = Dataset(model, [[0, 0, 0, 0]], [0], [[1, 0, 0, 0]])
    with pytest.raises(CapacityError, match=r"huge\.toml: the recovery MDP of 'ab' holds a value"):
        RecoveryMDP.build(model, data, "ab")
    with pytest.raises(CapacityError, match=r"500000000000000 states, about 13\.\d+ PiB.*room for"):
        RecoveryMDP.build(model, data, "ab")


def test_capacity_check_is_linear_in_actions():
    """Issue 12.4: 20,000 actions made ``check`` take 137 s (a quadratic action lookup and one
    sparse matrix per action per candidate); it now takes seconds. Not a timed test: a hang
    guard only."""
    names = [f"a{i}" for i in range(20_000)]
    model = FactoredModel.from_dict(
        {
            "variables": {"x": {"size": 5}, "y": {"size": 3}},
            "actions": {"names": names},
            "dbn": {"default": {"x": ["x"], "y": ["y"]}},
            "abstractions": {"xx": ["x"]},
        }
    )
    data = Dataset(model, [[0, 0], [1, 0]], [1, 7], [[1, 0], [2, 0]])
    from factored_reco import check_consistency

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = check_consistency(model, data)
    assert report.to_dict()["abstractions"]["xx"]["relevant_actions"] == ["a1", "a7"]


def test_capacity_deep_nesting_is_a_clean_error(tmp_path):
    """Issue 12.4: deeply nested TOML raised RecursionError from tomllib."""
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(
        ModelFileError, match=r"deep\.toml: not valid for a model file: nested too deep"
    ):
        load_model(path)


# ----------------------------------------------------------------------- 5. names


def _lake(actions) -> FactoredModel:
    """gymnasium's FrozenLake-v1 (4x4, not slippery) as a model with the given action names."""
    return FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": list(actions)},
            "dbn": {"default": {"row": ["row", "col"], "col": ["row", "col"]}},
            "abstractions": {"rc": ["row", "col"]},
        },
        source="lake.toml",
    )


def test_names_action_named_like_an_index_round_trips_through_csv(tmp_path):
    """Issue 12.5: with an action named "1", a CSV written by collect read back with actions
    silently changed (index vs name). Written as names (column action_name), it reads back
    exactly; an old ``action`` column where an entry is one action's name and another's
    index is refused as ambiguous."""
    from factored_reco import collect

    model = _lake(["1", "0", "3", "2"])  # FrozenLake: left, down, right, up
    data = collect(model, 30, seed=1, start="uniform")
    again = Dataset.load(data.save(tmp_path / "d.csv"), model)
    assert np.array_equal(again.actions, data.actions) and data.n_visited > 3
    assert (tmp_path / "d.csv").read_text().splitlines()[0].split(",")[2] == "action_name"
    old = (tmp_path / "d.csv").read_text().replace("action_name", "action", 1)
    with pytest.raises(DatasetError, match=r"line 2, column action: '.' is the name of action"):
        Dataset.from_csv(old, model)
    indices = old.split("\n")
    # an unambiguous old file (indices where no name is an index) still reads
    plain = _lake(["left", "down", "right", "up"])
    body = [
        ",".join(r.split(",")[:2] + [str(plain.actions.index("left"))] + r.split(",")[3:])
        for r in indices[1:]
        if r
    ]
    Dataset.from_csv("\n".join([indices[0]] + body) + "\n", plain)


ACCEPTED_NAMES = [
    "größe",
    "taxi row",
    "x-1",
    "1",
    "_",
    "é",
    "日本",
    "a.b",
    'a"b',
    "a\\b",
    "a'b",
    "x#y",
    "[x]",
    "a b c",
    "ü-ß",
    "naïve",
    "🚕",
    "a:b",
    "a/b",
    "x.y.z",
    "O'Neil",
    "tab_x",
    "π",
    "a{b}",
    "mañana",
    "x+y",
    "-x",
    "0x1f",
    "true",
    "inf",
    "nan",
    "A",
    "Ⅻ",
    "z\u00a0" + "z",
]


def test_names_every_accepted_name_round_trips_through_toml_and_csv(tmp_path):
    """Issue 12.5: model.save() wrote TOML that load_model rejected for 18 of 50 accepted
    names (non-ASCII bare keys, control characters). Every accepted name now reads back,
    from the TOML and from the CSV the tool writes."""
    from factored_reco._names import name_problem

    accepted = [n for n in ACCEPTED_NAMES if name_problem(n) is None]
    assert len(accepted) >= 30
    for i, name in enumerate(accepted):
        doc = {
            "model": {"name": f"m{i}", "description": 'two\nlines\t\x07 and a "quote"'},
            "variables": {name: {"values": [name, "v"]}, "other": {"size": 2}},
            "actions": {"names": [name, "go"]},
            "dbn": {
                "default": {name: [name], "other": ["other"]},
                "action": {name: {"other": [name, "other"]}},
            },
            "abstractions": {name + "!": [name]},
        }
        model = FactoredModel.from_dict(doc)
        back = load_model(model.save(tmp_path / f"m{i}.toml"))
        assert back.content_hash == model.content_hash, name
        data = Dataset(back, [[0, 1]], [0], [[1, 1]])
        again = Dataset.load(data.save(tmp_path / f"d{i}.csv"), back)
        assert np.array_equal(again.states, data.states) and again.actions.tolist() == [0], name


@pytest.mark.parametrize(
    "name,problem",
    [
        (" x", "leading or trailing whitespace"),
        ("x ", "leading or trailing whitespace"),
        ("a\nb", "control or non-printable"),
        ("red\x1b[31m", "control or non-printable"),
        ("a,b", "contains ','"),
        ("a=b", "contains '='"),
        ("action_name", "reserved"),
    ],
)
def test_names_that_cannot_round_trip_are_refused(name, problem):
    """Issue 12.5: names with leading/trailing spaces or control characters could not be read
    back from the CSV the tool wrote; now they are refused with the rule."""
    doc = {
        "variables": {name: {"size": 2}},
        "actions": {"names": ["go"]},
        "dbn": {"default": {name: [name]}},
    }
    with pytest.raises(ModelFileError, match=problem) as info:
        FactoredModel.from_dict(doc, source="m.toml")
    assert str(info.value).isprintable()


def test_names_abstraction_named_like_a_variable_is_refused():
    """Issue 12.5: ``x = ["y"]`` was accepted and ``solve --abstraction x`` silently solved
    ``["y"]``."""
    doc = {
        "variables": {"x": {"size": 2}, "y": {"size": 2}},
        "actions": {"names": ["go"]},
        "dbn": {"default": {"x": ["x"], "y": ["y"]}},
        "abstractions": {"x": ["y"]},
    }
    with pytest.raises(
        ModelFileError, match=r"\[abstractions\] x: is named like the variable 'x' but keeps y"
    ):
        FactoredModel.from_dict(doc, source="m.toml")
    doc["abstractions"] = {"x": ["x"]}  # harmless: the same set
    assert FactoredModel.from_dict(doc).abstraction("x") == ("x",)


def test_names_errors_print_no_terminal_control_codes(tmp_path, capsys):
    """Issue 12.5: names with newlines or escape sequences printed raw control codes."""
    path = tmp_path / "m.toml"
    path.write_text(
        '[variables]\n"bad\\u001b[2J\\nname" = { size = 2 }\n[actions]\nnames = ["go"]\n'
        '[dbn.default]\n"bad\\u001b[2J\\nname" = []\n'
    )
    code, _, err = in_process(capsys, "check", str(path))
    line = one_error_line(err, "check")
    assert code == 2 and "\x1b" not in err and "\\x1b[2J\\nname" in line
    weird = tmp_path / "new\nline\x1b[31m.npz"
    code, _, err = in_process(
        capsys, "solve", "taxi", "--data", str(weird), "--abstraction", "xy", "-o", "x.npz"
    )
    assert code == 2 and "\\nline\\x1b[31m.npz: no such data set file" in one_error_line(
        err, "solve"
    )


# -------------------------------------------------------------------- 6. data sets


def _valid_csv(taxi_data) -> list[str]:
    return taxi_data.select(np.arange(5)).to_csv().splitlines()


def _npy(shape, dtype="<i8", data=b"") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + data


def test_datasets_damaged_files_are_one_error(tmp_path, taxi_data):
    """Issue 12.6: a corrupt deflate stream (zlib.error), a 2-byte file ``PK`` (reported as
    "object arrays"), a truncated archive, a directory named like a data set."""
    good = taxi_data.save(tmp_path / "good.npz").read_bytes()
    damaged = bytearray(good)
    damaged[120:180] = bytes(60)
    cases = {
        "deflate.npz": bytes(damaged),
        "pk.npz": b"PK",
        "cut.npz": good[: len(good) // 3],
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(
            DatasetError, match=rf"{name}: not a readable \.npz file \(damaged zip archive"
        ):
            Dataset.load(tmp_path / name, "taxi")
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(DatasetError, match=r"dir\.npz: is a directory, not a data set file"):
        Dataset.load(tmp_path / "dir.npz", "taxi")


def test_datasets_declared_shapes_are_checked_before_reading(tmp_path):
    """Issue 12.6: an .npy header claiming 10^10 rows with 64 bytes of data allocated
    gigabytes before failing."""
    for name, shape, extra in (
        ("liar.npz", (10**10, 4), "declares 10000000000 rows; at most 2147483648"),
        (
            "short.npz",
            (1000, 4),
            r"declares shape \(1000, 4\) of int64 \(32000 bytes\) but the archive holds 64",
        ),
    ):
        with zipfile.ZipFile(tmp_path / name, "w") as zf:
            for key in ("states", "actions", "next_states"):
                zf.writestr(f"{key}.npy", _npy(shape, data=bytes(64)))
        with pytest.raises(DatasetError, match=extra):
            Dataset.load(tmp_path / name, "taxi")


def test_datasets_zip_bomb_under_a_memory_limit(tmp_path, taxi_data):
    """Issue 12.6: a 6 MB zip bomb allocated gigabytes. Under ``ulimit -v`` 768 MiB, which a
    real solve fits in, a 4 MB archive declaring 720 MB of arrays is refused against the
    memory available, before any array is read."""
    rows = 10_000_000
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key, shape in (("states", (rows, 4)), ("next_states", (rows, 4)), ("actions", (rows,))):
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                fh.write(_npy(shape))
                total = int(np.prod(shape)) * 8
                chunk = bytes(1 << 24)
                for _ in range(total // len(chunk)):
                    fh.write(chunk)
                fh.write(bytes(total % len(chunk)))
    assert path.stat().st_size < 8 * 2**20
    good = taxi_data.save(tmp_path / "good.npz")

    def solve_under_limit(data: Path) -> subprocess.CompletedProcess:
        code = textwrap.dedent(
            f"""
            import resource, sys
            resource.setrlimit(resource.RLIMIT_AS, (768 * 2**20, 768 * 2**20))
            from factored_reco.cli import main
            sys.exit(main(["solve", "taxi", "--data", {str(data)!r}, "--abstraction", "xy",
                           "-o", {str(tmp_path / "s.npz")!r}]))
            """
        )
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV
        )

    assert solve_under_limit(good).returncode == 0
    res = solve_under_limit(path)
    assert res.returncode == 2, res.stderr
    line = one_error_line(res.stderr, "solve")
    assert "bomb.npz: the arrays need 687 MiB, and checking them about as much again" in line
    assert "memory available" in line


@pytest.mark.parametrize(
    "field,message",
    [
        ("1" * 20, r"line 3, column x: '11111111111111111111' is not an integer"),
        ("٣", r"line 3, column x: '٣' is not an integer \(ASCII digits\)"),
        ("３", r"line 3, column x: '３' is not an integer"),
        ("0_3", r"line 3, column x: '0_3' is not an integer"),
        ("3\x00", r"line 3, column x: '3\\x00' is not an integer"),
        ("x" * 200_000, r"line 3: not valid CSV \(field larger than field limit"),
    ],
    ids=["20-digits", "arabic-indic", "fullwidth", "underscore", "nul", "huge-field"],
)
def test_datasets_csv_fields(taxi_data, field, message):
    """Issue 12.6: a 20-digit integer (OverflowError), a 200,000-character field (_csv.Error),
    and ``٣``, ``３``, ``0_3``, ``3\\0`` read as 3."""
    lines = _valid_csv(taxi_data)
    cells = lines[2].split(",")
    cells[1] = field
    lines[2] = ",".join(cells)
    with pytest.raises(DatasetError, match=message):
        Dataset.from_csv("\n".join(lines) + "\n", "taxi", source="d.csv")


def test_datasets_csv_line_numbers_count_blank_lines(taxi_data):
    """Issue 12.6: the CSV line number was off by one after a blank line."""
    lines = _valid_csv(taxi_data)
    cells = lines[3].split(",")
    cells[1] = "zz"
    text = "\n".join([lines[0], lines[1], "", lines[2], ",".join(cells)]) + "\n"
    with pytest.raises(DatasetError, match=r"d\.csv: line 5, column x: 'zz'"):
        Dataset.from_csv(text, "taxi", source="d.csv")
    cells[1] = "9"
    text = "\n".join([lines[0], "", "", lines[1], ",".join(cells)]) + "\n"
    with pytest.raises(DatasetError, match=r"d\.csv: line 5: states\[1, 1\] \(x\) = 9 is outside"):
        Dataset.from_csv(text, "taxi", source="d.csv")


def test_datasets_unsigned_values_are_not_wrapped():
    """Issue 12.6: a uint64 of 2^64-1 was reported as -1."""
    big = np.array([[2**64 - 1, 0, 0, 0]], dtype=np.uint64)
    with pytest.raises(
        DatasetError, match=r"states\[0, 0\] \(y\) = 18446744073709551615 is outside"
    ):
        Dataset("taxi", big, [0], [[0, 0, 0, 0]])
    with pytest.raises(DatasetError, match=r"actions\[0\] = 18446744073709551615 does not fit"):
        Dataset("taxi", [[0, 0, 0, 0]], np.array([2**64 - 1], dtype=np.uint64), [[0, 0, 0, 0]])
    ok = Dataset(
        "taxi",
        np.array([[1, 2, 3, 0]], dtype=np.uint8),
        np.array([2], dtype=np.uint64),
        [[1, 3, 3, 0]],
    )
    assert ok.states.dtype == np.int64 and ok.actions.tolist() == [2]


# ------------------------------------------------------------------- 7. API misuse


@pytest.fixture(scope="module")
def taxi_agent(taxi_model, taxi_data):
    return RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=0)


@pytest.mark.parametrize(
    "state,message",
    [
        ([0, 5, 0, 0], r"state\[1\] \(x\) = 5 is outside the domain 0\.\.4"),
        ([0, -1, 0, 0], r"state\[1\] \(x\) = -1 is outside the domain 0\.\.4"),
        (
            [0, 1, 0, 0, 0],
            r"state must have 4 values \(y, x, passenger, destination\); got shape \(5,\)",
        ),
        ([0, 1, 0], r"state must have 4 values"),
        (None, r"state must be a sequence of 4 values"),
        ([0, 1.5, 0, 0], r"state\[1\] \(x\) = 1\.5 is not a value index"),
        ([0, float("nan"), 0, 0], r"state\[1\] \(x\) is nan; values must be finite"),
        ([True, False, True, False], r"state must hold numbers .*got dtype bool"),
        ("0,1,0,0", r"state must be a sequence of 4 values"),
        (np.array([0, 2**64 - 1, 0, 0], dtype=np.uint64), r"= 18446744073709551615 is outside"),
    ],
    ids=["alias", "negative", "extra", "short", "none", "float", "nan", "bool", "string", "uint64"],
)
def test_api_misuse_states_are_checked(taxi_agent, state, message):
    """Issue 12.7: ``act([0, 5, 0, 0])`` on taxi silently aliased to another state; a
    negative value returned REQUEST; an extra value was ignored; short states, None, floats
    and unsigned dtypes gave raw numpy errors."""
    with pytest.raises(ParameterError, match=message):
        taxi_agent.act(state)
    with pytest.raises(ParameterError):
        taxi_agent.explain(state)
    sol = taxi_agent.solutions_[0]
    for method in (sol.value, sol.policy, sol.recoverable, taxi_agent.act_batch):
        with pytest.raises(ParameterError):
            method(state if state is None or isinstance(state, str) else [state])
    with pytest.raises(ParameterError):
        taxi_agent.model.format_state(state)


def test_api_misuse_states_are_checked_by_every_tabular_agent(taxi_model, taxi_data):
    """Issue 12.7, every policy: the baselines encoded unchecked states too (an out-of-domain
    value aliased to another state's action)."""
    from factored_reco import FactoredBatchRL, ImitationPolicy, NearestNeighborPolicy, OptimalExpert
    from factored_reco.envs.taxi import taxi_dynamics

    agents = [
        ImitationPolicy(seed=0).fit(taxi_data),
        NearestNeighborPolicy(taxi_model, seed=0).fit(taxi_data),
        FactoredBatchRL(taxi_model).fit(taxi_data),
        OptimalExpert(taxi_dynamics()).bind(taxi_model),
    ]
    for agent in agents:
        name = type(agent).__name__
        assert agent.act([0, 1, 2, 1]) in range(-1, 6), name
        with pytest.raises(ParameterError, match=r"state\[1\] \(x\) = 5 is outside"):
            agent.act([0, 5, 0, 0])
        with pytest.raises(ParameterError, match=r"states\[1, 0\] \(y\) = -1 is outside"):
            agent.act_batch([[0, 1, 2, 1], [-1, 0, 0, 0]])
        with pytest.raises(ParameterError, match="must have shape"):
            agent.act_batch([[0, 1, 2]])


def test_api_misuse_integral_floats_and_unsigned_states_are_accepted(taxi_agent):
    """Issue 12.7: integral floats (``2.0``) and unsigned dtypes are value indices."""
    s = [0, 1, 2, 1]
    a = taxi_agent.act(s)
    assert taxi_agent.act([0.0, 1.0, 2.0, 1.0]) == a or taxi_agent.greedy is False
    assert taxi_agent.model.format_state(
        np.array(s, dtype=np.uint8)
    ) == taxi_agent.model.format_state(s)
    sol = taxi_agent.solutions_[-1]
    assert sol.value([[0.0, 1.0, 2.0, 1.0]]) == sol.value([s])


def test_api_misuse_solver_parameters(taxi_model, taxi_data, rainy_model, rainy_data):
    """Issue 12.7: ``solve(max_iter=0)`` returned wrong values without a word, ``tol=nan``
    ran 100,000 sweeps, ``gamma="0.9"`` was a TypeError."""
    mdp = RecoveryMDP.build(taxi_model, taxi_data, "xy")
    for kwargs, message in (
        ({"max_iter": 0}, r"max_iter must be an integer >= 1; got int 0"),
        ({"max_iter": 2.5}, r"max_iter must be an integer >= 1; got float 2\.5"),
        ({"tol": float("nan")}, r"tol must be a finite number > 0; got float nan"),
        ({"tol": -1.0}, r"tol must be a finite number > 0"),
        ({"gamma": "0.9"}, r"gamma must be a number with 0 < gamma < 1; got str '0\.9'"),
        ({"gamma": float("nan")}, r"gamma must be a number with 0 < gamma < 1; got float nan"),
        ({"gamma": True}, r"gamma must be a number"),
    ):
        with pytest.raises(ParameterError, match=message):
            mdp.solve(**kwargs)
    assert isinstance(ParameterError("x"), TypeError) and isinstance(
        ParameterError("x"), ValueError
    )
    assert mdp.solve(max_iter=3.0).converged  # integral float accepted (BFS: no sweeps)
    stochastic = RecoveryMDP.build(rainy_model, rainy_data, "xy")
    with pytest.warns(ConvergenceWarning, match=r"stopped at max_iter=2 sweeps before converging"):
        sol = stochastic.solve(0.95, max_iter=2)
    assert not sol.converged
    with pytest.raises(ParameterError, match="data must be a Dataset"):
        RecoveryMDP.build(taxi_model, "expert.npz", "xy")


# ------------------------------------------------------------ 8. tampered archives


def _rewrite(
    path: Path, out: Path, *, meta=None, arrays=None, sign: bool = True, raw_meta=None
) -> Path:
    """A copy of a saved file with metadata or arrays changed; ``sign``: recompute the checksum
    (so that the invariants, not the checksum, must catch the change)."""
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    stored = json.loads(content.pop(META_KEY).tobytes())
    m = stored if meta is None else meta
    content.update(arrays or {})
    if sign:
        m["checksum"]["digest"] = content_checksum(m, content)
    text = raw_meta if raw_meta is not None else json.dumps(m).encode()
    content[META_KEY] = np.frombuffer(text, dtype=np.uint8)
    np.savez(out, **content)
    return out


@pytest.fixture(scope="module")
def saved(taxi_model, taxi_data, rainy_model, rainy_data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("saved")
    sol = RecoveryMDP.build(taxi_model, taxi_data, "xy").solve(0.95)
    vi = RecoveryMDP.build(rainy_model, rainy_data, "xy").solve(0.95)
    agent = RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=0)
    return {
        "sol": save_solution(sol, folder / "sol.npz"),
        "vi": save_solution(vi, folder / "vi.npz"),
        "agent": save_agent(agent, folder / "agent.npz"),
        "solution": sol,
    }


def _tampered_solution_cases(saved):
    sol = saved["solution"]
    values = sol.values.copy()
    values[3, 4] = np.nan
    above = sol.values.copy()
    above[0, 0] = 1.5
    probs = np.load(saved["vi"])["transition_prob"].copy()
    probs[0] *= 0.5  # a row that no longer sums to 1
    policy = sol.policy_table.copy()
    r, c = np.argwhere(sol.distance > 1)[0]
    policy[r, c] = (policy[r, c] + 1) % 6
    meta = read_metadata(saved["sol"])
    gamma5 = json.loads(json.dumps(meta))
    gamma5["solution"]["gamma"] = 5
    gamma_nan = json.loads(json.dumps(meta))
    gamma_nan["solution"]["gamma"] = float("nan")
    other = json.loads(json.dumps(meta))
    other["solution"]["variables"] = ["y", "x", "passenger"]
    return [
        (
            "values-nan",
            "sol",
            {"arrays": {"values": values}},
            r"values\[3, 4\] = nan is not a value in \[0, 1\]",
        ),
        (
            "values-above-1",
            "sol",
            {"arrays": {"values": above}},
            r"values\[0, 0\] = 1\.5 is not a value in \[0, 1\]",
        ),
        (
            "rows-not-summing-to-1",
            "vi",
            {"arrays": {"transition_prob": probs}},
            r"transition_\* are not the maximum-likelihood transitions",
        ),
        (
            "gamma-5",
            "sol",
            {"meta": gamma5},
            r"solution\.gamma = 5 is not a finite number in \(0\.0, 1\.0\)",
        ),
        ("gamma-nan", "sol", {"meta": gamma_nan}, r"solution\.gamma = nan is not a finite number"),
        (
            "abstraction-disagrees",
            "sol",
            {"meta": other},
            r"array 'values' has shape \(25, 20\); the model needs \(125, 4\)",
        ),
        (
            "policy-entry",
            "sol",
            {"arrays": {"policy_table": policy}},
            r"policy_table\[\d+, \d+\] = \d does not move one step closer to S_D",
        ),
    ]


def test_tampered_archives_break_an_invariant_even_when_re_signed(saved, tmp_path):
    """Issue 12.8: damaged files loaded silently with values NaN or above 1, transition rows
    not summing to 1, gamma 5 or NaN, abstractions disagreeing with the stored solutions and
    a changed policy entry. Each is a PersistenceError naming what is wrong, even with a
    recomputed checksum."""
    for name, which, change, message in _tampered_solution_cases(saved):
        out = tmp_path / f"{name}.npz"
        meta = change.get("meta")
        if meta is not None:
            meta = json.loads(json.dumps(meta))
        _rewrite(saved[which], out, meta=meta, arrays=change.get("arrays"))
        with pytest.raises(PersistenceError, match=message):
            load_solution(out, "taxi_rainy" if which == "vi" else "taxi")


def test_tampered_archives_checksum_catches_any_other_change(saved, tmp_path):
    """Issue 12.8: a change that breaks no invariant (a policy entry swapped for another one
    step closer, a metadata field) is caught by the content checksum."""
    sol = saved["solution"]
    mdp = sol.mdp
    # find a pair with two actions one step closer: swapping them keeps every invariant
    policy = sol.policy_table.copy()
    from factored_reco.recovery.solve import _deterministic_successors

    succ = _deterministic_successors(mdp.transitions, mdp.n_abstract)
    swapped = False
    for r, c in np.argwhere(sol.distance > 0):
        for a in range(6):
            nxt = succ[a, r]
            if (
                a != policy[r, c]
                and nxt < mdp.n_abstract
                and sol.distance[nxt, c] == sol.distance[r, c] - 1
            ):
                policy[r, c] = a
                swapped = True
                break
        if swapped:
            break
    assert swapped
    _rewrite(saved["sol"], tmp_path / "resigned.npz", arrays={"policy_table": policy})
    load_solution(tmp_path / "resigned.npz", "taxi")  # every invariant holds
    _rewrite(saved["sol"], tmp_path / "swap.npz", arrays={"policy_table": policy}, sign=False)
    with pytest.raises(
        PersistenceError, match=r"swap\.npz: content checksum mismatch .*changed or damaged"
    ):
        load_solution(tmp_path / "swap.npz", "taxi")
    meta = read_metadata(saved["agent"])
    meta["library_version"] = "9.9"
    _rewrite(saved["agent"], tmp_path / "meta.npz", meta=meta, sign=False)
    with pytest.raises(PersistenceError, match="content checksum mismatch"):
        load_agent(tmp_path / "meta.npz", "taxi")


def test_tampered_archives_agents(saved, tmp_path, taxi_data):
    """Issue 12.8, agents: solutions that are not the agent's abstractions, a solution of
    another data set, and damaged bytes (zlib.error, AttributeError, RecursionError ...)."""
    meta = read_metadata(saved["agent"])
    m = json.loads(json.dumps(meta))
    m["agent"]["abstractions"] = [["y"], ["y", "x"], ["y", "x", "destination"]]
    _rewrite(saved["agent"], tmp_path / "abs.npz", meta=m)
    with pytest.raises(
        PersistenceError, match=r"the solutions are for .* but the agent's abstractions"
    ):
        load_agent(tmp_path / "abs.npz", "taxi")
    # a solution relabelled to other variables of the same sizes is consistent in itself, but
    # not with the agent's data set
    m = json.loads(json.dumps(meta))
    i = [s["variables"] for s in m["solutions"]].index(["y", "x"])
    m["solutions"][i]["variables"] = ["y", "passenger"]
    m["agent"]["abstractions"] = [s["variables"] for s in m["solutions"]]
    _rewrite(saved["agent"], tmp_path / "relabel.npz", meta=m)
    with pytest.raises(
        PersistenceError, match=rf"solution{i}\.abstract_states does not match the saved data set"
    ):
        load_agent(tmp_path / "relabel.npz", "taxi")
    with np.load(saved["agent"]) as npz:
        states = npz["data.states"].copy()
    states[0, 3] = (states[0, 3] + 1) % 4
    _rewrite(saved["agent"], tmp_path / "data.npz", arrays={"data.states": states})
    with pytest.raises(
        PersistenceError, match="does not match the saved data set|imitation.action_counts"
    ):
        load_agent(tmp_path / "data.npz", "taxi")
    good = Path(saved["agent"]).read_bytes()
    for i, spot in enumerate((200, len(good) // 2, len(good) - 400)):
        bad = bytearray(good)
        bad[spot : spot + 16] = bytes(16)
        (tmp_path / f"bytes{i}.npz").write_bytes(bytes(bad))
        with pytest.raises(PersistenceError):
            load_agent(tmp_path / f"bytes{i}.npz", "taxi")
    deep = json.loads(json.dumps(meta))
    deep["agent"]["abstractions"] = "DEEP"
    raw = json.dumps(deep).replace('"DEEP"', "[" * 3000 + "]" * 3000).encode()
    _rewrite(saved["agent"], tmp_path / "deep.npz", sign=False, raw_meta=raw)
    with pytest.raises(PersistenceError):
        load_agent(tmp_path / "deep.npz", "taxi")


def test_tampered_archives_version_1_files_still_load(saved, tmp_path):
    """Format 2 added the checksum; a version-1 file (no checksum) loads with every invariant
    checked."""
    meta = read_metadata(saved["sol"])
    del meta["checksum"]
    meta["format_version"] = 1
    _rewrite(saved["sol"], tmp_path / "v1.npz", meta=meta, sign=False)
    again = load_solution(tmp_path / "v1.npz", "taxi")
    assert np.array_equal(again.values, saved["solution"].values)
    meta["format_version"] = 2
    _rewrite(saved["sol"], tmp_path / "v2.npz", meta=meta, sign=False)
    with pytest.raises(PersistenceError, match="has no sha256 content checksum"):
        load_solution(tmp_path / "v2.npz", "taxi")


# ----------------------------------------------------------- 9. experiment folders


SLOW_RUN = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from factored_reco.experiments.runner import run_tasks, check_run_config, folder_lock

    out, tag, delay, n_jobs = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    pids = Path(out).parent / f"pids-{tag}"
    pids.mkdir(exist_ok=True)

    def fn(task):
        (pids / str(os.getpid())).touch()
        time.sleep(delay)
        return [{"tag": tag, "i": task["i"]}]

    with folder_lock(out):
        check_run_config(out, {"tag": tag})
        run_tasks(fn, [{"i": i} for i in range(6)], out_dir=out, n_jobs=n_jobs, progress=False)
    """
)


def _start(script: Path, out: Path, tag: str, delay: float, n_jobs: int = 1) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(script), str(out), tag, str(delay), str(n_jobs)],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _wait_for(cond, timeout=60.0, proc=None):
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None:
            assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_experiment_folders_two_runs_cannot_share_a_folder(tmp_path):
    """Issue 12.9: two runs with different configurations started together could both exit 0,
    leaving the config.json of one and the results.csv of the other. The second run now fails
    at once naming the holder; after the first ends, the folder is consistent."""
    from factored_reco.experiments._lock import folder_lock

    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    first = _start(script, out, "A", 0.3)
    _wait_for(
        lambda: (
            (out / ".lock").exists()
            and (tmp_path / "pids-A").exists()
            and any((tmp_path / "pids-A").iterdir())
        ),
        proc=first,
    )
    with pytest.raises(
        ConfigError,
        match=rf"out: another run is using this output folder \(process {first.pid} on .*started .*command",
    ):
        with folder_lock(out):
            pass
    second = _start(script, out, "B", 0.0)
    assert (
        second.wait(timeout=60) == 1
        and "another run is using this output folder" in second.stderr.read().decode()
    )
    assert first.wait(timeout=60) == 0
    assert json.loads((out / "config.json").read_text()) == {"tag": "A"}
    assert (out / "results.csv").read_text().splitlines()[1].startswith("A,")


def test_experiment_folders_stale_lock_of_a_dead_run_is_taken_over(tmp_path):
    """Issue 12.9: a lock left by a killed run does not block the next one."""
    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    first = _start(script, out, "A", 30.0)
    _wait_for(
        lambda: (tmp_path / "pids-A").exists() and any((tmp_path / "pids-A").iterdir()), proc=first
    )
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(timeout=30)
    assert json.loads((out / ".lock").read_text())["pid"] == first.pid  # left behind
    second = _start(script, out, "A", 0.0)
    assert second.wait(timeout=60) == 0, second.stderr.read().decode()
    assert len((out / "results.csv").read_text().splitlines()) == 7


@pytest.mark.parametrize(
    "content",
    [
        b"[]",
        b"{}",
        b"5",
        b"\xff\xfe not utf-8",
        b'[{"tag": "A"}]',
        b'{"format": "factored_reco.part", "version": 1, "task": {"i": 99}, "rows": []}',
    ],
    ids=["empty-list", "empty-object", "number", "not-utf8", "missing-column", "other-task"],
)
def test_experiment_folders_invalid_parts_are_run_again(tmp_path, content):
    """Issue 12.9: a part holding ``[]``/``{}`` was trusted and rows were lost; ``5`` or
    non-UTF-8 bytes crashed. Parts are validated against the schema and rerun."""
    from factored_reco.experiments.runner import PARTS_DIR, run_tasks, task_key

    def fn(task):
        return [{"tag": "A", "i": task["i"]}]

    tasks = [{"i": i} for i in range(3)]
    expected = run_tasks(fn, tasks, out_dir=tmp_path / "ref", progress=False, columns=("tag", "i"))
    out = tmp_path / "out"
    (out / PARTS_DIR).mkdir(parents=True)
    (out / PARTS_DIR / f"{task_key(tasks[1])}.json").write_bytes(content)
    rows = run_tasks(fn, tasks, out_dir=out, progress=False, columns=("tag", "i"))
    assert rows == expected
    assert (out / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()


def test_experiment_folders_workers_exit_when_the_run_is_killed(tmp_path):
    """Issue 12.9: after SIGKILL of the main process (only), loky workers stayed alive for
    90 s or more. They now exit within seconds."""
    script = tmp_path / "run.py"
    script.write_text(SLOW_RUN)
    out = tmp_path / "out"
    run = _start(script, out, "W", 60.0, n_jobs=2)
    pids_dir = tmp_path / "pids-W"
    _wait_for(
        lambda: pids_dir.exists() and len(list(pids_dir.iterdir())) >= 2, timeout=120, proc=run
    )
    workers = [int(p.name) for p in pids_dir.iterdir()]
    assert run.pid not in workers
    os.kill(run.pid, signal.SIGKILL)  # the main process only, not its group
    run.wait(timeout=30)

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        status = Path(f"/proc/{pid}/status")
        return not (status.exists() and "zombie" in status.read_text())

    try:
        _wait_for(lambda: not any(alive(p) for p in workers), timeout=20)
    finally:
        try:
            os.killpg(run.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ----------------------------------------------------------------------- security


def test_security_no_loader_unpickles(saved, tmp_path, taxi_data, taxi_model, monkeypatch):
    """Nothing a user hands us runs code: with pickle.load/loads/Unpickler patched to raise,
    every tabular artefact kind loads (model file, data sets .npz/.csv, solutions, RECO and
    Dynamic RECO agents, imitation policies)."""
    from factored_reco import DynamicReco, ImitationPolicy

    files = {
        "model": taxi_model.save(tmp_path / "m.toml"),
        "npz": taxi_data.save(tmp_path / "d.npz"),
        "csv": taxi_data.save(tmp_path / "d.csv"),
        "dynamic": save_agent(DynamicReco(taxi_model, taxi_data, seed=1), tmp_path / "dyn.npz"),
        "imitation": save_agent(ImitationPolicy(seed=2).fit(taxi_data), tmp_path / "pi.npz"),
    }

    def refuse(*args, **kwargs):
        raise AssertionError("a loader unpickled")

    class Refusing(pickle.Unpickler):
        def __init__(self, *args, **kwargs):
            refuse()

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "Unpickler", Refusing)
    model = load_model(files["model"])
    Dataset.load(files["npz"], model)
    Dataset.load(files["csv"], model)
    load_solution(saved["sol"], "taxi")
    load_solution(saved["vi"], "taxi_rainy")
    assert type(load_agent(saved["agent"], "taxi")).__name__ == "RecoAgent"
    assert type(load_agent(files["dynamic"], "taxi")).__name__ == "DynamicReco"
    assert type(load_agent(files["imitation"], "taxi")).__name__ == "ImitationPolicy"
    # a pickled object array in a data set or a saved file is refused, not loaded
    buf = io.BytesIO()
    np.savez(
        buf, states=np.array([object()], dtype=object), actions=np.zeros(1), next_states=np.zeros(1)
    )
    (tmp_path / "pickled.npz").write_bytes(buf.getvalue())
    with pytest.raises(DatasetError, match="would need pickle"):
        Dataset.load(tmp_path / "pickled.npz", "taxi")


def test_security_no_continuous_loader_unpickles(tmp_path, monkeypatch):
    """The continuous artefacts too (issue 16 made them pickle-free): a continuous RECO agent,
    its imitation network, transition model and PPO policy, and a continuous data set, load
    with pickle and torch.load patched to raise."""
    pytest.importorskip("torch")
    import torch

    from factored_reco import NavigationExpert
    from factored_reco.continuous.agent import ContinuousReco
    from factored_reco.continuous.imitation import ContinuousImitation
    from factored_reco.continuous.recovery import PPORecovery
    from factored_reco.continuous.transition import AbstractTransition
    from factored_reco.data.collection import collect_navigation

    data = collect_navigation(NavigationExpert(), 6, seed=3)
    agent = ContinuousReco(
        "navigation",
        ["x", "y"],
        ppo_timesteps=128,
        ppo_kwargs={"n_envs": 2, "n_steps": 32, "batch_size": 32},
        imitation_epochs=5,
        transition_epochs=5,
        seed=1,
    ).fit(data)
    files = {
        ContinuousReco.load: agent.save(tmp_path / "agent.npz"),
        ContinuousImitation.load: agent.imitation_.save(tmp_path / "imitation.npz"),
        AbstractTransition.load: agent.transition_.save(tmp_path / "transition.npz"),
        PPORecovery.load: agent.recovery_.save(tmp_path / "recovery.npz"),
    }
    npz, csv = data.save(tmp_path / "d.npz"), data.save(tmp_path / "d.csv")

    def refuse(*args, **kwargs):
        raise AssertionError("a loader unpickled")

    class Refusing(pickle.Unpickler):
        def __init__(self, *args, **kwargs):
            refuse()

    for target, name, value in (
        (pickle, "load", refuse),
        (pickle, "loads", refuse),
        (pickle, "Unpickler", Refusing),
        (torch, "load", refuse),
    ):
        monkeypatch.setattr(target, name, value)
    loaded = {loader: loader(path) for loader, path in files.items()}
    states = data.states[:50]
    np.testing.assert_array_equal(
        loaded[ContinuousReco.load].decide_batch(states)[0], agent.decide_batch(states)[0]
    )
    for path in (npz, csv):
        assert len(Dataset.load(path, "navigation")) == len(data)
