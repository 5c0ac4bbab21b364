"""The navigation experiment end to end: CLI outputs, --set errors, determinism, and RECO beating Imitation."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from factored_reco.exceptions import ConfigError
from factored_reco.experiments import navigation as NV
from factored_reco.experiments.runner import read_results_csv

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--set",
    "ppo_timesteps=1024",
    "--set",
    "imitation_epochs=60",
    "--set",
    "transition_epochs=60",
    "--set",
    "episodes=8",
]


def tiny_config(**kw) -> NV.NavigationConfig:
    base = {
        "trajectories": (5, 10),
        "trials": 2,
        "episodes": 6,
        "ppo_timesteps": 1024,
        "imitation_epochs": 60,
        "transition_epochs": 60,
    }
    base.update(kw)
    return NV.NavigationConfig(**base)


def test_cli_quick_writes_all_outputs(tmp_path):
    out = tmp_path / "nav"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "experiment",
            "navigation",
            "--quick",
            "--out",
            str(out),
            "--no-progress",
            *TINY,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("results.csv", "summary.md", "figure.png", "episode.png", "config.json"):
        assert (out / name).stat().st_size > 0, name
    rows = read_results_csv(out / "results.csv")
    assert list(rows[0])[:4] == ["agent", "n_trajectories", "trial", "mean_reward"]
    assert {r["agent"] for r in rows} == {"expert", "imitation", "reco"}  # the paper's measure
    assert {r["n_trajectories"] for r in rows} == set(NV.quick_config().trajectories)
    assert all(r["success_rate"] == 1.0 for r in rows if r["agent"] == "expert")
    conf = json.loads((out / "config.json").read_text())
    assert conf["ppo_timesteps"] == 1024 and conf["episodes"] == 8 and conf["quick"] is True
    summary = (out / "summary.md").read_text()
    assert "98% confidence interval" in summary
    # a quick run says so, in its summary (with what it leaves out) and on the terminal
    assert "**A quick run** (`--quick`)" in summary and "PPO 1024 steps" in summary
    assert "`--set distances=l1,density` adds it" in summary
    assert "A quick run (--quick)" in proc.stdout
    assert (out / "figure.png").read_bytes()[:4] == b"\x89PNG"


def test_a_full_run_does_not_say_quick_and_quick_keeps_the_full_runs_settings_apart():
    full = NV.NavigationConfig()
    assert not full.quick and full.distances == ("l1", "density") and full.ppo_timesteps == 30_000
    rows = [{"agent": "reco", "n_trajectories": 10} | dict.fromkeys(NV.SUMMARY_METRICS, 1.0)]
    assert "quick" not in NV.summary_text(rows, full)
    quick = NV.quick_config(distances=("l1", "density"))
    text = NV.summary_text(rows, quick)
    assert "**A quick run**" in text and "without the measure" not in text


def test_cli_rejects_an_unknown_field(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "experiment",
            "navigation",
            "--out",
            str(tmp_path),
            "--set",
            "zeta=4",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "FIELD one of: trajectories, trials, episodes" in proc.stderr and "zeta_d" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "change, message",
    [
        ({"distances": ("l2",)}, r"unknown distance 'l2' \(allowed: l1, density, ensemble\)"),
        ({"trials": 0}, r"trials must be an integer in 1\.\.1000000"),
        ({"gamma": 1.0}, r"gamma must be a number in \(0, 1\)"),
        ({"test_start": "left"}, "test_start must be 'goal_half' or 'anywhere'"),
        ({"trajectories": (5, 5)}, "lists a size twice"),
        ({"model": "taxi"}, "needs the variables"),
    ],
    ids=["distance", "trials", "gamma", "start", "sizes", "model"],
)
def test_bad_configs_are_rejected(change, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(tiny_config(), **change).validate()
    with pytest.raises(ConfigError, match="expected an integer"):
        NV.apply_overrides(NV.NavigationConfig(), ["trials=many"])


def test_results_do_not_depend_on_resuming(tmp_path):
    cfg = tiny_config(distances=("l1",))
    full = tmp_path / "full"
    rows = NV.run(cfg, full, progress=False)
    assert len(rows) == 2 * 2 * 3  # sizes x trials x (expert, imitation, reco)
    first = (full / "results.csv").read_bytes()
    # an interrupted run: drop two finished tasks, then resume in the same folder
    parts = sorted((full / "parts").glob("*.json"))
    for p in parts[:2]:
        p.unlink()
    NV.run(cfg, full, progress=False)
    assert (full / "results.csv").read_bytes() == first
    with pytest.raises(ConfigError, match="different configuration"):
        NV.run(dataclasses.replace(cfg, zeta_d=5.0), full, progress=False)


def test_results_do_not_depend_on_the_number_of_workers(tmp_path):
    cfg = tiny_config(distances=("l1",), trajectories=(5,), episodes=4, ppo_timesteps=512)
    NV.run(cfg, tmp_path / "one", progress=False)
    NV.run(cfg, tmp_path / "two", n_jobs=2, progress=False)
    assert (tmp_path / "one" / "results.csv").read_bytes() == (
        tmp_path / "two" / "results.csv"
    ).read_bytes()


def test_trial_seeds_come_from_the_task():
    cfg = tiny_config(distances=("l1",), trajectories=(5,), trials=1)
    a = NV.run_task(cfg.to_dict(), {"n_trajectories": 5, "trial": 0})
    b = NV.run_task(cfg.to_dict(), {"n_trajectories": 5, "trial": 0})
    c = NV.run_task(cfg.to_dict(), {"n_trajectories": 5, "trial": 1})
    assert a == b
    assert [r["mean_reward"] for r in a] != [r["mean_reward"] for r in c]


def test_figures_from_rows_and_trace(tmp_path):
    cfg = tiny_config(distances=("l1",), trajectories=(10,), trials=1)
    rows = NV.run(cfg, progress=False)
    trace = NV.episode_trace(cfg, 10)
    assert trace["states"].shape[1] == 6 and len(trace["sources"]) == len(trace["states"])
    paths = NV.write_outputs(rows, tmp_path, cfg, trace=trace)
    assert paths["episode"].stat().st_size > 10_000 and paths["figure"].stat().st_size > 10_000


def test_the_figure_episode_after_a_run_reuses_its_trial_and_equals_a_refit():
    cfg = tiny_config(distances=("l1",), trajectories=(5,), trials=1, figure_trajectories=5)
    NV.run(cfg, progress=False)
    assert NV._FIGURE_TRIAL  # the figure's trial, kept by the run
    reused = NV.episode_trace(cfg)
    NV._FIGURE_TRIAL.clear()
    refit = NV.episode_trace(cfg)  # fitted again, as remake_outputs or another process does
    assert reused.keys() == refit.keys()
    for key, value in reused.items():
        np.testing.assert_array_equal(value, refit[key], err_msg=key)


@pytest.mark.slow
def test_reco_beats_imitation_with_moderate_data():
    """Fixed seed, 100 demonstrations, 3 trials of 100 test episodes: RECO's mean reward is higher."""
    cfg = NV.NavigationConfig(trajectories=(100,), trials=3, distances=("l1",), seed=0)
    rows = NV.run(cfg, progress=False)
    mean = {
        a: np.mean([r["mean_reward"] for r in rows if r["agent"] == a])
        for a in ("imitation", "reco")
    }
    assert mean["reco"] > mean["imitation"] + 5.0, mean
    assert np.mean([r["frac_recovery_steps"] for r in rows if r["agent"] == "reco"]) > 0.05
