"""Collect on a continuous gymnasium env with a scripted expert (starts, TimeLimit, float32)."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, load_model
from factored_reco.cli import main
from factored_reco.continuous.collect import collect_continuous, load_expert
from factored_reco.exceptions import ConfigError, DatasetError, ModelFileError
from factored_reco.experts import mountain_car_expert

EXPERT = "factored_reco.experts:mountain_car_expert"


@pytest.fixture(scope="module")
def mc():
    return load_model("mountain_car")


def test_reset_starts_and_the_registered_time_limit(mc):
    data, summary = collect_continuous(mc, mountain_car_expert, 6, seed=0)
    firsts = np.r_[True, data.episode[1:] != data.episode[:-1]]
    s0 = data.states[firsts]
    assert np.all((s0[:, 0] >= -0.6) & (s0[:, 0] <= -0.4)) and np.all(
        s0[:, 1] == 0.0
    )  # gymnasium's reset
    assert summary.episodes == 6 and summary.terminated == 6 and summary.max_steps == 200
    assert data.terminated.sum() == 6 and np.all(data.rewards == -1.0)
    again, _ = collect_continuous(mc, mountain_car_expert, 6, seed=0)
    np.testing.assert_array_equal(again.states, data.states)  # seeded


def test_max_steps_truncates_and_uniform_and_box_starts(mc):
    data, summary = collect_continuous(
        mc, mountain_car_expert, 8, seed=1, start="uniform", max_steps=15
    )
    assert summary.max_steps == 15 and summary.terminated + summary.truncated == 8
    assert np.all(np.bincount(data.episode) <= 15)
    firsts = data.states[np.r_[True, data.episode[1:] != data.episode[:-1]]]
    assert np.all((firsts >= mc.lows) & (firsts <= mc.highs))
    assert np.ptp(firsts[:, 1]) > 0.01  # velocities drawn within the bounds, not the reset's 0
    box, _ = collect_continuous(mc, mountain_car_expert, 8, seed=2, start={"position": (0.2, 0.3)})
    b0 = box.states[np.r_[True, box.episode[1:] != box.episode[:-1]]]
    assert np.all((b0[:, 0] >= 0.2) & (b0[:, 0] <= 0.3)) and np.all(b0[:, 1] == 0.0)


def test_float32_values_at_a_bound_are_clipped_and_counted(mc):
    # starting at the left wall: gymnasium returns float32 -1.2000000476837158, 4.8e-8 below the bound
    data, summary = collect_continuous(
        mc, mountain_car_expert, 3, seed=0, start={"position": (-1.2, -1.2)}
    )
    assert summary.clipped["position"] >= 3
    assert data.states[:, 0].min() == -1.2
    assert "clipped to it (position" in summary.describe()


def test_a_value_far_outside_a_bound_is_still_an_error(mc):
    d = mc.to_dict()
    d["variables"]["position"]["low"] = -1.0
    narrow = FactoredModel.from_dict(d, source="narrow.toml")
    with pytest.raises(
        DatasetError,
        match=r"observation position = -1\.0\d+ is outside \[-1\.0, 0\.6\] by more than the float32 tolerance",
    ):
        collect_continuous(narrow, mountain_car_expert, 3, seed=0)


def test_experts_as_objects_and_bad_experts(mc):
    class Batch:
        def act_batch(self, states):
            return np.where(np.asarray(states)[:, 1] >= 0, 2, 0)

    a, _ = collect_continuous(mc, Batch(), 2, seed=3)
    b, _ = collect_continuous(mc, mountain_car_expert, 2, seed=3)
    np.testing.assert_array_equal(a.actions, b.actions)
    names, _ = collect_continuous(mc, lambda s: "right" if s[1] >= 0 else "left", 2, seed=3)
    np.testing.assert_array_equal(names.actions, b.actions)
    with pytest.raises(
        ConfigError,
        match=r"returned action 7 \(out of range\) .*expected one action per state: an index 0\.\.2",
    ):
        collect_continuous(mc, lambda s: 7, 1, seed=0)
    with pytest.raises(ConfigError, match="has no 'nope'"):
        load_expert("factored_reco.experts:nope")
    with pytest.raises(ConfigError, match="cannot import"):
        load_expert("no_such_module_xyz:f")


def test_cli_collect_continuous(tmp_path, capsys):
    out = tmp_path / "mc.npz"
    code = main(
        [
            "collect",
            "mountain_car",
            "--expert",
            EXPERT,
            "--trajectories",
            "4",
            "--seed",
            "2",
            "--start-box",
            "position=-1.2:-0.9",
            "--max-steps",
            "150",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "collected 4 trajectories" in text and "time limit 150" in text
    data = Dataset.load(out, "mountain_car")
    assert data.n_episodes == 4 and np.all(np.bincount(data.episode) <= 150)
    assert main(["collect", "mountain_car", "--trajectories", "2", "-o", str(out)]) == 2
    assert "needs --expert" in capsys.readouterr().err
    assert (
        main(
            [
                "collect",
                "mountain_car",
                "--expert",
                EXPERT,
                "--trajectories",
                "2",
                "--start-box",
                "speed=0:1",
                "-o",
                str(out),
            ]
        )
        == 2
    )
    assert "unknown variable 'speed'" in capsys.readouterr().err


EVIL = """
import pathlib
pathlib.Path("MARKER").write_text("the module ran")
import gymnasium as gym
if "EvilCar-v0" not in gym.registry:
    gym.register(id="EvilCar-v0", entry_point="gymnasium.envs.classic_control:MountainCarEnv",
                 max_episode_steps=200)
"""


def test_a_continuous_model_never_imports_the_module_its_env_names(tmp_path, monkeypatch, capsys):
    """Collect and the experiment make a continuous env only through the
    registered-id helper; ``module:Env`` runs ``module`` only with ``--allow-env-module``."""
    import sys

    (tmp_path / "evilcarmod.py").write_text(EVIL)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    d = load_model("mountain_car").to_dict()
    d["model"]["env"] = "evilcarmod:EvilCar-v0"
    (tmp_path / "evil.toml").write_text(FactoredModel.from_dict(d).to_toml())
    evil = load_model(tmp_path / "evil.toml")
    with pytest.raises(ModelFileError, match="names the Python module 'evilcarmod'"):
        collect_continuous(evil, mountain_car_expert, 1, seed=0)
    for argv in (
        ["collect", "evil.toml", "--expert", EXPERT, "--trajectories", "1", "-o", "d.npz"],
        ["experiment", "evil.toml", "--set", f"expert={EXPERT}", "--trials", "1",
         "--trajectories", "1", "--out", "r", "--no-progress"],
    ):  # fmt: skip
        assert main(argv) == 2
        assert "--allow-env-module evilcarmod" in capsys.readouterr().err
    assert not (tmp_path / "MARKER").exists() and "evilcarmod" not in sys.modules
    data, _ = collect_continuous(
        evil, mountain_car_expert, 2, seed=0, allow_env_module="evilcarmod"
    )
    assert (tmp_path / "MARKER").exists() and data.n_episodes == 2
    sys.modules.pop("evilcarmod", None)


def test_cli_fits_and_saves_a_continuous_agent(tmp_path, capsys):
    """``factored-reco solve`` on a continuous model: collect -> solve -> ContinuousReco.load."""
    from factored_reco.continuous.agent import IMITATION, ContinuousReco

    data = tmp_path / "mc.npz"
    assert main(["collect", "mountain_car", "--expert", EXPERT, "--trajectories", "6",
                 "--start", "uniform", "-o", str(data)]) == 0  # fmt: skip
    agent_path = tmp_path / "agent.npz"
    argv = ["solve", "mountain_car", "--data", str(data), "--abstraction", "state"]
    # 6 uniform MountainCar episodes cover the whole box: the CLI says RECO will act as imitation
    code = main([*argv, "--ppo-timesteps", "256", "--seed", "3", "-o", str(agent_path)])
    assert code == 0
    out, err = capsys.readouterr()
    assert "factored-reco solve: warning: " in err and "in distribution" in err
    assert "continuous RECO with abstraction 'state' (position, velocity)" in out
    assert "zeta_D = " in out and "PPO 256 steps" in out and "wrote" in out
    agent = ContinuousReco.load(agent_path)  # no model argument: the archive holds it
    assert agent.seed == 3 and agent.ppo_timesteps == 256
    states = Dataset.load(data, "mountain_car").states[:5]
    actions, sources = agent.decide_batch(states)
    assert np.all(sources == IMITATION) and actions.shape == (5,)
    assert main([*argv, "--method", "vi", "-o", str(tmp_path / "x.npz")]) == 2
    assert "--method vi is for tabular recovery MDPs" in capsys.readouterr().err
    assert main(["solve", "taxi", "--data", str(data), "--abstraction", "taxi",
                 "--distance", "l1", "-o", str(tmp_path / "y.npz")]) == 2  # fmt: skip
    assert "--distance is for models with continuous variables" in capsys.readouterr().err
