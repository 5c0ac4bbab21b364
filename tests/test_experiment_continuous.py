"""The generic continuous experiment end to end on a small configuration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from factored_reco.cli import main
from factored_reco.experiments.runner import read_results_csv

EXPERT = "factored_reco.experts:mountain_car_expert"
TINY = [
    "--trajectories",
    "3",
    "--trials",
    "1",
    "--episodes",
    "3",
    "--no-progress",
    "--set",
    f"expert={EXPERT}",
    "--set",
    "ppo_timesteps=256",
    "--set",
    "imitation_epochs=20",
    "--set",
    "transition_epochs=20",
    "--set",
    "max_steps=60",
    "--set",
    "test_start=position=-1.2:0.5",
]


def test_generic_continuous_experiment_writes_all_outputs(tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["experiment", "mountain_car", "--out", str(out), *TINY]) == 0
    for name in ("results.csv", "summary.md", "figure.png", "config.json"):
        assert (out / name).stat().st_size > 0, name
    rows = read_results_csv(out / "results.csv")
    assert [r["agent"] for r in rows] == [
        "expert",
        "imitation",
        "reco_state",
        "reco_velocity",
        "reco_dynamic",
        "reco_safe",
    ]
    # {velocity} drops position, a parent of velocity': never safe; the whole state is,
    # so reco_safe is Dynamic RECO over {state} alone and acts as reco_state
    by = {r["agent"]: r for r in rows}
    strip = lambda r: {k: v for k, v in r.items() if k != "agent"}  # noqa: E731
    assert strip(by["reco_safe"]) == strip(by["reco_state"])
    for r in rows:
        assert 0.0 <= r["success_rate"] <= 1.0 and 1 <= r["mean_length"] <= 60
        if r["agent"].startswith("reco"):
            total = r["frac_imitation_steps"] + r["frac_recovery_steps"] + r["frac_fallback_steps"]
            assert abs(total - 1.0) < 1e-9
    conf = json.loads((out / "config.json").read_text())
    assert conf["expert"] == EXPERT and conf["max_steps"] == 60
    assert "98% confidence interval" in (out / "summary.md").read_text()
    # the same run again resumes from its parts: identical results
    assert main(["experiment", "mountain_car", "--out", str(out), *TINY]) == 0
    assert read_results_csv(out / "results.csv") == rows
    capsys.readouterr()
    assert main(["experiment", "mountain_car", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "needs a scripted expert" in capsys.readouterr().err


TAXI = "factored_reco.experts:ContinuousTaxiExpert"


def test_continuous_taxi_with_reset_options_and_failures(tmp_path, capsys):
    """Test starts from the env's own reset option; a crash is a failure, not a success."""
    out = tmp_path / "taxi"
    argv = [
        "experiment",
        "continuous_taxi",
        "--out",
        str(out),
        "--trajectories",
        "4",
        "--trials",
        "1",
        "--episodes",
        "6",
        "--no-progress",
        "--set",
        f"expert={TAXI}",
        "--set",
        "test_start=reset",
        "--set",
        "test_reset_options=start=anywhere",
        "--set",
        "abstractions=xyv",
        "--set",
        "ppo_timesteps=256",
        "--set",
        "imitation_epochs=30",
        "--set",
        "transition_epochs=20",
    ]
    assert main(argv) == 0
    rows = {r["agent"]: r for r in read_results_csv(out / "results.csv")}
    assert list(rows) == ["expert", "imitation", "reco_xyv", "reco_safe"]
    assert rows["expert"]["success_rate"] == 1.0 and rows["expert"]["failure_rate"] == 0.0
    for r in rows.values():
        assert r["success_rate"] + r["failure_rate"] <= 1.0 + 1e-12
    # 4 demonstrations and 30 epochs: imitation crashes somewhere, and a crash is not a success
    assert rows["imitation"]["failure_rate"] > 0.0
    summary = (out / "summary.md").read_text()
    assert (
        "reset (reset options start=anywhere)" in summary
        and "Percent of test episodes with a failure step" in summary
        and "A failure is an episode end whose reward is below 0 ([failure] of the model)"
        in summary
    )
    for r in rows.values():  # the one definition: failure_rate is frac_episodes_failed
        assert r["failure_rate"] == r["frac_episodes_failed"]
        assert r["failures_per_episode"] >= r["frac_episodes_failed"]
    assert json.loads((out / "config.json").read_text())["test_reset_options"] == "start=anywhere"
    capsys.readouterr()
    bad = [*argv[:3], str(tmp_path / "y"), *argv[4:], "--set", "demo_reset_options=start"]
    assert main(bad) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


@pytest.mark.slow
def test_reco_beats_imitation_on_continuous_taxi():
    """The documented configuration at 200 trajectories, first three trials (docs/continuous_taxi.md:
    +10.0 points of success and +16.6 of return there)."""
    from factored_reco.experiments.continuous import ContinuousConfig, run

    cfg = ContinuousConfig(
        model="continuous_taxi",
        expert=TAXI,
        trajectories=(200,),
        trials=3,
        episodes=100,
        test_start="reset",
        test_reset_options="start=anywhere",
        abstractions=("xyv",),
    )
    rows = run(cfg, progress=False)
    mean = lambda agent, m: np.mean([r[m] for r in rows if r["agent"] == agent])  # noqa: E731
    assert mean("reco_xyv", "success_rate") > mean("imitation", "success_rate") + 0.05
    assert mean("reco_xyv", "mean_reward") > mean("imitation", "mean_reward") + 8.0


def test_reco_safe_falls_back_to_the_whole_state_when_no_abstraction_is_safe():
    from dataclasses import asdict

    from factored_reco.experiments.continuous import ContinuousConfig, fit_task

    cfg = ContinuousConfig(model="mountain_car", expert=EXPERT, trajectories=(4,), trials=1,
                           episodes=2, ppo_timesteps=256, imitation_epochs=20,
                           transition_epochs=20, abstractions=("velocity",))  # fmt: skip
    fit = fit_task(asdict(cfg), 4, 0)
    assert fit["safe_abstractions"] == []  # {velocity} drops position, a parent of velocity'
    safe = fit["agents"]["reco_safe"]
    assert safe.abstractions_ == [("position", "velocity")]
    assert fit["agents"]["reco_velocity"].abstractions_ == [("velocity",)]
