"""Issue 16 item 6: the generic continuous experiment end to end on a small configuration."""

from __future__ import annotations

import json

from factored_reco.cli import main
from factored_reco.experiments.runner import read_results_csv

EXPERT = "factored_reco.envs.experts:mountain_car_expert"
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
    ]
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
