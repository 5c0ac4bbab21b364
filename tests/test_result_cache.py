"""An experiment's cached parts are keyed by content: a rerun never returns numbers of other inputs.

The parts under ``OUT/parts`` carry the key of
:func:`~factored_reco.experiments._inputs.fingerprint`: the resolved
settings, the content of every file and module they name, the packages'
versions. A rerun with the same inputs reuses them and says so; an edited
model file, an edited expert module or a part that is not what it claims
is computed again; other settings are refused naming them; no lock file
outlives its run, also after Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from factored_reco.cli import main
from factored_reco.experiments._inputs import fingerprint
from factored_reco.experiments.runner import (
    PARTS_DIR,
    read_part,
    run_in_folder,
    run_tasks,
    task_key,
    trial_tasks,
)
from tests.domains import LAKE

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")

GRID = ("--trials", "2", "--trajectories", "3", "--episodes", "10", "--no-progress")
GRID_SET = ("--set", "trials_per_task=1", "--set", "agents=expert,imitation,reco_dynamic")


def _experiment(capsys, model, out, *extra) -> tuple[int, str, str]:
    code = main(["experiment", str(model), *GRID, "--out", str(out), *GRID_SET, *extra])
    stdout, stderr = capsys.readouterr()
    return code, stdout, stderr


def _parts(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / PARTS_DIR).glob("*.json")}


@pytest.fixture
def lake(tmp_path) -> Path:
    path = tmp_path / "lake.toml"
    path.write_text(LAKE)
    return path


def test_a_rerun_with_the_same_inputs_reuses_every_part_and_says_so(tmp_path, lake, capsys):
    out = tmp_path / "out"
    code, stdout, err = _experiment(capsys, lake, out)
    assert code == 0, err
    assert "reused" not in stdout  # nothing to reuse in a new folder
    first, parts = (out / "results.csv").read_bytes(), _parts(out)
    assert len(parts) == 2
    code, stdout, err = _experiment(capsys, lake, out)
    assert code == 0, err
    assert f"reused 2 of 2 parts from {out}" in stdout.splitlines()
    assert (out / "results.csv").read_bytes() == first
    assert _parts(out) == parts  # not one part written again
    recorded = json.loads((out / "config.json").read_text())["inputs"]
    assert (
        recorded["files"]["model"]["sha256"]
        == fingerprint({"model": str(lake)}).files["model"]["sha256"]
    )
    assert recorded["packages"]["factored_reco"].startswith("0.")


def test_editing_the_model_file_never_returns_the_old_numbers(tmp_path, lake, capsys):
    """The bug this guards: parts were keyed by the model's path, so an edited model file
    (here: the lake made slippery) gave back the old results as if new."""
    out = tmp_path / "out"
    assert _experiment(capsys, lake, out)[0] == 0
    before = (out / "results.csv").read_bytes()
    lake.write_text(LAKE.replace("is_slippery = false", "is_slippery = true"))
    code, stdout, err = _experiment(capsys, lake, out)
    assert code == 0, err
    (note,) = [line for line in stdout.splitlines() if "inputs changed" in line]
    assert f"model {lake}: its content changed" in note and note.endswith("computing them again")
    assert f"reused 0 of 2 parts from {out}" in stdout
    fresh = tmp_path / "fresh"
    assert _experiment(capsys, lake, fresh)[0] == 0
    assert (out / "results.csv").read_bytes() == (fresh / "results.csv").read_bytes() != before
    assert len(_parts(out)) == 2  # the parts of the old model were deleted


def test_a_model_edit_that_changes_what_is_filled_from_it_recomputes(tmp_path, lake, capsys):
    """Settings filled from the model (its abstractions, the agents) follow the model: a new
    declared abstraction is a changed input, not a refused change of settings."""
    out = tmp_path / "out"
    assert main(["experiment", str(lake), *GRID, "--out", str(out)]) == 0
    capsys.readouterr()
    lake.write_text(LAKE + 'cell = ["row", "col"]\n')
    code = main(["experiment", str(lake), *GRID, "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    assert "its content changed" in stdout
    agents = {line.split(",")[0] for line in (out / "results.csv").read_text().splitlines()[1:]}
    assert "reco_cell" in agents


def test_other_settings_in_the_same_folder_are_refused_naming_them(tmp_path, lake, capsys):
    out = tmp_path / "out"
    assert _experiment(capsys, lake, out)[0] == 0
    code = main(["experiment", str(lake), *GRID, "--out", str(out), *GRID_SET, "--seed", "4"])
    stdout, err = capsys.readouterr()
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1
    assert "holds a run with a different configuration (seed: 0 there, 4 here;" in err
    assert "use another --out, or delete the folder to start over" in err


def test_more_trials_grow_the_same_run_reusing_its_parts(tmp_path, lake, capsys):
    """The demo's grid is part of the full one: ``make demo`` then ``experiment taxi`` into the
    same folder used to be refused (another configuration); now the full run reuses the demo's."""
    out = tmp_path / "out"
    assert _experiment(capsys, lake, out)[0] == 0
    small = (out / "results.csv").read_bytes()
    code, stdout, err = _experiment(capsys, lake, out, "--trials", "3")
    assert code == 0, err
    assert f"reused 2 of 3 parts from {out}" in stdout
    assert (out / "results.csv").read_bytes().startswith(small)
    code, stdout, err = _experiment(capsys, lake, out)  # and back: every part is still there
    assert code == 0 and f"reused 2 of 2 parts from {out}" in stdout
    assert (out / "results.csv").read_bytes() == small


def test_the_same_content_under_another_path_is_the_same_run(tmp_path, lake, capsys):
    out = tmp_path / "out"
    assert _experiment(capsys, lake, out)[0] == 0
    moved = tmp_path / "elsewhere" / "copy.toml"
    moved.parent.mkdir()
    moved.write_bytes(lake.read_bytes())
    code, stdout, err = _experiment(capsys, moved, out)
    assert code == 0, err
    assert f"reused 2 of 2 parts from {out}" in stdout
    assert json.loads((out / "config.json").read_text())["model"] == str(moved)


def test_a_bundled_model_is_keyed_by_its_file(tmp_path):
    by_name = fingerprint({"model": "hazard_grid"})
    by_path = fingerprint({"model": str(ROOT / "models" / "hazard_grid.toml")})
    assert by_name.key == by_path.key
    assert by_name.files["model"]["bundled"] is True


# ------------------------------------------------------------- a user's expert


EXPERT = textwrap.dedent(
    """
    def expert(state):
        return {action}
    """
)


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A user's expert module ``MODULE:expert`` on the import path (never imported by the key)."""
    name = f"user_expert_{os.getpid()}_{time.perf_counter_ns()}"
    folder = tmp_path / "code"
    folder.mkdir()
    (folder / f"{name}.py").write_text(EXPERT.format(action=1))
    monkeypatch.syspath_prepend(str(folder))
    yield name, folder / f"{name}.py"
    sys.modules.pop(name, None)


def test_an_expert_module_is_keyed_by_its_source_without_importing_it(user_module):
    name, path = user_module
    first = fingerprint({"expert": f"{name}:expert", "seed": 0})
    assert name not in sys.modules  # found, hashed, not run
    assert first.code["expert"]["file"] == str(path)
    path.write_text(EXPERT.format(action=2))
    second = fingerprint({"expert": f"{name}:expert", "seed": 0})
    assert second.key != first.key
    assert second.changes(first) == [f"expert {path}: its source changed"]


def _act_of_expert(config: dict, task: dict) -> list[dict]:
    """A task that runs the configured expert (imported from its current source)."""
    import importlib

    module, _, attr = config["expert"].partition(":")
    sys.modules.pop(module, None)
    importlib.invalidate_caches()
    action = getattr(importlib.import_module(module), attr)(None)
    return [{"n_trajectories": task["n_trajectories"], "trial": task["trial"], "action": action}]


def test_editing_the_expert_module_recomputes_its_parts(tmp_path, user_module):
    import functools

    name, path = user_module
    config = {"expert": f"{name}:expert", "seed": 0}
    out = tmp_path / "out"
    notes = []

    def run():
        fn = functools.partial(_act_of_expert, config)
        return run_in_folder(
            fn, trial_tasks((3,), 2), config, out, progress=False, log=notes.append
        )

    assert {r["action"] for r in run()} == {1}
    assert {r["action"] for r in run()} == {1} and notes[-1] == f"reused 2 of 2 parts from {out}"
    path.write_text(EXPERT.format(action=2) + "\n# edited\n")
    os.utime(path, ns=(time.time_ns() + 10**9,) * 2)  # a new mtime for the import system too
    assert {r["action"] for r in run()} == {2}
    assert any(f"expert {path}: its source changed" in n for n in notes)


# ------------------------------------------------------------ verified parts


def _rows(task: dict) -> list[dict]:
    return [
        {
            "n_trajectories": task["n_trajectories"],
            "trial": t,
            "x": 10.0 * t + task["n_trajectories"],
        }
        for t in range(task["trial_start"], task["trial_stop"])
    ]


TASKS = trial_tasks((1, 5), 4, per_task=2, tag="k")


@pytest.mark.parametrize(
    "tamper",
    [
        lambda doc, other: {**doc, "rows": other["rows"]},  # another task's rows, digest kept
        lambda doc, other: {**doc, "rows": other["rows"], "rows_sha256": other["rows_sha256"]},
        lambda doc, other: other["rows"],  # a bare list of rows (no task, no digest)
        lambda doc, other: {**doc, "rows": [{**doc["rows"][0], "x": 0.5}] + doc["rows"][1:]},
        lambda doc, other: {**doc, "version": 1},
        lambda doc, other: {**doc, "task": {**doc["task"], "config": "another run"}},
    ],
    ids=[
        "other-rows",
        "other-rows-and-digest",
        "bare-list",
        "edited-row",
        "older-layout",
        "other-inputs",
    ],
)
def test_a_part_that_is_not_what_it_claims_is_run_again(tmp_path, tamper):
    """The bug this guards: a part whose rows were replaced by another task's was reused."""
    out = tmp_path / "out"
    expected = run_tasks(_rows, TASKS, out_dir=out, progress=False)
    reference = (out / "results.csv").read_bytes()
    mine, other = (out / PARTS_DIR / f"{task_key(t)}.json" for t in (TASKS[0], TASKS[3]))
    doc, theirs = json.loads(mine.read_text()), json.loads(other.read_text())
    mine.write_text(json.dumps(tamper(doc, theirs)))
    assert read_part(mine, TASKS[0]) is None
    notes = []
    assert run_tasks(_rows, TASKS, out_dir=out, progress=False, log=notes.append) == expected
    assert notes == [f"reused 3 of 4 parts from {out}"]
    assert (out / "results.csv").read_bytes() == reference
    assert read_part(mine, TASKS[0]) == expected[:2]


# ------------------------------------------------------------------- the lock


def test_no_lock_file_is_left_after_a_run(tmp_path):
    run_in_folder(lambda t: [dict(t)], trial_tasks((1,), 2), {"seed": 0}, tmp_path, progress=False)
    assert not (tmp_path / ".lock").exists()


@pytest.mark.parametrize(
    "sig, code, word",
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
    ids=["SIGINT", "SIGTERM"],
)
def test_no_lock_file_outlives_an_interrupted_run(tmp_path, sig, code, word):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "factored_reco", "experiment", "taxi", "--trials", "400"]
        + ["--episodes", "100", "--no-progress", "--out", str(out)],
        cwd=ROOT,
        env=ENV,
        # a shell's background job inherits Ctrl-C ignored, and Python then keeps it ignored:
        # the run must see Ctrl-C as a user's foreground command does
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (out / ".lock").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run never took its lock"
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert err.strip().endswith(f"factored-reco experiment: {word}")
    assert "Traceback" not in err
    assert not (out / ".lock").exists()


HAMMER = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from factored_reco.exceptions import ConfigError
    from factored_reco.experiments.runner import folder_lock

    out, rounds = Path(sys.argv[1]), int(sys.argv[2])
    taken = 0
    while taken < rounds:
        try:
            with folder_lock(out):
                # inside: nobody else may be inside (the marker is created exclusively)
                fd = os.open(out / "inside", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                os.close(fd)
                time.sleep(0.001)
                os.unlink(out / "inside")
                taken += 1
        except ConfigError:
            time.sleep(0.0005)
    """
)


def test_removing_the_lock_file_keeps_runs_mutually_exclusive(tmp_path):
    """Two processes take and release the lock of one folder in a tight loop: removing the
    file on release must never let both in (a run re-checks the file it locked)."""
    script = tmp_path / "hammer.py"
    script.write_text(HAMMER)
    out = tmp_path / "out"
    out.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(out), "150"],
            cwd=ROOT,
            env=ENV,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, err  # FileExistsError: two processes held the lock at once
    assert not (out / ".lock").exists()


LAKE_EXPERT = textwrap.dedent(
    """
    def expert(state):
        return {action}   # FrozenLake: 1 down, 2 right
    """
)


def test_a_tabular_experiment_with_a_users_expert_recomputes_when_its_source_changes(
    tmp_path, lake, capsys, monkeypatch
):
    """``experiment MODEL --expert MODULE:FUNCTION``: the expert is keyed by its module's source
    (found through the resolved config alone, no special case for the field)."""
    name = f"lake_expert_{os.getpid()}_{time.perf_counter_ns()}"
    source = tmp_path / f"{name}.py"
    source.write_text(LAKE_EXPERT.format(action=2))
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    argv = [*GRID_SET[:2], "--expert", f"{name}:expert"]
    assert _experiment(capsys, lake, out, *argv)[0] == 0
    recorded = json.loads((out / "config.json").read_text())["inputs"]["code"]["expert"]
    assert recorded["file"] == str(source) and recorded["module"] == name
    code, stdout, _ = _experiment(capsys, lake, out, *argv)
    assert code == 0 and f"reused 2 of 2 parts from {out}" in stdout
    source.write_text(LAKE_EXPERT.format(action=1))
    sys.modules.pop(name, None)  # a new command is a new process: it imports the new source
    code, stdout, err = _experiment(capsys, lake, out, *argv)
    assert code == 0, err
    assert f"expert {source}: its source changed" in stdout
    assert f"reused 0 of 2 parts from {out}" in stdout
    sys.modules.pop(name, None)
