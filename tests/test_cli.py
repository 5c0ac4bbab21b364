"""The command line end to end: collect, solve, grid-taxi; --help imports nothing heavy."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from factored_reco import Dataset, load_model, load_solution
from factored_reco.cli import main


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "factored_reco", *args], capture_output=True, text=True, timeout=300
    )


def test_help_and_import_load_no_heavy_dependency():
    code = (
        "import sys, factored_reco\n"
        "from factored_reco.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('numpy', 'scipy', 'pgmpy', 'pomegranate', 'torch', 'gymnasium', 'matplotlib') if m in sys.modules]\n"
        "print(heavy, file=sys.stderr)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.stderr.strip() == "[]"
    assert "experiment" in res.stdout and "grid-taxi" in res.stdout


def test_collect_then_solve(tmp_path, taxi_model):
    data_path, sol_path = tmp_path / "expert.npz", tmp_path / "xy.npz"
    assert (
        main(["collect", "taxi", "--trajectories", "20", "--seed", "3", "-o", str(data_path)]) == 0
    )
    data = Dataset.load(data_path, taxi_model)
    assert data.n_episodes == 20 and data.terminated.sum() == 20
    assert (
        main(
            ["solve", "taxi", "--data", str(data_path), "--abstraction", "y,x", "-o", str(sol_path)]
        )
        == 0
    )
    sol = load_solution(sol_path, taxi_model)
    assert sol.mdp.variables == ("y", "x") and sol.n_recoverable > 0


def test_grid_taxi_model_collect_and_solve(tmp_path):
    model_path = tmp_path / "gt.toml"
    res = run(
        "grid-taxi",
        str(model_path),
        "--width",
        "8",
        "--height",
        "6",
        "--locations",
        "3",
        "--slip",
        "0.1",
        "--trajectories",
        "10",
    )
    assert res.returncode == 0, res.stderr
    model = load_model(model_path)
    assert model.n_states == 8 * 6 * 4 * 3
    data = Dataset.load(model_path.with_suffix(".npz"), model)
    assert data.n_episodes == 10
    res = run(
        "solve",
        str(model_path),
        "--data",
        str(model_path.with_suffix(".npz")),
        "--abstraction",
        "xy",
        "-o",
        str(tmp_path / "s.npz"),
    )
    assert res.returncode == 0 and "(vi)" in res.stdout  # slips: stochastic abstract data


def test_bad_grid_taxi_arguments_exit_2_with_one_line(tmp_path):
    for args in (
        ["--width", "0", "--height", "3"],
        ["--width", "3", "--height", "3", "--slip", "1.5"],
        ["--width", "3", "--height", "3", "--locations", "40"],
    ):
        res = run("grid-taxi", str(tmp_path / "g.toml"), *args)
        assert res.returncode == 2
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "g.toml").exists()


def test_quick_start_prints_requests(tmp_path):
    """The CLI path of the quick start: check, with a consistent verdict for the declared abstractions."""
    data_path = tmp_path / "e.npz"
    main(["collect", "taxi", "--trajectories", "50", "--seed", "0", "-o", str(data_path)])
    res = run("check", "taxi", "--data", str(data_path), "--format", "json", "--strict")
    assert res.returncode == 0, res.stderr
    import json

    report = json.loads(res.stdout)
    assert all(
        a["structurally_consistent"] and a["empirically_consistent"]
        for a in report["abstractions"].values()
    )
    assert np.isclose(report["states_in_data"], Dataset.load(data_path, "taxi").n_visited)
