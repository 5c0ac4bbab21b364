"""Output paths: only regular files are replaced, atomically; folders, special files,
standard output and unwritable places each give one line and exit 2."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from factored_reco import Dataset, FactoredModel
from factored_reco.exceptions import (
    PathError,
)
from tests.clitools import in_process, one_error_line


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
