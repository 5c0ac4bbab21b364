"""The taxi experiment end to end: CLI, outputs, determinism, and agreement with the core agents."""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from factored_reco import RecoAgent
from factored_reco.agents.imitation import ImitationPolicy
from factored_reco.agents.supervisors import SupervisedPolicy, Supervisor
from factored_reco.exceptions import ConfigError
from factored_reco.experiments import tabular as TB
from factored_reco.experiments import taxi as T
from factored_reco.experiments.runner import read_results_csv
from factored_reco.experiments.summary import confidence_half_width, summarize
from factored_reco.recovery.mdp import REQUEST

ROOT = Path(__file__).resolve().parents[1]
HAVE_FBRL = importlib.util.find_spec("factored_reco.baselines.factored_batch_rl") is not None
AGENTS = tuple(a for a in T.TaxiConfig().validate().agents if HAVE_FBRL or a != "factored_batch_rl")


def small(**kw) -> T.TaxiConfig:
    base = {
        "trajectories": (1, 10),
        "trials": 3,
        "episodes": 8,
        "agents": AGENTS,
        "trials_per_task": 2,
    }
    base.update(kw)
    return T.TaxiConfig(**base)


def test_cli_writes_all_outputs(tmp_path):
    out = tmp_path / "taxi"
    cmd = [
        sys.executable,
        "-m",
        "factored_reco",
        "experiment",
        "taxi",
        "--trials",
        "2",
        "--trajectories",
        "1,10",
        "--episodes",
        "5",
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "agents=" + ",".join(AGENTS),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    for name in ("results.csv", "summary.md", "figure.png", "config.json"):
        assert (out / name).is_file(), name
        assert f"wrote {out / name}" in res.stdout
    rows = read_results_csv(out / "results.csv")
    assert len(rows) == len(AGENTS) * 2 * 2
    assert list(rows[0])[:6] == list(T.COLUMNS[:6])
    assert {r["agent"] for r in rows} == set(AGENTS)
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = (out / "summary.md").read_text()
    assert "98% confidence interval" in summary and "| reco_dynamic |" in summary
    assert "Percent of episodes with at least one request" in res.stdout


def test_cli_rejects_bad_overrides(tmp_path):
    def run(*extra):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "factored_reco",
                "experiment",
                "taxi",
                "--out",
                str(tmp_path / "x"),
                *extra,
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )

    res = run("--set", "nope=1")
    assert res.returncode == 2 and "FIELD one of: trajectories, trials" in res.stderr
    assert "Traceback" not in res.stderr
    res = run("--set", "episodes=many")
    assert res.returncode == 2 and "episodes=many: expected an integer" in res.stderr
    res = run("--trials", "1", "--set", "agents=expert,oracle")
    assert (
        res.returncode == 2 and "unknown agent 'oracle' (allowed: expert, imitation" in res.stderr
    )


def test_taxi_rainy_cli_runs(tmp_path):
    out = tmp_path / "rainy"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "experiment",
            "taxi-rainy",
            "--trials",
            "2",
            "--trajectories",
            "5",
            "--episodes",
            "4",
            "--out",
            str(out),
            "--no-progress",
            "--set",
            "agents=expert,imitation,reco_dynamic",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    rows = read_results_csv(out / "results.csv")
    assert {r["model"] for r in rows} == {"taxi_rainy"} and len(rows) == 6


def test_overrides_convert_types():
    cfg = T.apply_overrides(
        T.TaxiConfig(),
        [
            "trajectories=3,4",
            "gamma_o=0.9",
            "greedy_imitation=true",
            "abstractions=xy",
            "start=uniform",
        ],
    )
    assert cfg.trajectories == (3, 4) and cfg.gamma_o == 0.9 and cfg.greedy_imitation is True
    assert cfg.abstractions == ("xy",) and cfg.start == "uniform"
    with pytest.raises(ConfigError, match="FIELD one of"):
        T.apply_overrides(cfg, ["trials"])


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"trials": 0}, r"trials must be an integer in 1\.\.1000000; got int 0"),
        ({"start": "random"}, "start must be 'reset' or 'uniform'"),
        ({"gamma_o": 1.0}, r"gamma_o must be a number in \(0, 1\); got float 1\.0"),
        ({"trajectories": (5, 5)}, "lists a size twice"),
        ({"agents": ("reco_xy",), "abstractions": ("y",)}, "unknown agent 'reco_xy'"),
        ({"abstractions": ("nope",)}, "unknown abstraction 'nope'"),
    ],
    ids=["trials", "start", "gamma", "sizes", "agent", "abstraction"],
)
def test_config_validation(change, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(T.TaxiConfig(), **change).validate()


def test_same_seed_identical_csv_and_batching_does_not_matter(tmp_path):
    T.run(small(), tmp_path / "a", progress=False)
    T.run(small(), tmp_path / "b", progress=False)
    T.run(small(trials_per_task=3), tmp_path / "c", progress=False)
    a = (tmp_path / "a" / "results.csv").read_bytes()
    assert a == (tmp_path / "b" / "results.csv").read_bytes()
    assert a == (tmp_path / "c" / "results.csv").read_bytes()
    T.run(small(seed=1), tmp_path / "d", progress=False)
    assert a != (tmp_path / "d" / "results.csv").read_bytes()


def test_parallel_equals_serial(tmp_path):
    T.run(small(), tmp_path / "serial", n_jobs=1, progress=False)
    T.run(small(), tmp_path / "parallel", n_jobs=2, progress=False)
    assert (tmp_path / "serial" / "results.csv").read_bytes() == (
        tmp_path / "parallel" / "results.csv"
    ).read_bytes()


def test_dask_backend_equals_serial(tmp_path):
    pytest.importorskip("dask.distributed")
    cfg = small(trajectories=(5,), trials=2, agents=("expert", "imitation", "reco_dynamic"))
    serial = T.run(cfg, progress=False)
    dask = T.run(cfg, tmp_path / "dask", n_jobs=2, backend="dask", progress=False)
    assert serial == dask


def test_an_agents_numbers_do_not_depend_on_the_other_agents():
    full = T.run(small(trials=2), progress=False)
    alone = T.run(small(trials=2, agents=("nearest_neighbor",)), progress=False)
    assert [r for r in full if r["agent"] == "nearest_neighbor"] == alone


def test_a_cell_does_not_depend_on_the_grid():
    grid = T.run(small(trajectories=(1, 10), trials=3), progress=False)
    one = T.run(small(trajectories=(10,), trials=3), progress=False)
    assert [r for r in grid if r["n_trajectories"] == 10] == one


@pytest.mark.parametrize("abstractions", [("y", "xy", "xyp"), ("xy",)], ids=["three", "one"])
def test_tables_match_the_core_agents(taxi_model, taxi_data, abstractions):
    """Every state: the tabulated decisions equal RecoAgent's and ImitationPolicy's."""
    agents = ("imitation", "reco_dynamic") + tuple(f"reco_{a}" for a in abstractions)
    cfg = T.TaxiConfig(abstractions=abstractions, agents=agents)
    tables = T.run_cell_tables(cfg, taxi_data)
    states = taxi_data.space.all_states()
    expert = TB._context("taxi")[2].actions_
    references = {
        "imitation": ImitationPolicy(greedy=True).fit(taxi_data).act_batch(states),
        "reco_dynamic": RecoAgent(taxi_model, taxi_data, list(abstractions), greedy=True).act_batch(
            states
        ),
    }
    for a in abstractions:
        references[f"reco_{a}"] = RecoAgent(taxi_model, taxi_data, [a], greedy=True).act_batch(
            states
        )
    for name, ref in references.items():
        table = tables[name]
        np.testing.assert_array_equal(table.request, ref == REQUEST, err_msg=name)
        # the expert is deterministic, so every row is one action
        np.testing.assert_array_equal(table.probs.max(axis=1), 1.0)
        np.testing.assert_array_equal(
            table.probs.argmax(axis=1), np.where(ref == REQUEST, expert, ref), err_msg=name
        )


def test_rows_match_env_step_with_the_core_agents_and_a_supervisor():
    """One cell replayed through gymnasium's env.step with RecoAgent, ImitationPolicy and Supervisor."""
    from factored_reco.model.factored_model import load_model

    cfg = small(
        trajectories=(20,), trials=1, episodes=30, agents=("imitation", "reco_xy", "reco_dynamic")
    )
    rows = {r["agent"]: r for r in T.run(cfg, progress=False)}
    data, starts, _ = T.cell_inputs(cfg, 20, 0)
    model = load_model("taxi")
    expert = TB._context("taxi")[2].bind(model)
    agents = {
        "imitation": ImitationPolicy(seed=0).fit(data),
        "reco_xy": RecoAgent(model, data, ["xy"], seed=0),
        "reco_dynamic": RecoAgent(model, data, ["y", "xy", "xyp"], seed=0),
    }
    env = gym.make("Taxi-v4")
    decode = data.space.decode
    for name, agent in agents.items():
        sup = Supervisor(expert)
        policy = SupervisedPolicy(agent, sup)
        totals = []
        for e, s0 in enumerate(starts):
            env.reset(seed=0)
            env.unwrapped.s = int(s0)
            s, total, t = int(s0), 0.0, 0
            while True:
                a = int(policy.act_batch(decode(np.array([s])), episodes=e, steps=t)[0])
                s, r, term, trunc, _ = env.step(a)
                total, t = total + r, t + 1
                if term or trunc:
                    break
            totals.append(total)
        row = rows[name]
        assert row["mean_reward"] == pytest.approx(np.mean(totals), abs=1e-12), name
        assert row["requests_per_episode"] == pytest.approx(sup.calls / len(starts), abs=1e-12), (
            name
        )
        assert row["frac_episodes_with_request"] == pytest.approx(
            len(sup.calls_per_episode) / len(starts)
        ), name


def test_experiment_shows_the_papers_shapes():
    """A small grid already shows: RECO requests far less than Imitation; the expert never does."""
    cfg = small(trajectories=(50,), trials=6, episodes=50)
    s = {r["agent"]: r for r in summarize(T.run(cfg, progress=False))}
    assert s["expert"]["frac_episodes_with_request"] == 0.0
    assert s["nearest_neighbor"]["frac_episodes_with_request"] == 0.0
    assert s["imitation"]["frac_episodes_with_request"] > 0.3
    assert (
        s["reco_dynamic"]["frac_episodes_with_request"]
        < 0.5 * s["imitation"]["frac_episodes_with_request"]
    )
    assert s["reco_dynamic"]["mean_reward"] > s["nearest_neighbor"]["mean_reward"]
    # requests are answered by the expert: imitation earns the expert's reward exactly
    assert s["imitation"]["mean_reward"] == s["expert"]["mean_reward"]


def test_confidence_interval_matches_scipy():
    from scipy import stats

    v = np.array([1.0, 2.0, 4.0, 7.0])
    lo, hi = stats.t.interval(0.98, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    assert confidence_half_width(v) == pytest.approx((hi - lo) / 2)
    assert np.isnan(confidence_half_width([1.0]))
    # bit for bit scipy.stats' quantile (the summary's numbers do not move without scipy.stats)
    rng = np.random.default_rng(0)
    for n in (2, 3, 30, 200, 1000):
        for conf in (0.5, 0.9, 0.98, 0.999):
            w = rng.normal(size=n)
            t = stats.t.ppf(0.5 + conf / 2.0, n - 1)
            assert confidence_half_width(w, conf) == float(t * w.std(ddof=1) / np.sqrt(n))


def test_figure_can_be_remade_from_the_csv(tmp_path):
    from factored_reco.experiments.plots import plot_from_csv

    T.run(small(), tmp_path, progress=False)
    png = plot_from_csv(tmp_path / "results.csv", tmp_path / "again.png")
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000


@pytest.mark.slow
def test_demo_prints_the_table_and_the_figure(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "factored_reco", "demo", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert f"figure:  {tmp_path / 'figure.png'}" in res.stdout
    s = {
        r["agent"]: r
        for r in summarize(read_results_csv(tmp_path / "results.csv"))
        if r["n_trajectories"] == 50
    }
    assert (
        s["reco_dynamic"]["frac_episodes_with_request"]
        < 0.2 * s["imitation"]["frac_episodes_with_request"]
    )


def test_another_config_in_the_same_folder_is_refused_unless_replaced(tmp_path):
    """The demo shares results/taxi with the full experiment: it replaces the config, never mixes parts."""
    first = T.run(small(trials=2), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="different configuration"):
        T.run(small(trials=2, seed=5), tmp_path, progress=False)
    other = T.run(small(trials=2, seed=5), tmp_path, progress=False, replace_config=True)
    assert other == T.run(small(trials=2, seed=5), progress=False) and other != first
    assert read_results_csv(tmp_path / "results.csv") == other
