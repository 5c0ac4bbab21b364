"""Tabular tasks without a transition table: collected and evaluated by ``env.step``, with the user's expert.

gymnasium's Blackjack-v1 (a Tuple observation, no ``P``) and FrozenLake
behind a wrapper that hides its table (``tests/user_experts.py``,
``MultiDiscrete`` observations) are the two domains; the references are the
raw gymnasium environments and, where the table exists, the vectorized
rollouts of the same tables.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import ConfigError, Dataset, FactoredModel, collect, load_model
from factored_reco.cli import main
from factored_reco.data.user_expert import CheckedExpert
from factored_reco.envs import dynamics_for
from factored_reco.envs.stepping import EnvStepper
from factored_reco.experiments.rollouts import (
    PolicyTable,
    episode_keys,
    rollout_env_tables,
    rollout_tables,
)
from factored_reco.experiments.tabular import TabularConfig, run
from tests import user_experts as UE

pytestmark = pytest.mark.filterwarnings("ignore:.*WARN")

BLACKJACK_EXPERT = "tests.user_experts:blackjack_policy"
LAKE_EXPERT = "tests.user_experts:lake_expert"


@pytest.fixture(scope="module")
def hidden_lake(tmp_path_factory):
    path = tmp_path_factory.mktemp("lake") / "hidden_lake.toml"
    path.write_text(UE.HIDDEN_LAKE)
    return str(path)


def _raw_returns(env_id, policy, n, seed, **kwargs):
    """Episode returns of ``policy`` on the raw gymnasium environment (an independent estimate)."""
    import gymnasium as gym

    env = gym.make(env_id, **kwargs)
    out = np.zeros(n)
    env.reset(seed=seed)  # one seed, then the environment's own stream
    for i in range(n):
        obs, _ = env.reset()
        while True:
            obs, r, term, trunc, _ = env.step(policy(obs))
            out[i] += r
            if term or trunc:
                break
    return out


# ------------------------------------------------------------------ the rollouts


def test_stepping_the_environment_gives_the_table_rollouts_episode_for_episode(hidden_lake):
    """FrozenLake without slipping, P hidden: the same tables, keys and starts, the same episodes."""
    lake = FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
        }
    )
    dyn = dynamics_for(lake)
    hidden = load_model(hidden_lake)
    doc = hidden.to_dict()
    doc["model"]["env_kwargs"] = {"is_slippery": False}
    stepper = EnvStepper(FactoredModel.from_dict(doc), max_steps=30)
    assert not stepper.has_table
    rng = np.random.default_rng(0)
    tables = []
    for _ in range(3):  # stochastic agents that request in some states
        probs = rng.dirichlet(np.ones(4), size=16)
        tables.append(PolicyTable(probs, rng.random(16) < 0.3))
    expert = CheckedExpert(UE.lake_expert, stepper.model)
    sup = expert.act_batch(np.array([[s // 4, s % 4] for s in range(16)]))
    tables = [PolicyTable.supervised(t.probs, t.request, sup) for t in tables]
    n = 120
    tix = np.arange(n) % 3
    keys = episode_keys(7, n)
    ref = rollout_tables(
        dyn, tables, np.zeros(n, dtype=np.int64), table_index=tix, keys=keys, max_steps=30
    )
    out = rollout_env_tables(
        stepper, tables, np.arange(n), table_index=tix, keys=keys, supervisor=expert
    )
    np.testing.assert_array_equal(out.returns, ref.returns)
    np.testing.assert_array_equal(out.requests, ref.requests)
    np.testing.assert_array_equal(out.steps, ref.steps)
    np.testing.assert_array_equal(out.terminated, ref.terminated)


def test_stepped_takeovers_and_request_logs_equal_the_table_rollouts(hidden_lake):
    """HG-DAgger's gating by env.step: the same requests, takeovers and logged answers as on P."""
    lake = FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
        }
    )
    dyn = dynamics_for(lake)
    doc = load_model(hidden_lake).to_dict()
    doc["model"]["env_kwargs"] = {"is_slippery": False}
    stepper = EnvStepper(FactoredModel.from_dict(doc), max_steps=40)
    expert = CheckedExpert(UE.lake_expert, stepper.model)
    sup = expert.act_batch(np.array([[s // 4, s % 4] for s in range(16)]))
    rng = np.random.default_rng(1)
    tables = [
        PolicyTable.supervised(rng.dirichlet(np.ones(4), size=16), rng.random(16) < 0.4, sup)
        for _ in range(4)
    ]
    covered = rng.random((4, 16)) < 0.5
    takeover = np.array([True, False, True, True])
    n = 160
    tix, keys = np.arange(n) % 4, episode_keys(11, n)
    common = dict(table_index=tix, keys=keys, log_requests=True, takeover=takeover, covered=covered)
    ref = rollout_tables(
        dyn,
        tables,
        np.zeros(n, dtype=np.int64),
        max_steps=40,
        supervisor_actions=sup,
        failure=_in_a_hole(dyn.rewards, dyn.terminated),
        **common,
    )
    out = rollout_env_tables(
        stepper, tables, np.arange(n), supervisor=expert, judge=_in_a_hole, **common
    )
    plain = rollout_tables(
        dyn, tables, np.zeros(n, dtype=np.int64), table_index=tix, keys=keys, max_steps=40
    )
    assert ref.requests.sum() > plain.requests.sum()  # the supervisor kept control at times
    assert ref.failures.sum() > 0 and ref.request_log["failed"].any()
    for field in ("returns", "requests", "steps", "terminated", "failures"):
        np.testing.assert_array_equal(getattr(out, field), getattr(ref, field), err_msg=field)
    assert out.request_log.keys() == ref.request_log.keys()
    for key, value in ref.request_log.items():
        np.testing.assert_array_equal(out.request_log[key], value, err_msg=key)


def _in_a_hole(rewards, terminated):
    """FrozenLake's failure steps: an end without the goal's reward (a hole)."""
    return np.asarray(terminated, dtype=bool) & (np.asarray(rewards) < 1)


def _check_request_log(out, dyn, sup, tix, every):
    """What a request log means, whichever path wrote it (``every``: tables that request everywhere).

    One entry per request of its episode; each entry a transition the true
    table ``P`` allows, from the supervisor's action, with ``P``'s reward and
    end and the failure flag of that step; entries by step, then by episode
    (pinned on the episodes whose every step requests: there the ``j``-th
    entry of an episode is its step ``j``, and the entries chain).
    """
    log = out.request_log
    np.testing.assert_array_equal(np.bincount(log["episode"], minlength=len(tix)), out.requests)
    s, a, s2 = log["state"], log["action"], log["next_state"]
    np.testing.assert_array_equal(a, sup[s])
    hit = (dyn.next_states[s, a] == s2[:, None]) & (dyn.probs[s, a] > 0)
    assert hit.any(axis=1).all()  # every logged move is one P allows
    k = np.argmax(hit, axis=1)  # FrozenLake: an outcome's next state fixes its reward and end
    np.testing.assert_array_equal(log["reward"], dyn.rewards[s, a, k])
    np.testing.assert_array_equal(log["terminated"], dyn.terminated[s, a, k])
    np.testing.assert_array_equal(log["failed"], _in_a_hole(log["reward"], log["terminated"]))
    full = np.isin(tix[log["episode"]], every)
    eps = log["episode"][full]
    rank = np.zeros(len(eps), dtype=np.int64)  # the step of each entry of an always-asking episode
    for e in np.unique(eps):
        rank[eps == e] = np.arange(np.count_nonzero(eps == e))
    np.testing.assert_array_equal(np.lexsort((eps, rank)), np.arange(len(eps)))
    for e in np.unique(eps):
        mine = np.flatnonzero(full)[eps == e]
        np.testing.assert_array_equal(s2[mine[:-1]], s[mine[1:]])
        assert len(mine) == out.steps[e]


def test_a_stepped_request_log_means_what_the_table_rollouts_log_means(hidden_lake):
    """The slippery lake, P hidden: its outcomes come from the environment's own generator, so
    the episodes differ from the table rollouts' (whose outcomes are counter-based draws), but
    the logged answers (what an aggregating agent learns) read the same in both paths."""
    lake = FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1"},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
        }
    )
    dyn = dynamics_for(lake)
    stepper = EnvStepper(hidden_lake, max_steps=30)
    expert = CheckedExpert(UE.lake_expert, stepper.model)
    sup = expert.act_batch(np.array([[s // 4, s % 4] for s in range(16)]))
    rng = np.random.default_rng(2)
    requests = [rng.random(16) < 0.4, rng.random(16) < 0.4, np.ones(16, dtype=bool)]
    tables = [PolicyTable.supervised(rng.dirichlet(np.ones(4), size=16), r, sup) for r in requests]
    n = 150
    tix, keys = np.arange(n) % 3, episode_keys(5, n)
    common = dict(
        table_index=tix,
        keys=keys,
        log_requests=True,
        takeover=np.array([True, False, False]),
        covered=rng.random((3, 16)) < 0.5,
    )
    out = rollout_env_tables(
        stepper, tables, np.arange(n), supervisor=expert, judge=_in_a_hole, **common
    )
    ref = rollout_tables(
        dyn,
        tables,
        np.zeros(n, dtype=np.int64),
        max_steps=30,
        supervisor_actions=sup,
        failure=_in_a_hole(dyn.rewards, dyn.terminated),
        **common,
    )
    for result in (out, ref):
        _check_request_log(result, dyn, sup, tix, every=[2])
        assert result.request_log["failed"].any() and len(result.request_log["state"]) > 500
    assert not np.array_equal(out.steps, ref.steps)  # two streams: not the same episodes


def test_an_episode_depends_only_on_its_seed_not_on_the_pool():
    stepper = EnvStepper("blackjack")

    def act(s, e, t):
        return np.where(s[:, 0] < 15, 1, 0)

    a = stepper.rollout(act, seeds=range(40), pool=1)
    b = stepper.rollout(act, seeds=range(40), pool=7)
    for key in ("returns", "lengths", "states", "actions", "episode"):
        np.testing.assert_array_equal(a[key], b[key])


# ---------------------------------------------------------------- collection


def test_collected_actions_are_the_experts_on_every_row(hidden_lake, tmp_path, capsys):
    expert = CheckedExpert(BLACKJACK_EXPERT, "blackjack")
    data = collect("blackjack", 300, seed=4, expert=BLACKJACK_EXPERT)
    np.testing.assert_array_equal(data.actions, expert.act_batch(data.states))
    ends = np.r_[data.episode[1:] != data.episode[:-1], True]
    assert data.terminated[ends].all() and not data.terminated[~ends].any()  # blackjack always ends
    assert data.n_episodes == 300 and set(np.unique(data.actions)) == {0, 1}
    # the CLI writes the same rows
    out = tmp_path / "bj.npz"
    assert (
        main(
            [
                "collect",
                "blackjack",
                "--expert",
                BLACKJACK_EXPERT,
                "--trajectories",
                "300",
                "--seed",
                "4",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert "collected 300 trajectories" in capsys.readouterr().out
    saved = Dataset.load(out, "blackjack")
    np.testing.assert_array_equal(saved.states, data.states)
    np.testing.assert_array_equal(saved.actions, data.actions)
    # the second domain: MultiDiscrete observations, slippery moves, a 100-step TimeLimit
    lake = collect(hidden_lake, 50, seed=1, expert=LAKE_EXPERT)
    np.testing.assert_array_equal(
        lake.actions, CheckedExpert(LAKE_EXPERT, hidden_lake).act_batch(lake.states)
    )
    assert np.all(np.bincount(lake.episode) <= 100)


def test_the_episode_cap_is_honoured_and_a_cut_episode_is_not_an_end(hidden_lake):
    data = collect(hidden_lake, 40, seed=2, expert=lambda s: "left", max_steps=5)
    lengths = np.bincount(data.episode)
    assert lengths.max() == 5
    last = np.r_[data.episode[1:] != data.episode[:-1], True]
    cut = last & (lengths[data.episode] == 5)
    assert not data.terminated[cut & ~data.terminated].any()
    assert np.count_nonzero(~data.terminated[last]) > 0  # some were cut, not ended


def test_exploration_draws_only_the_marked_steps(hidden_lake):
    data = collect(hidden_lake, 60, seed=3, expert=LAKE_EXPERT, epsilon=0.3)
    expert = CheckedExpert(LAKE_EXPERT, hidden_lake).act_batch(data.states)
    assert 0.2 < data.n_explored / len(data) < 0.4
    differs = data.actions != expert
    assert not differs[~data.explored].any() and differs[data.explored].any()
    again = collect(hidden_lake, 60, seed=3, expert=LAKE_EXPERT, epsilon=0.3)
    np.testing.assert_array_equal(again.actions, data.actions)


def test_without_a_table_the_expert_is_needed_and_uniform_starts_are_refused(capsys, tmp_path):
    with pytest.raises(ConfigError, match="has no transition table P.*pass your own: --expert"):
        collect("blackjack", 3)
    with pytest.raises(
        ConfigError, match="start 'uniform' needs the environment's transition table P"
    ):
        collect("blackjack", 3, expert=BLACKJACK_EXPERT, start="uniform")
    for args in (
        ["collect", "blackjack", "--trajectories", "3", "-o", str(tmp_path / "d.npz")],
        ["experiment", "blackjack", "--no-progress", "--out", str(tmp_path / "r")],
        [
            "experiment",
            "blackjack",
            "--expert",
            BLACKJACK_EXPERT,
            "--start",
            "uniform",
            "--out",
            str(tmp_path / "r"),
        ],
        ["experiment", "deployment", "blackjack", "--out", str(tmp_path / "r")],
    ):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and "P" in err, err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- the experiment


@pytest.fixture(scope="module")
def blackjack_rows():
    cfg = TabularConfig(
        model="blackjack",
        expert=BLACKJACK_EXPERT,
        trajectories=(10, 60),
        trials=3,
        episodes=200,
        agents=("expert", "imitation", "reco_hand"),
    )
    return run(cfg, progress=False)


def test_the_expert_agent_earns_what_the_same_policy_earns_on_the_raw_environment(blackjack_rows):
    rows = [r for r in blackjack_rows if r["agent"] == "expert"]
    n = sum(r["episodes"] for r in rows)
    mean = np.mean([r["mean_reward"] for r in rows])
    ref = _raw_returns("Blackjack-v1", lambda o: int(o[0] < 17), 10_000, seed=10**6)
    # both estimate the same expectation: within 3 standard errors of their difference
    se = np.sqrt(ref.var(ddof=1) / n + ref.var(ddof=1) / len(ref))
    assert abs(mean - ref.mean()) < 3 * se, (mean, ref.mean(), se)
    assert all(r["frac_episodes_with_request"] == 0.0 for r in rows)


def test_reco_requests_less_than_imitation_and_earns_what_it_earns(blackjack_rows):
    by = {}
    for r in blackjack_rows:
        by.setdefault((r["agent"], r["n_trajectories"]), []).append(r)
    for n in (10, 60):
        imit = np.mean([r["frac_episodes_with_request"] for r in by["imitation", n]])
        reco = np.mean([r["frac_episodes_with_request"] for r in by["reco_hand", n]])
        assert reco < imit
        # every recovery move is the expert's own (hit below 17): the same games, the same rewards
        for a, b in zip(by["reco_hand", n], by["expert", n]):
            assert a["mean_reward"] == b["mean_reward"]


def test_the_experiment_without_a_table_is_reproducible(blackjack_rows):
    cfg = TabularConfig(
        model="blackjack",
        expert=BLACKJACK_EXPERT,
        trajectories=(10,),
        trials=3,
        episodes=200,
        agents=("expert", "imitation", "reco_hand"),
    )
    again = run(cfg, progress=False)
    want = [r for r in blackjack_rows if r["n_trajectories"] == 10 and r["agent"] in cfg.agents]
    key = lambda r: (r["agent"], r["trial"])  # noqa: E731
    assert sorted(
        (key(r), r["mean_reward"], r["frac_episodes_with_request"]) for r in again
    ) == sorted((key(r), r["mean_reward"], r["frac_episodes_with_request"]) for r in want)


def test_a_second_domain_without_a_table_the_slippery_hidden_lake(hidden_lake):
    cfg = TabularConfig(
        model=hidden_lake,
        expert=LAKE_EXPERT,
        trajectories=(20,),
        trials=2,
        episodes=150,
        agents=("expert", "imitation", "reco_dynamic", "factored_batch_rl"),
    )
    rows = run(cfg, progress=False)
    expert = [r for r in rows if r["agent"] == "expert"]
    n = sum(r["episodes"] for r in expert)
    mean = np.mean([r["mean_reward"] for r in expert])
    policy = CheckedExpert(LAKE_EXPERT, hidden_lake)
    ref = _raw_returns(
        "FrozenLake-v1", lambda o: int(policy.act([o // 4, o % 4])), 3000, seed=10**6
    )
    se = np.sqrt(ref.var(ddof=1) / n + ref.var(ddof=1) / len(ref))
    assert abs(mean - ref.mean()) < 3 * se, (mean, ref.mean(), se)
    assert {r["agent"] for r in rows} == set(cfg.agents)
    assert all(r["max_steps"] == 100 for r in rows)  # the wrapper's registered TimeLimit


def test_a_users_expert_on_a_task_with_a_table_is_demonstrator_and_supervisor():
    """The hazard grid's table steps the episodes; the user's expert (here: the optimal policy, handed over) acts."""
    agents = ("expert", "imitation", "reco_cell", "reco_safe")
    base = dict(model="hazard_grid", trajectories=(3,), trials=2, episodes=30, agents=agents)
    default = run(TabularConfig(**base), progress=False)
    mine = run(TabularConfig(**base, expert=UE.HazardOptimal), progress=False)
    assert (
        TabularConfig(**base, expert=UE.HazardOptimal).expert == "tests.user_experts:HazardOptimal"
    )

    def strip(rows):
        return [
            (r["agent"], r["trial"], r["mean_reward"], r["frac_episodes_with_request"])
            for r in rows
        ]

    assert strip(mine) == strip(default)
    data = collect("hazard_grid", 20, seed=0, expert="tests.user_experts:HazardOptimal")
    np.testing.assert_array_equal(data.actions, UE.HazardOptimal().act_batch(data.states))
