"""The deployment experiment: requests fall with aggregation, RECO below imitation; outputs, seeds, CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from factored_reco.cli import main
from factored_reco.exceptions import ConfigError
from factored_reco.experiments.deployment import (
    COLUMNS,
    DeploymentConfig,
    first_last_tenth,
    run,
)
from factored_reco.experiments.runner import read_results_csv
from tests.domains import LAKE

GRID = DeploymentConfig(model="hazard_grid", trajectories=(1,), trials=6, episodes=30)


@pytest.fixture(scope="module")
def grid_rows():
    return run(GRID, progress=False)


def _per_agent(rows, episodes):
    out: dict[str, dict[str, float]] = {}
    for r in first_last_tenth(rows, episodes):
        d = out.setdefault(r["agent"], {"first": [], "last": [], "total": []})
        d["first"].append(r["requests_first_tenth"])
        d["last"].append(r["requests_last_tenth"])
        d["total"].append(r["requests_total"])
    return {a: {k: float(np.mean(v)) for k, v in d.items()} for a, d in out.items()}


def test_requests_fall_with_aggregation_and_reco_asks_less(grid_rows):
    means = _per_agent(grid_rows, GRID.episodes)
    for agent in ("imitation+aggregation", "reco_dynamic+aggregation", "reco_safe+aggregation"):
        assert means[agent]["last"] < means[agent]["first"], (agent, means[agent])
    assert means["reco_dynamic+aggregation"]["total"] < means["imitation+aggregation"]["total"]
    assert means["reco_safe+aggregation"]["total"] < means["imitation+aggregation"]["total"]
    # aggregation is what makes them fall: the same agents without it ask more
    for base in ("imitation", "reco_dynamic", "reco_safe"):
        assert means[base + "+aggregation"]["total"] < means[base]["total"]


def test_rows_columns_and_refits(grid_rows):
    assert list(grid_rows[0]) == list(COLUMNS)
    assert len(grid_rows) == 6 * GRID.trials * GRID.episodes
    plain = [r for r in grid_rows if "+" not in r["agent"]]
    assert all(r["refits_full"] == r["refits_columns"] == 0 for r in plain)
    # without aggregation the data never grows
    for trial in range(GRID.trials):
        sizes = {
            r["n_states_in_data"]
            for r in plain
            if r["trial"] == trial and r["agent"] == "imitation"
        }
        assert len(sizes) == 1
    reco = [r for r in grid_rows if r["agent"] == "reco_dynamic+aggregation"]
    assert sum(r["refits_full"] + r["refits_columns"] for r in reco) > 0
    # with aggregation, S_D only grows, by at most the requests of the episode
    for trial in range(GRID.trials):
        seq = [r for r in reco if r["trial"] == trial]
        grown = np.diff([r["n_states_in_data"] for r in seq])
        assert (grown >= 0).all()
        assert (grown <= np.array([r["requests"] for r in seq[1:]])).all()


def test_milliseconds_per_update_count_every_update_imitations_too(grid_rows):
    """Imitation has no recovery MDPs to refit: its updates were once not counted, so its
    "milliseconds per update" summed every update of a trial instead of averaging them."""
    for r in first_last_tenth(grid_rows, GRID.episodes):
        g = [
            x
            for x in grid_rows
            if (x["agent"], x["trial"]) == (r["agent"], r["trial"]) and x["requests"] > 0
        ]
        if r["agent"].endswith("+aggregation") and g:
            mean = 1000.0 * np.mean([x["update_seconds"] for x in g])
            assert r["update_ms"] == pytest.approx(mean), r
        else:
            assert r["update_ms"] == 0.0


def test_rows_do_not_depend_on_batching_or_other_agents(grid_rows):
    cfg = dataclasses.replace(
        GRID, trials=3, trials_per_task=1, agents=("reco_dynamic+aggregation", "imitation")
    )
    rows = run(cfg, progress=False)
    key = ("agent", "trial", "episode")
    ref = {tuple(r[k] for k in key): r for r in grid_rows}
    for r in rows:
        other = ref[tuple(r[k] for k in key)]
        for c in ("requests", "reward", "failed", "steps", "n_states_in_data"):
            assert r[c] == other[c], (r, other)


def test_outputs_and_resume(tmp_path):
    cfg = dataclasses.replace(
        GRID, trials=2, episodes=10, agents=("reco_safe+aggregation", "reco_safe")
    )
    rows = run(cfg, tmp_path, progress=False)
    for name in ("results.csv", "summary.md", "figure.png", "config.json"):
        assert (tmp_path / name).stat().st_size > 0
    back = read_results_csv(tmp_path / "results.csv")
    assert [(r["agent"], r["trial"], r["episode"], r["requests"]) for r in back] == [
        (r["agent"], r["trial"], r["episode"], r["requests"]) for r in rows
    ]
    text = (tmp_path / "summary.md").read_text()
    assert "Requests per episode, last tenth of the episodes" in text
    assert "| reco_safe+aggregation |" in text
    again = run(cfg, tmp_path, progress=False)  # resumed from the parts
    assert again == rows
    with pytest.raises(ConfigError, match="different configuration"):
        run(dataclasses.replace(cfg, episodes=11), tmp_path, progress=False)


def test_any_tabular_model_file(tmp_path):
    path = tmp_path / "lake.toml"
    path.write_text(LAKE)
    cfg = DeploymentConfig(
        model=str(path),
        trajectories=(2,),
        trials=2,
        episodes=6,
        start="uniform",
        agents=("imitation+aggregation", "reco_row+aggregation", "reco_col"),
    )
    rows = run(cfg, progress=False)
    assert {r["agent"] for r in rows} == set(cfg.agents)
    assert all(r["model"] == "lake" for r in rows)


def test_bad_configs():
    with pytest.raises(
        ConfigError,
        match=r"unknown agent 'dqn\+aggregation' \(allowed: imitation, imitation\+aggregation",
    ):
        DeploymentConfig(model="hazard_grid", agents=("dqn+aggregation",)).validate()
    with pytest.raises(ConfigError, match=r"episodes must be an integer in 1\.\.10000000"):
        DeploymentConfig(model="hazard_grid", episodes=0).validate()


def test_cli(tmp_path, capsys):
    out = tmp_path / "dep"
    rc = main(
        [
            "experiment",
            "deployment",
            "hazard_grid",
            "--trials",
            "2",
            "--episodes",
            "5",
            "--trajectories",
            "1",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "Requests in all episodes" in text and f"wrote {out / 'figure.png'}" in text
    assert main(["experiment", "deployment"]) == 2
    err = capsys.readouterr().err
    assert "experiment deployment needs a model: factored-reco experiment deployment MODEL" in err
    assert main(["experiment", "taxi", "hazard_grid"]) == 2
    assert "experiment taxi takes one name" in capsys.readouterr().err
    assert main(["experiment", "deployment", "navigation"]) == 2
    assert "continuous variables" in capsys.readouterr().err


# ------------------------------------------- the user's expert, tasks without a P table

BLACKJACK_EXPERT = "tests.user_experts:blackjack_policy"


def _raw_blackjack(seed: int) -> tuple[float, list[tuple[int, int, int]]]:
    """The return and the states of the expert's game on the raw gymnasium env, reset with ``seed``."""
    import gymnasium as gym

    env = gym.make("Blackjack-v1")
    obs, _ = env.reset(seed=int(seed))
    total, seen = 0.0, []
    while True:
        seen.append(tuple(int(v) for v in obs))
        obs, r, term, trunc, _ = env.step(int(obs[0] < 17))  # hit below 17
        total += float(r)
        if term or trunc:
            return total, seen


@pytest.fixture(scope="module")
def blackjack_deployment():
    cfg = DeploymentConfig(
        model="blackjack",
        expert=BLACKJACK_EXPERT,
        trajectories=(10,),
        trials=3,
        episodes=40,
        agents=("imitation", "imitation+aggregation", "reco_hand+aggregation", "reco_hand"),
    )
    return cfg, run(cfg, progress=False)


def test_without_a_table_every_game_is_the_experts_game_on_the_raw_environment(
    blackjack_deployment,
):
    """Episodes by env.step from the cell's reset seeds, the user's expert answering.

    Every agent here takes the expert's action wherever it acts (its data is
    the expert's, its recovery moves are hits below 17, and every request is
    answered by the expert), so each game equals the expert's own game on the
    raw gymnasium environment reset with the same seed; plain imitation asks
    exactly in the states of that game outside its data.
    """
    from factored_reco.experiments.tabular import cell_inputs

    cfg, rows = blackjack_deployment
    tab = cfg.validate().tabular()
    for trial in range(cfg.trials):
        data, seeds, _ = cell_inputs(tab, 10, trial)
        np.testing.assert_array_equal(
            data.actions, (data.states[:, 0] < 17).astype(np.int64)
        )  # the expert demonstrates
        visited = {tuple(s) for s in data.states.tolist()}
        mine = [r for r in rows if r["trial"] == trial]
        for k, seed in enumerate(seeds):
            reward, states = _raw_blackjack(seed)
            for r in (r for r in mine if r["episode"] == k):
                assert r["reward"] == reward and r["steps"] == len(states), (r, reward, states)
                assert r["failed"] == int(reward < 0)  # blackjack.toml: a loss is a failure
            plain = next(r for r in mine if r["episode"] == k and r["agent"] == "imitation")
            assert plain["requests"] == sum(s not in visited for s in states)


def test_without_a_table_answers_are_learned_and_reco_asks_less(blackjack_deployment):
    cfg, rows = blackjack_deployment
    means = _per_agent(rows, cfg.episodes)
    for base in ("imitation", "reco_hand"):
        assert means[base + "+aggregation"]["total"] < means[base]["total"], means
        assert means[base + "+aggregation"]["last"] < means[base + "+aggregation"]["first"]
    assert means["reco_hand"]["total"] < means["imitation"]["total"]
    for trial in range(cfg.trials):
        seq = [r for r in rows if r["trial"] == trial and r["agent"] == "imitation+aggregation"]
        grown = np.diff([r["n_states_in_data"] for r in seq])
        assert (grown >= 0).all() and (grown <= [r["requests"] for r in seq[1:]]).all()


def test_without_a_table_on_a_second_domain_the_slippery_hidden_lake(tmp_path):
    """MultiDiscrete observations, slipping moves, holes that fail: rows consistent, answers learned."""
    from tests import user_experts as UE

    path = tmp_path / "hidden_lake.toml"
    path.write_text(UE.HIDDEN_LAKE)
    cfg = DeploymentConfig(
        model=str(path),
        expert="tests.user_experts:lake_expert",
        trajectories=(3,),
        trials=3,
        episodes=30,
        agents=("imitation+aggregation", "imitation", "reco_dynamic+aggregation"),
    )
    rows = run(cfg, progress=False)
    assert len(rows) == 3 * 3 * 30 and {r["max_steps"] for r in rows} == {100}
    for r in rows:
        assert r["reward"] in (0.0, 1.0) and 1 <= r["steps"] <= 100
        assert r["requests"] <= r["steps"]
    means = _per_agent(rows, cfg.episodes)
    assert means["imitation+aggregation"]["total"] < means["imitation"]["total"]
    # the same seeds give the same rows
    again = run(dataclasses.replace(cfg, trials=1, agents=("imitation",)), progress=False)
    assert again == [r for r in rows if r["trial"] == 0 and r["agent"] == "imitation"]


def test_a_users_expert_on_a_task_with_a_table_deploys_as_the_optimal_one():
    """The hazard grid's P steps the episodes; the optimal policy handed over as the user's gives the same rows."""
    base = dict(model="hazard_grid", trajectories=(1,), trials=2, episodes=8)
    default = run(DeploymentConfig(**base), progress=False)
    mine = run(DeploymentConfig(**base, expert="tests.user_experts:HazardOptimal"), progress=False)
    assert [{k: v for k, v in r.items() if k != "update_seconds"} for r in mine] == [
        {k: v for k, v in r.items() if k != "update_seconds"} for r in default
    ]


def test_cli_deployment_with_the_users_expert_and_without_a_table(tmp_path, capsys):
    out = tmp_path / "dep"
    bundled = "factored_reco.experts:blackjack_expert"
    argv = ["experiment", "deployment", "blackjack", "--expert", bundled]
    grid = ["--trials", "2", "--episodes", "6", "--trajectories", "3", "--no-progress"]
    assert main(argv + grid + ["--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Requests in all episodes" in text and "A quick run (--quick)" in text
    assert "Percent of episodes that failed" in text  # lost games, by the model's [failure]
    summary = (out / "summary.md").read_text()
    assert f"`{bundled}`" in summary and "**A quick run**" in summary
    rows = read_results_csv(out / "results.csv")
    assert {r["trial"] for r in rows} == {0, 1} and {r["episode"] for r in rows} == set(range(6))
    # every setting checked before any work: nothing written, one line naming the fix
    bad = tmp_path / "bad"
    plain = ["experiment", "deployment", "blackjack"] + grid + ["--out", str(bad)]
    assert main(plain) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "has no transition table P" in err, err
    assert "--expert package.module:function" in err
    for extra, message in (
        (["--start", "uniform"], "start 'uniform' needs the environment's transition table P"),
        (["--expert", "nomodule"], "expected package.module:function"),
        (["--expert", "tests.user_experts:answers_nan"], "expert tests.user_experts:answers_nan"),
        (["--set", "agents=reco_total,dqn"], "unknown agent 'dqn'"),
    ):
        assert main(argv + grid + extra + ["--out", str(bad)]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and message in err, err
    assert not bad.exists()


def test_with_the_table_stepped_or_hidden_every_deployed_agent_learns_the_same_answers(tmp_path):
    """FrozenLake without slipping, its P stepped (FrozenLake-v1) or hidden (env.step): equal rows.

    The same agents (fitted on the same random moves, so that they wander off
    their data and ask), the same expert answering, the same episode keys:
    nothing else is random, so each episode's requests and takeovers, the
    answers each aggregating agent learns (its ``S_D`` after every episode,
    its refits), the rewards and the failure steps (the holes) agree episode
    for episode in the two paths. (Where the lake slips, the outcomes come
    from two generators, the environment's own and the table rollouts'
    counter-based draws, so only what the request log means can be pinned,
    in tests/test_env_stepping.py.)
    """
    from factored_reco import Dataset
    from factored_reco.envs import dynamics_for
    from factored_reco.experiments.deployment import _deploy_runs, _deployment_context, _make
    from factored_reco.experiments.rollouts import episode_keys
    from tests import user_experts as UE

    shown, hidden = tmp_path / "lake.toml", tmp_path / "hidden_lake.toml"
    shown.write_text(LAKE)
    env_line = 'env = "user_experts/HiddenLake-v0"\n'
    hidden.write_text(
        UE.HIDDEN_LAKE.replace(env_line, env_line + "env_kwargs = { is_slippery = false }\n")
    )
    dyn = dynamics_for(str(shown))
    rng = np.random.default_rng(10)  # random moves from frozen cells, some with two actions
    s = rng.choice([i for i, c in enumerate("".join(UE.LAKE_MAP)) if c in "SF"], size=12)
    a = rng.integers(0, 4, size=12)
    moves = (s, a, dyn.next_states[s, a, 0], dyn.rewards[s, a, 0], dyn.terminated[s, a, 0])
    agents = (
        "imitation+aggregation",
        "imitation",
        "reco_row+aggregation",
        "reco_dynamic+aggregation",
        "reco_safe+aggregation",
    )
    K = 25
    rows = {}
    # starts: with P the start state ids, without it the reset seeds (the lake starts in cell 0)
    for path, starts in ((shown, np.zeros(K, dtype=np.int64)), (hidden, np.arange(K))):
        cfg = DeploymentConfig(
            model=str(path), expert="tests.user_experts:lake_expert", episodes=K, agents=agents
        ).validate()
        context = _deployment_context(cfg)
        assert (context[1] is None) == (path == hidden)
        model = context[0]
        grid = np.array([[i // 4, i % 4] for i in range(16)])
        data = Dataset(
            model, grid[moves[0]], moves[1], grid[moves[2]], moves[3], moves[4], np.arange(12)
        )
        runs = [
            (0, name, _make(name, model, data, cfg), starts, episode_keys(j, K), "+" in name)
            for j, name in enumerate(agents)
        ]
        rows[path] = [
            {k: v for k, v in r.items() if k not in ("model", "update_seconds")}
            for r in _deploy_runs(cfg, context, runs, 1)
        ]
    assert rows[hidden] == rows[shown]
    learner = [r for r in rows[shown] if r["agent"] == "reco_dynamic+aggregation"]
    assert sum(r["requests"] for r in rows[shown] if r["agent"] == "imitation") > K
    assert learner[-1]["n_states_in_data"] > len(set(s.tolist()))  # the answers were learned
    assert any(r["refits_full"] for r in learner) and any(r["failures"] for r in rows[shown])
