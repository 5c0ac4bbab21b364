"""``experiment``'s settings: one rule per field for flags and ``--set`` alike, every one checked before any work.

A wrong value is refused with one line (exit 2) before a data set is
collected, a network trained or anything written; a run in a subprocess
shows that neither torch nor stable-baselines3 was imported by then.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from factored_reco._validation import FIELDS, field
from factored_reco.cli import main
from factored_reco.cli._parser import build_parser
from factored_reco.cli.experiment import config_from_args
from factored_reco.exceptions import CapacityError, ConfigError
from factored_reco.experiments import continuous as CE
from factored_reco.experiments import tabular as TE
from tests import user_experts as UE

ROOT = Path(__file__).resolve().parent.parent
BJ = ["experiment", "blackjack", "--expert", "tests.user_experts:blackjack_policy"]
MC = ["experiment", "mountain_car", "--expert", "factored_reco.experts:mountain_car_expert"]

#: (arguments, what the one line says); each would run for minutes if it were not refused.
WRONG = {
    "trials-zero": (
        BJ + ["--trials", "0"],
        r"argument --trials: expected an integer in 1\.\.\d+; got 0",
    ),
    "trials-huge": (
        BJ + ["--trials", "99999999999999999999"],
        r"argument --trials: expected an integer in 1\.\.\d+; got 99999999999999999999",
    ),
    "set-trials-huge": (
        BJ + ["--set", "trials=99999999999999999999"],
        r"--set trials=99999999999999999999: expected an integer in 1\.\.\d+",
    ),
    "set-underscore": (BJ + ["--set", "episodes=1_0"], r"--set episodes=1_0: expected an integer"),
    "set-hex": (BJ + ["--set", "seed=0x10"], "--set seed=0x10: expected an integer"),
    "set-digits": (BJ + ["--set", "max_steps=" + "9" * 5000], r"\(5000 digits\)"),
    "set-seed-negative": (
        BJ + ["--set", "seed=-1"],
        r"--set seed=-1: expected an integer in 0\.\.",
    ),
    "set-gamma": (BJ + ["--set", "gamma_o=1"], r"--set gamma_o=1: expected a number in \(0, 1\)"),
    "set-gamma-nan": (
        BJ + ["--set", "gamma_o=nan"],
        r"--set gamma_o=nan: expected a number in \(0, 1\)",
    ),
    "set-sizes": (
        BJ + ["--set", "trajectories=5,0"],
        "--set trajectories=5,0: expected comma-separated values",
    ),
    "start": (BJ + ["--start", "sideways"], "start must be 'reset' or 'uniform'; got 'sideways'"),
    "start-uniform-no-P": (
        BJ + ["--start", "uniform"],
        "start 'uniform' needs the environment's transition table P",
    ),
    "agent": (BJ + ["--set", "agents=expert,oracle"], "unknown agent 'oracle'"),
    "abstraction": (BJ + ["--set", "abstractions=hand,nope"], "unknown abstraction 'nope'"),
    "nn": (BJ + ["--set", "nn_abstraction=color"], "unknown"),
    "expert-form": (
        ["experiment", "blackjack", "--expert", "policy"],
        "expected package.module:function",
    ),
    "expert-answers": (
        ["experiment", "blackjack", "--expert", "tests.user_experts:answers_nan"],
        "returned float nan for state",
    ),
    "no-expert": (["experiment", "blackjack"], "pass your own: --expert"),
    "tabular-expert-on-P-task": (
        ["experiment", "hazard_grid", "--expert", "tests.user_experts:answers_pair"],
        r"returned tuple \(0, 1\)",
    ),
    "grid-too-big": (
        BJ + ["--trials", "100000", "--set", "trajectories=" + ",".join(map(str, range(1, 2001)))],
        "results rows .* of memory is available",
    ),
    "c-start": (
        MC + ["--start", "position=-2:0"],
        r"the box must lie within the bounds of position \[-1.2, 0.6\]",
    ),
    "c-start-word": (MC + ["--start", "sideways"], "expected VARIABLE=LOW:HIGH"),
    "c-options": (
        MC + ["--set", "test_reset_options=start"],
        "--reset-option 'start': expected KEY=VALUE",
    ),
    "c-ppo": (MC + ["--set", "ppo_timesteps=0"], "--set ppo_timesteps=0: expected an integer in 1"),
    "c-quantile": (
        MC + ["--set", "quantile_d=1.5"],
        r"--set quantile_d=1.5: expected a number in \(0, 1\)",
    ),
    "c-expert": (
        ["experiment", "mountain_car", "--expert", "tests.user_experts:BatchTwoD"],
        r"act_batch returned shape \(1, 2\)",
    ),
    "c-no-expert": (["experiment", "mountain_car"], "needs a scripted expert"),
    "c-distance": (MC + ["--set", "distances=l1,l7"], "unknown distance 'l7'"),
}


@pytest.mark.parametrize("name", list(WRONG), ids=list(WRONG))
def test_a_wrong_setting_is_one_line_before_any_work(name, capsys, tmp_path):
    args, message = WRONG[name]
    out = tmp_path / "out"
    try:
        code = main([*args, "--out", str(out), "--no-progress"])
    except SystemExit as exc:  # argparse's own checks exit
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert __import__("re").search(message, err), err
    assert not out.exists()


def test_the_continuous_experiment_refuses_before_it_loads_torch(tmp_path):
    """Acrobot's state cannot be set: test_start=uniform is refused in the first second, not after the data and training."""
    model = tmp_path / "acrobot.toml"
    model.write_text(UE.ACROBOT)
    cases = [
        ["experiment", str(model), "--expert", "tests.user_experts:acrobot_expert"],
        [
            "experiment",
            str(model),
            "--expert",
            "tests.user_experts:acrobot_expert",
            "--set",
            "demo_start=uniform",
            "--start",
            "reset",
        ],
        MC + ["--set", "test_reset_options=low=5.0"],
    ]
    code = (
        "import json, sys\n"
        "from factored_reco.cli import main\n"
        f"codes = [main(a + ['--out', {str(tmp_path / 'o')!r}]) for a in {cases!r}]\n"
        "heavy = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]\n"
        "print(json.dumps({'codes': codes, 'heavy': heavy}))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    result = json.loads(res.stdout.strip().splitlines()[-1])
    assert result == {"codes": [2, 2, 2], "heavy": []}, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 3, res.stderr
    assert "test_start (--start) 'uniform': " in lines[0]
    assert "cannot start from a chosen state" in lines[0] and "use --start reset" in lines[0]
    assert "demo_start 'uniform': " in lines[1]
    assert "refuses the reset options {'low': 5.0}" in lines[2]
    assert not (tmp_path / "o").exists()


def _args(*argv):
    return build_parser().parse_args(["experiment", *argv])


def test_a_flag_and_its_set_field_are_one_setting():
    base = TE.TabularConfig(model="blackjack")
    a = config_from_args(
        base, _args("blackjack", "--start", "reset", "--expert", "m:f", "--trials", "7")
    )
    b = config_from_args(
        base, _args("blackjack", "--set", "start=reset", "--set", "expert=m:f", "--set", "trials=7")
    )
    assert a == b and a.expert == "m:f" and a.trials == 7
    cont = CE.ContinuousConfig(model="mountain_car")
    c = config_from_args(cont, _args("mountain_car", "--start", "position=-0.6:-0.4"))
    assert c.test_start == "position=-0.6:-0.4" and c.demo_start == "reset"
    q = config_from_args(cont, _args("mountain_car", "--quick"), CE.QUICK)
    assert q.quick and q.trials == 1 and q.ppo_timesteps == 1024
    assert config_from_args(base, _args("blackjack", "--quick"), TE.QUICK).quick
    with pytest.raises(ConfigError, match="--expert does not apply to this experiment"):
        from factored_reco.experiments.navigation import NavigationConfig

        config_from_args(NavigationConfig(), _args("navigation", "--expert", "m:f"))


def test_every_numeric_field_of_every_experiment_has_a_declared_bound():
    from factored_reco.experiments.deployment import DeploymentConfig
    from factored_reco.experiments.navigation import NavigationConfig

    for cls in (TE.TabularConfig, CE.ContinuousConfig, DeploymentConfig, NavigationConfig):
        for f in __import__("dataclasses").fields(cls):
            kind = f.type if isinstance(f.type, str) else f.type.__name__
            if kind in ("int", "tuple[int, ...]") or f.name in ("gamma", "gamma_o", "fbrl_gamma"):
                assert f.name in FIELDS, (cls.__name__, f.name)
    assert field("trials", 5.0) == 5
    for bad in (True, "5", 2.5, float("inf"), None):
        with pytest.raises(ConfigError, match="trials must be an integer"):
            field("trials", bad)


def test_a_grid_too_large_for_memory_is_a_capacity_error_before_work():
    cfg = TE.TabularConfig(model="hazard_grid", trials=100_000, trajectories=tuple(range(1, 5001)))
    with pytest.raises(CapacityError, match=r"this run would hold \d+ results rows"):
        cfg.validate()


def test_help_says_what_applies_to_tabular_and_to_continuous_models(capsys):
    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for part in (
        "Tabular models:",
        "Continuous models:",
        "--expert MODULE:FUNCTION",
        "--start START",
        "needed where it has none; continuous: required",
        "a box VAR=LOW:HIGH",
        "says it is a quick run",
    ):
        assert part in text, part


def test_a_quick_run_says_so_in_its_summary(tmp_path, capsys):
    out = tmp_path / "q"
    args = BJ + ["--quick", "--trials", "2", "--trajectories", "5", "--episodes", "20"]
    assert (
        main([*args, "--set", "agents=expert,imitation", "--no-progress", "--out", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    assert "A quick run (--quick)" in printed
    summary = (out / "summary.md").read_text()
    assert "**A quick run** (`--quick`)" in summary
    assert "expert (demonstrator and supervisor): `tests.user_experts:blackjack_policy`" in summary
    assert json.loads((out / "config.json").read_text())["quick"] is True


@pytest.mark.slow
def test_a_quick_run_on_a_users_continuous_task_finishes_and_says_so(tmp_path):
    """Acrobot-v1 with a user's scripted expert: the reduced grid runs through (its time is measured in docs/continuous.md)."""
    model = tmp_path / "acrobot.toml"
    model.write_text(UE.ACROBOT)
    out = tmp_path / "out"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "experiment",
            str(model),
            "--quick",
            "--start",
            "reset",
            "--expert",
            "tests.user_experts:acrobot_expert",
            "--no-progress",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert "A quick run (--quick)" in res.stdout
    assert "**A quick run** (`--quick`)" in (out / "summary.md").read_text()
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 4  # two data sizes, one trial, four agents
