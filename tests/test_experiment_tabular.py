"""The tabular experiment on any model file: the CLI, taxi as a preset, failed episodes, domains nobody wrote for."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from factored_reco import FactoredModel, load_model
from factored_reco.agents.imitation import ImitationPolicy
from factored_reco.agents.reco import RecoAgent
from factored_reco.agents.supervisors import SupervisedPolicy, Supervisor
from factored_reco.cli import main
from factored_reco.exceptions import ConfigError
from factored_reco.experiments import tabular as TB
from factored_reco.experiments import taxi as T
from factored_reco.experiments.runner import read_results_csv
from factored_reco.experiments.summary import summarize
from tests.domains import CLIFF, LAKE

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "reference"


def _csv_without(path, drop=("frac_episodes_failed", "failures_per_episode")) -> list[list[str]]:
    with open(path, newline="") as fh:
        table = list(csv.reader(fh))
    keep = [i for i, c in enumerate(table[0]) if c not in drop]
    return [[row[i] for i in keep] for row in table]


def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ------------------------------------------------------------------ taxi is a preset


@pytest.mark.parametrize(
    ("model", "reference", "grid"),
    [
        ("taxi", "taxi_small_ebebb6a.csv", {"trajectories": (1, 10), "trials": 3, "episodes": 20}),
        (
            "taxi_rainy",
            "taxi_rainy_small_ebebb6a.csv",
            {"trajectories": (1, 10, 50), "trials": 6, "episodes": 30},
        ),
    ],
    ids=["taxi", "rainy"],
)
def test_figure4_numbers_did_not_move(tmp_path, model, reference, grid):
    """Regression: the taxi experiment before it became a preset of the generic one (commit ebebb6a).

    The reference CSVs were written by that commit's ``experiment taxi`` code
    with these settings; the generic experiment must give the same rows, apart
    from the new columns ``frac_episodes_failed`` and ``failures_per_episode``
    (all zero on taxi: it declares no failure). The rainy one was rewritten by the same code after
    ``models/taxi_rainy.toml`` lost its spurious parent ``x`` of ``y'`` under
    south and north (gymnasium's P table has none; ``learn_dbn`` found it), which
    changes the Factored Batch RL rows only.
    """
    agents = tuple(a for a in T.TaxiConfig().validate().agents if a != "reco_safe")
    cfg = T.TaxiConfig(model=model, agents=agents, trials_per_task=grid["trials"], **grid)
    T.run(cfg, tmp_path, progress=False)
    assert _csv_without(tmp_path / "results.csv") == _csv_without(REFERENCE / reference)
    assert {r["frac_episodes_failed"] for r in read_results_csv(tmp_path / "results.csv")} == {0.0}


def test_experiment_taxi_equals_the_generic_experiment_on_the_model_file(tmp_path, capsys):
    common = ["--trials", "2", "--trajectories", "1,20", "--episodes", "10", "--no-progress"]
    code, out, _ = _cli(capsys, "experiment", "taxi", *common, "--out", tmp_path / "preset")
    assert code == 0 and f"wrote {tmp_path / 'preset' / 'results.csv'}" in out
    generic = ["experiment", ROOT / "models" / "taxi.toml", *common, "--out", tmp_path / "file"]
    assert _cli(capsys, *generic, "--set", "nn_abstraction=xy")[0] == 0
    preset = (tmp_path / "preset" / "results.csv").read_bytes()
    assert preset == (tmp_path / "file" / "results.csv").read_bytes()
    # the generic default for Nearest Neighbor is the finest declared abstraction, xyp
    assert _cli(capsys, *generic[:-1], tmp_path / "finest")[0] == 0

    def nn_rewards(folder):
        rows = read_results_csv(tmp_path / folder / "results.csv")
        return [r["mean_reward"] for r in rows if r["agent"] == "nearest_neighbor"]

    assert nn_rewards("finest") != nn_rewards("preset")
    assert TB.TabularConfig(model="taxi").validate().nn_abstraction == "xyp"


# ------------------------------------------------------------------ names and dispatch


def test_names_resolve_to_the_right_experiment(tmp_path, capsys):
    code, _, err = _cli(capsys, "experiment", "taxi-sunny")
    assert code == 2 and "'taxi-sunny' is not one of the paper's experiments" in err
    code, _, err = _cli(capsys, "experiment", ROOT / "models" / "navigation.toml")
    # a continuous model file runs the generic continuous experiment, which needs an expert
    assert code == 2 and "needs a scripted expert" in err
    bad = tmp_path / "bad.toml"
    bad.write_text(LAKE + 'safe = ["row", "col"]\n')
    code, _, err = _cli(capsys, "experiment", bad, "--trials", "1")
    assert code == 2 and "abstraction 'safe' would give the agent 'reco_safe'" in err
    assert "Traceback" not in err


def test_config_fills_empty_fields_from_the_model():
    cfg = TB.TabularConfig(model="hazard_grid").validate()
    assert cfg.abstractions == ("row", "cell") and cfg.nn_abstraction == "cell"
    assert cfg.max_steps == gym.spec("factored_reco/HazardGrid-v0").max_episode_steps == 50
    assert cfg.agents[:6] == (
        "expert",
        "imitation",
        "nearest_neighbor",
        "factored_batch_rl",
        "reco_row",
        "reco_cell",
    )
    assert cfg.validate() == cfg
    with pytest.raises(ConfigError, match="model must name a model file"):
        TB.TabularConfig().validate()
    with pytest.raises(ConfigError, match="unknown agent 'reco_xy'"):
        dataclasses.replace(cfg, agents=("reco_xy",)).validate()


# ------------------------------------------------------------------ domains nobody wrote for


def test_frozen_lake_end_to_end_from_a_model_file(tmp_path, capsys):
    """FrozenLake-v1 (not slippery) with uniform starts: {row} walks into holes, and that counts as failure."""
    lake = tmp_path / "lake.toml"
    lake.write_text(LAKE)
    out = tmp_path / "out"
    code, stdout, err = _cli(
        capsys,
        "experiment",
        lake,
        "--trials",
        "4",
        "--trajectories",
        "2,6",
        "--episodes",
        "30",
        "--no-progress",
        "--out",
        out,
        "--set",
        "start=uniform",
    )
    assert code == 0, err
    for name in ("results.csv", "summary.md", "figure.png", "config.json"):
        assert (out / name).is_file()
    rows = read_results_csv(out / "results.csv")
    assert {r["agent"] for r in rows} == {
        "expert",
        "imitation",
        "nearest_neighbor",
        "factored_batch_rl",
        "reco_row",
        "reco_col",
        "reco_dynamic",
    } | (
        {"reco_safe"}
        if "reco_safe" in TB.TabularConfig(model=str(lake)).validate().agents
        else set()
    )
    assert {r["max_steps"] for r in rows} == {100}  # FrozenLake-v1's registered TimeLimit
    assert {r["model"] for r in rows} == {"lake"}
    s = {(r["agent"], r["n_trajectories"]): r for r in summarize(rows)}
    assert s["expert", 2]["frac_episodes_failed"] == 0.0
    assert s["expert", 2]["mean_reward"] == 1.0  # every uniform start reaches the goal
    failed = sum(s[a, n]["frac_episodes_failed"] for a in ("reco_row", "reco_col") for n in (2, 6))
    assert failed > 0
    summary = (out / "summary.md").read_text()
    assert "Percent of episodes that failed" in summary and "% failed @2" in summary


def test_cliff_walking_has_no_registered_limit_and_no_failures(tmp_path, capsys):
    cliff = tmp_path / "cliff.toml"
    cliff.write_text(CLIFF)
    out = tmp_path / "out"
    code, _, err = _cli(
        capsys,
        "experiment",
        cliff,
        "--trials",
        "2",
        "--trajectories",
        "3",
        "--episodes",
        "10",
        "--no-progress",
        "--out",
        out,
        "--set",
        "start=uniform",
        "--set",
        "agents=expert,imitation,nearest_neighbor,reco_col,reco_dynamic",
    )
    assert code == 0, err
    rows = read_results_csv(out / "results.csv")
    assert {r["max_steps"] for r in rows} == {200}  # CliffWalking-v1 registers none
    # the cliff sends the walker back to the start (reward -100) without ending the episode
    assert {r["frac_episodes_failed"] for r in rows} == {0.0}
    assert "that failed" not in (out / "summary.md").read_text()


# ------------------------------------------------------------------ failed episodes


def test_failed_episodes_match_env_step_with_the_core_agents(tmp_path):
    """One hazard-grid cell replayed through gymnasium's env.step: rewards, requests and failures agree."""
    cfg = TB.TabularConfig(
        model="hazard_grid",
        trajectories=(3,),
        trials=1,
        episodes=40,
        agents=("imitation", "reco_row", "reco_dynamic"),
    )
    rows = {r["agent"]: r for r in TB.run(cfg, progress=False)}
    data, starts, _ = TB.cell_inputs(cfg, 3, 0)
    model, _, expert = TB._context("hazard_grid")[:3]
    expert.bind(model)
    threshold = float(data.rewards[data.terminated].min())
    assert threshold == 20.0  # the expert ends only at its goal
    env = gym.make("factored_reco/HazardGrid-v0")
    agents = {
        "imitation": ImitationPolicy(seed=0).fit(data),
        "reco_row": RecoAgent(model, data, ["row"], seed=0),
        "reco_dynamic": RecoAgent(model, data, ["row", "cell"], seed=0),
    }
    total_failed = 0
    for name, agent in agents.items():
        sup = Supervisor(expert)
        policy = SupervisedPolicy(agent, sup)
        totals, failed = [], 0
        for e, s0 in enumerate(starts):
            env.reset(seed=0)
            env.unwrapped.s = int(s0)
            s, total, t = int(s0), 0.0, 0
            while True:
                a = int(policy.act_batch(data.space.decode(np.array([s])), episodes=e, steps=t)[0])
                s, r, term, trunc, _ = env.step(a)
                total, t = total + r, t + 1
                if term or trunc:
                    break
            totals.append(total)
            failed += bool(term and r < threshold)
        row = rows[name]
        assert row["mean_reward"] == pytest.approx(np.mean(totals), abs=1e-12), name
        assert row["requests_per_episode"] == pytest.approx(sup.calls / len(starts)), name
        assert row["frac_episodes_failed"] == pytest.approx(failed / len(starts)), name
        total_failed += failed
    assert rows["imitation"]["frac_episodes_failed"] == 0.0 and total_failed > 0


def test_without_a_failure_table_episodes_are_judged_against_one_reference(tmp_path):
    """The default rule in an experiment: the best end of one reference data set per
    experiment (regression: each trial's own data, so a trial of one trajectory called a
    third of the expert's episodes failed)."""
    doc = load_model("hazard_grid").to_dict()
    del doc["failure"]
    path = tmp_path / "plain.toml"
    path.write_text(FactoredModel.from_dict(doc).to_toml())
    cfg = TB.TabularConfig(model=str(path), trajectories=(1, 5))
    ref = TB.failure_reference(cfg)
    assert ref is not None and ref.n_episodes == TB.REFERENCE_TRAJECTORIES
    assert TB.failure_reference(cfg) is ref  # drawn once per experiment (cached)
    outcomes = TB.failure_outcomes(cfg)
    dyn = TB._context(cfg.model)[1]
    # the reference's best end is the goal (+20): the hazards' ends (-20) fail
    np.testing.assert_array_equal(outcomes, dyn.terminated & (dyn.rewards < 20.0))
    assert TB.failure_outcomes(TB.TabularConfig(model="hazard_grid")).any()


# ------------------------------------------------------------------ the hazard domain: why `safe` exists


@pytest.fixture(scope="module")
def hazard_rows():
    """One small experiment on the bundled hazard grid, shared by the assertions below."""
    cfg = TB.TabularConfig(
        model="hazard_grid",
        trajectories=(2, 5, 10),
        trials=10,
        episodes=50,
        agents=("imitation", "reco_row", "reco_cell", "reco_dynamic", "reco_safe"),
        trials_per_task=10,
    )
    return TB.run(cfg, progress=False)


def test_hazard_reco_safe_never_fails(hazard_rows):
    safe = [r for r in hazard_rows if r["agent"] == "reco_safe"]
    assert len(safe) == 30 and all(r["frac_episodes_failed"] == 0.0 for r in safe)


def test_hazard_reco_safe_never_requests_more_than_imitation_and_clearly_less(hazard_rows):
    by = {(r["agent"], r["n_trajectories"], r["trial"]): r for r in hazard_rows}
    key = "frac_episodes_with_request"
    for (agent, n, trial), r in by.items():
        if agent == "reco_safe":
            assert r[key] <= by["imitation", n, trial][key], (n, trial)
            assert r["requests_per_episode"] <= by["imitation", n, trial]["requests_per_episode"]
    s = {(r["agent"], r["n_trajectories"]): r for r in summarize(hazard_rows)}
    safe, imitation = (sum(s[a, n][key] for n in (5, 10)) for a in ("reco_safe", "imitation"))
    assert safe < 0.75 * imitation  # measured over 200 trials: 0.55


def test_hazard_reco_dynamic_fails_where_reco_safe_does_not(hazard_rows):
    """Dynamic RECO over all declared abstractions uses {row} where {row, col} cannot recover:
    straight down a column, onto a hazard the abstraction cannot see."""
    failed = {
        a: sum(r["frac_episodes_failed"] for r in hazard_rows if r["agent"] == a)
        for a in ("reco_row", "reco_dynamic", "reco_cell", "imitation")
    }
    assert failed["reco_dynamic"] > 0 and failed["reco_row"] > 0
    assert failed["reco_cell"] == 0 and failed["imitation"] == 0
    # and it is the safe agent that recovers with {row, col} only
    s = {(r["agent"], r["n_trajectories"]): r for r in summarize(hazard_rows)}
    assert (
        s["reco_safe", 5]["frac_episodes_with_request"]
        == s["reco_cell", 5]["frac_episodes_with_request"]
    )


@pytest.mark.parametrize(
    ("model", "abstractions"),
    [("hazard_grid", ()), ("taxi", ()), ("taxi_rainy", ()), ("hazard_grid", ("row",))],
    ids=["hazard", "taxi", "rainy", "hazard-row-only"],
)
def test_reco_safe_table_matches_the_core_agent(model, abstractions):
    """The tabulated reco_safe equals RecoAgent(..., abstractions="safe") in every state."""
    from factored_reco import collect
    from factored_reco.consistency import check_abstractions
    from factored_reco.recovery.mdp import REQUEST

    cfg = TB.TabularConfig(
        model=model,
        abstractions=abstractions,
        greedy_imitation=True,
        agents=("reco_dynamic", "reco_safe"),
    ).validate()
    m, _, expert, _, states = TB._context(model)
    data = collect(m, 20, seed=3)
    tables = TB.run_cell_tables(cfg, data)
    if abstractions:
        checks = check_abstractions(m, data, list(abstractions))
        safe = [list(c.variables) for c in checks.values() if c.safe] or [list(m.variable_names)]
        ref_agent = RecoAgent(m, data, safe, greedy=True)
    else:
        ref_agent = RecoAgent(m, data, "safe", greedy=True)
    ref = ref_agent.act_batch(states)
    table = tables["reco_safe"]
    np.testing.assert_array_equal(table.request, ref == REQUEST)
    np.testing.assert_array_equal(
        table.probs.argmax(axis=1), np.where(ref == REQUEST, expert.actions_, ref)
    )
    dynamic = tables["reco_dynamic"]
    same = (table.probs == dynamic.probs).all() and (table.request == dynamic.request).all()
    # taxi's declared abstractions are all safe (its one end is the goal); not so on the hazard grid
    assert same == (model == "taxi")
