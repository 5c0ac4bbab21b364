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


# ------------------------------------------ solve says when check would not trust it

NO_DBN = """\
[model]
name = "plain"
env = "FrozenLake-v1"
env_kwargs = { is_slippery = false }

[variables]
row = { size = 4 }
col = { size = 4 }

[actions]
names = ["left", "down", "right", "up"]

[abstractions]
row = ["row"]
"""


def _solve(capsys, model, data, abstraction, out):
    code = main(["solve", str(model), "--data", str(data), "--abstraction", abstraction,
                 "-o", str(out)])  # fmt: skip
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert "wrote" in stdout
    return stderr


def test_solve_warns_in_one_line_when_check_calls_the_abstraction_unsafe(tmp_path, capsys):
    """Most users solve without checking first: solve names the reason and the command to see it."""
    data = tmp_path / "hz.npz"
    assert (
        main(["collect", "hazard_grid", "--trajectories", "30", "--seed", "0", "-o", str(data)])
        == 0
    )
    capsys.readouterr()
    err = _solve(capsys, "hazard_grid", data, "row", tmp_path / "row.npz")
    assert err.count("\n") == 1
    assert err.startswith("factored-reco solve: warning: abstraction 'row' (row) is not safe")
    assert "unsafe ends: the failure end under down depends on col" in err
    assert err.strip().endswith(
        f"the evidence: factored-reco check hazard_grid --data {data} --abstraction row"
    )
    assert _solve(capsys, "hazard_grid", data, "cell", tmp_path / "cell.npz") == ""  # safe
    from factored_reco.consistency import check_abstractions

    checks = check_abstractions("hazard_grid", Dataset.load(data, "hazard_grid"), ["row", "cell"])
    assert not checks["row"].safe and checks["cell"].safe  # what check says, solve says


def test_solve_warns_about_a_dbn_violation_on_taxi(tmp_path, capsys):
    data = tmp_path / "t.npz"
    assert main(["collect", "taxi", "--trajectories", "20", "--seed", "0", "-o", str(data)]) == 0
    capsys.readouterr()
    err = _solve(capsys, "taxi", data, "x", tmp_path / "x.npz")
    assert (
        "inconsistent with its DBN: x' under east has parent y, which it drops (and 1 more)" in err
    )
    assert _solve(capsys, "taxi", data, "xy", tmp_path / "xy.npz") == ""


def test_solve_is_quiet_when_nothing_supports_a_verdict(tmp_path, capsys):
    """No DBN and no contradiction in the data: the check cannot call it safe, nor unsafe."""
    model = tmp_path / "plain.toml"
    model.write_text(NO_DBN)
    data = tmp_path / "lake.npz"
    assert main(["collect", str(model), "--trajectories", "5", "--seed", "0", "-o", str(data)]) == 0
    capsys.readouterr()
    assert _solve(capsys, model, data, "row", tmp_path / "row.npz") == ""


def test_a_continuous_check_names_why_an_abstraction_is_unsafe():
    from factored_reco.continuous.collect import collect_continuous
    from factored_reco.continuous.consistency import check_continuous_consistency
    from factored_reco.experts import mountain_car_expert

    data, _ = collect_continuous("mountain_car", mountain_car_expert, 5, 0, start="uniform")
    report = check_continuous_consistency("mountain_car", data, ["velocity", "state"], warn=False)
    assert (
        report["velocity"]
        .unsafe_reason()
        .startswith(
            "inconsistent with its DBN: velocity' under left has parent position, which it drops"
        )
    )
    assert report["state"].safe and report["state"].unsafe_reason() is None
