"""Output paths: only regular files are replaced, atomically; folders, special files,
standard output and unwritable places each give one line and exit 2; no output may be an
input or another output."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel
from factored_reco.exceptions import PathError
from tests.clitools import ROOT, in_process, one_error_line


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
    """``-o`` at a FIFO, a symlink or a device replaced it with a regular file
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
    """``--out`` naming a file, and a folder where a file belongs."""
    folder, data = taxi_files
    (folder / "afile").write_text("x")
    code, _, err = in_process(capsys, "experiment", "taxi", "--out", str(folder / "afile"))
    assert code == 2 and "is a regular file, not a folder" in one_error_line(err, "experiment")
    code, _, err = in_process(capsys, "check", "taxi", "--data", str(data), "-o", str(folder))
    assert code == 2 and "is a directory, not a regular file" in one_error_line(err, "check")
    assert sorted(p.name for p in folder.iterdir()) == ["afile", "d.npz"]


def test_the_default_output_folder_is_checked_like_out(tmp_path, capsys, monkeypatch):
    """Without ``--out`` the folder ``results/NAME`` gets the checks ``--out`` gets, before any work."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "taxi").write_text("x")
    code, _, err = in_process(capsys, "experiment", "taxi", "--quick")
    assert code == 2 and "results/taxi: is a regular file, not a folder" in one_error_line(
        err, "experiment"
    )
    # a model file lying in the default folder under a name the experiment writes
    (tmp_path / "results" / "taxi").unlink()
    (tmp_path / "results" / "taxi").mkdir()
    model = tmp_path / "results" / "taxi" / "summary.md"
    model.write_bytes((ROOT / "factored_reco" / "models" / "taxi.toml").read_bytes())
    code, _, err = in_process(capsys, "experiment", str(model), "--quick")
    line = one_error_line(err, "experiment")
    assert code == 2 and "the default output folder (no --out) would write summary.md" in line
    assert sorted(p.name for p in model.parent.iterdir()) == ["summary.md"]


def test_output_paths_stdout(taxi_files, capsys):
    """``-o -`` writes text to standard output (report, CSV data set, model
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
    """a read-only folder (PermissionError) and an unreadable input gave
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
    """the temporary file lives in the target's folder (a rename, never a copy
    across file systems) and a failed write leaves nothing behind."""
    from factored_reco._io import atomic_write

    seen = []

    def write(tmp):
        seen.append(Path(tmp).parent)
        raise OSError(28, "No space left on device")

    with pytest.raises(PathError, match=r"out\.txt: cannot write: No space left on device"):
        atomic_write(tmp_path / "out.txt", write)
    assert seen == [tmp_path] and list(tmp_path.iterdir()) == []


# ------------------------------------------------------- inputs are never outputs


@pytest.fixture
def alias_world(tmp_path, taxi_data):
    """A folder with a data set (and links to it), a model file named like a data set, and
    an experiment folder holding a model file at one of the names the experiment writes."""
    data = taxi_data.select(np.arange(60)).save(tmp_path / "in.npz")
    (tmp_path / "link.npz").symlink_to(data)
    os.link(data, tmp_path / "hard.npz")
    model_text = (ROOT / "models" / "taxi.toml").read_bytes()
    (tmp_path / "m.csv").write_bytes(model_text)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(model_text)
    return tmp_path


ALIASES = [
    ("check", ["check", "taxi", "--data", "in.npz", "-o", "in.npz"], "-o names the input --data"),
    ("check", ["check", "taxi", "--data", "link.npz", "-o", "./in.npz"], "names the input --data"),
    (
        "solve",
        ["solve", "taxi", "--data", "in.npz", "--abstraction", "xy", "-o", "sub/../hard.npz"],
        "names the input --data",
    ),
    ("collect", ["collect", "m.csv", "--trajectories", "2", "-o", "m.csv"], "the input MODEL"),
    (
        "learn-dbn",
        ["learn-dbn", "taxi", "--data", "in.npz", "-o", "l.toml", "--report", "./l.toml"],
        "--report and -o",
    ),
    (
        "learn-dbn",
        ["learn-dbn", "taxi", "--data", "in.npz", "--explore", "link.npz", "-o", "in.npz"],
        "names the input --data",
    ),
    (
        "play",
        ["play", "taxi", "--data", "in.npz", "--record", "s.npz", "--save-data", "./s.npz"],
        "--save-data and --record",
    ),
    (
        "play",
        ["play", "taxi", "--data", "in.npz", "--replay", "in.npz", "--record", "hard.npz"],
        "",
    ),
    (
        "grid-taxi",
        ["grid-taxi", "g.npz", "--width", "3", "--height", "2", "--trajectories", "2"],
        "name the same file",
    ),
    (
        "experiment",
        ["experiment", "out/results.csv", "--out", "out", "--trials", "1"],
        "--out would write results.csv over the input MODEL",
    ),
    (
        "experiment",
        ["experiment", "taxi", "--set", "model=out/results.csv", "--out", "./out"],
        "over the input --set model",
    ),
    (
        "check",
        ["check", "taxi", "--data", "in.npz", "--plot", "p", "-o", "p/consistency_coverage.png"],
        "which --plot writes into p",
    ),
]


@pytest.mark.parametrize(
    "command,args,message", ALIASES, ids=[f"{a[0]}-{i}" for i, a in enumerate(ALIASES)]
)
def test_an_output_that_names_an_input_or_another_output_is_refused(
    alias_world, capsys, monkeypatch, command, args, message
):
    """``check --data in.csv -o in.csv`` replaced the data with the report (exit 0), and
    ``learn-dbn -o l.toml --report l.toml`` or ``play --record s.npz --save-data s.npz`` kept
    only the last output. Every command resolves its paths first (links, ``..``, hard links)
    and refuses the clash with one line, before any work: nothing changes."""
    monkeypatch.chdir(alias_world)
    before = {p: p.read_bytes() for p in alias_world.rglob("*") if p.is_file()}
    code, _, err = in_process(capsys, *args)
    assert code == 2, err
    assert message in one_error_line(err, command)
    after = {p: p.read_bytes() for p in alias_world.rglob("*") if p.is_file()}
    assert after == before


def test_every_command_declares_its_inputs_and_outputs():
    """A new command is checked for clashes by default: it must say what it reads and writes."""
    from factored_reco.cli import COMMANDS
    from factored_reco.cli._common import INPUTS, OUTPUTS

    assert set(COMMANDS) == set(INPUTS) == set(OUTPUTS)
    from factored_reco.cli._common import FOLDER_NAMES
    from factored_reco.consistency.plots import FIGURE_NAMES

    assert FOLDER_NAMES[("check", "plot")] == FIGURE_NAMES


def test_two_new_outputs_differing_in_case_clash_where_the_file_system_ignores_case(
    tmp_path, monkeypatch
):
    """On a case-insensitive file system (macOS, Windows) ``-o A.npz --report a.npz`` is one
    file; the comparison folds case exactly where the folder's file system does."""
    from factored_reco import _io

    pair = [("-o", tmp_path / "A.toml", None), ("--report", tmp_path / "a.toml", None)]
    _io.check_distinct([], pair)  # this file system keeps case apart (probed)
    monkeypatch.setattr(_io, "case_insensitive", lambda folder: True)
    with pytest.raises(PathError, match=r"a\.toml: --report and -o .* name the same file"):
        _io.check_distinct([], pair)


def test_an_existing_minari_id_fails_before_the_data_set_is_written(tmp_path, capsys, monkeypatch):
    """``collect --minari ID`` with an existing id failed only after ``-o`` was written."""
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    args = ["collect", "taxi", "--trajectories", "2", "--minari", "taxi/expert-v0"]
    assert in_process(capsys, *args, "-o", str(tmp_path / "a.npz"))[0] == 0
    code, _, err = in_process(capsys, *args, "-o", str(tmp_path / "b.npz"))
    assert code == 2 and "already exists" in one_error_line(err, "collect")
    assert not (tmp_path / "b.npz").exists()
