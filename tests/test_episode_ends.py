"""Episode ends: the failure node, episode-end consistency, the safe verdict and Safe Dynamic RECO.

The hazard grid is gymnasium's own FrozenLake-v1 on a custom 8x8 map, not
slippery: its ``P`` table is the ground truth, and the agents are rolled out in
the real environment. An episode ends in a hole (reward 0) or at the goal
(reward 1); the model file, written here as a user would, declares the natural
DBN (``row' <- row``, ``col' <- col``, ``[dbn] terminal = ["row", "col"]``) and
no failure node, so every end counts as a possible failure.
"""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.toy_text.frozen_lake import MAPS

from factored_reco import (
    REQUEST,
    Dataset,
    FactoredModel,
    OptimalExpert,
    RecoAgent,
    bundled_models,
    collect,
    load_model,
)
from factored_reco.agents.persistence import load_agent, save_agent
from factored_reco.cli import main
from factored_reco.consistency import (
    ABSTRACTION_KEYS,
    ConsistencyWarning,
    check_abstractions,
    check_consistency,
    check_model,
    failing_ends,
    possible_failures,
)
from factored_reco.data.collection import CollectWarning
from factored_reco.envs.tabular import TabularDynamics

HOLES = MAPS["8x8"]

LAKE_TOML = """\
[model]
name = "holes"
description = "FrozenLake-v1 on an 8x8 map with ten holes, not slippery"

[variables]
row = { size = 8 }
col = { size = 8 }

[actions]
names = ["left", "down", "right", "up"]

[dbn]
terminal = ["row", "col"]              # a hole or the goal ends the episode

[dbn.default]
row = ["row"]
col = ["col"]

[abstractions]
row = ["row"]
col = ["col"]
"""


def quiet(fn, *args, **kwargs):
    """Call ``fn`` with the consistency warnings silenced (the report has the findings)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConsistencyWarning)
        return fn(*args, **kwargs)


HOLE_IDS = [r * 8 + c for r, line in enumerate(HOLES) for c, ch in enumerate(line) if ch == "H"]


@pytest.fixture(scope="module")
def lake(tmp_path_factory):
    env = gym.make("FrozenLake-v1", desc=HOLES, is_slippery=False)
    dyn = TabularDynamics.from_gymnasium(env)
    path = tmp_path_factory.mktemp("lake") / "holes.toml"
    path.write_text(LAKE_TOML)
    model = load_model(path)
    # the environment's own reset: every trajectory is the expert's one path from (0, 0)
    with pytest.warns(CollectWarning, match="all 3 trajectories are identical"):
        data = collect(model, 3, seed=0, dynamics=dyn)
    yield model, env, dyn, data
    env.close()


def _failure_flags(dyn, action: int) -> tuple[np.ndarray, np.ndarray]:
    """gymnasium's P: per state, whether ``action`` ends the episode with reward 0 (a hole)."""
    term = dyn.terminated[:, action, 0].astype(bool)
    return term & (dyn.rewards[:, action, 0] < 1.0), term


def test_dropping_a_failure_parent_is_not_episode_end_consistent(lake):
    model, _, dyn, data = lake
    states = np.array([[s // 8, s % 8] for s in range(64)])
    # ground truth: under the moves, falling into a hole depends on both coordinates
    for a in (0, 1, 2, 3):
        fails, _ = _failure_flags(dyn, a)
        for keep in (0, 1):
            by_kept = {}
            for s in range(64):
                by_kept.setdefault(states[s, keep], set()).add(bool(fails[s]))
            assert any(len(v) == 2 for v in by_kept.values()), (a, keep)
    report = quiet(check_consistency, model, data)
    for name, dropped in (("row", "col"), ("col", "row")):
        chk = report[name]
        assert chk.consistent  # transitions: the natural DBN is right
        assert not chk.terminal_consistent and not chk.safe
        assert chk.verdict == "unsafe ends"
        assert chk.terminal_violations
        for v in chk.terminal_violations:
            assert v.structural and v.parents_outside == (dropped,)
            assert v.action in chk.relevant_actions
        j = report.to_dict()["abstractions"][name]
        assert set(ABSTRACTION_KEYS) <= set(j)
        assert j["terminal_consistent"] is False and j["safe"] is False
        assert j["terminal_violations"][0] == {
            "action": chk.terminal_violations[0].action,
            "parents_outside": [dropped],
            "kind": "structural",
            "test": "declared",
        }
    assert report.safe == [] and report.unsafe == ["row", "col"]
    md = report.to_markdown()
    assert "**unsafe** (" in md and "not safe (unsafe ends)" in md
    assert "No requested abstraction is safe" in md
    assert "Consistent for transitions but not for failures: `row`, `col`" in md


def _roll_out(agent, env, expert, starts, max_steps=100, worst_goal=1.0):
    """Every start in the real environment; requests answered by the optimal expert."""
    failed, requests = [], 0
    for s0 in starts:
        env.reset(seed=0)
        env.unwrapped.s = int(s0)
        s = int(s0)
        for _ in range(max_steps):
            a = agent.act([s // 8, s % 8])
            if a == REQUEST:
                requests += 1
                a = int(expert.act_ids([s])[0])
            s, r, terminated, truncated, _ = env.step(a)
            if terminated:
                if r < worst_goal:
                    failed.append(int(s0))
                break
            if truncated:
                break
    return failed, requests


def test_safe_reco_never_fails_where_dynamic_reco_does(lake):
    """Why `safe` exists: from every non-terminal start of the real environment."""
    model, env, dyn, data = lake
    lowest_goal = float(data.rewards[data.terminated].min())
    assert lowest_goal == 1.0
    starts = [s for s in range(64) if HOLES[s // 8][s % 8] not in "HG"]
    expert = OptimalExpert(dyn)
    safe = quiet(RecoAgent, model, data, abstractions="safe", greedy=True)
    dynamic = RecoAgent(model, data, abstractions="declared", greedy=True)
    imitation = RecoAgent(model, data, abstractions=[["row", "col"]], greedy=True)
    safe_failed, safe_requests = _roll_out(safe, env, expert, starts, worst_goal=lowest_goal)
    dyn_failed, dyn_requests = _roll_out(dynamic, env, expert, starts, worst_goal=lowest_goal)
    _, imitation_requests = _roll_out(imitation, env, expert, starts, worst_goal=lowest_goal)
    assert safe_failed == []
    assert len(dyn_failed) >= 1
    assert safe_requests <= imitation_requests
    # no declared abstraction is safe: the full state, which recovers nothing, and it says so
    assert safe.fallback_ and safe.abstractions_ == [("row", "col")]
    assert {n: c.verdict for n, c in safe.checks_.items()} == {
        "row": "unsafe ends",
        "col": "unsafe ends",
    }
    outside = next(s for s in starts if not data.contains([[s // 8, s % 8]])[0])
    text = safe.explain([outside // 8, outside % 8])
    assert "no declared abstraction is safe (row: unsafe ends; col: unsafe ends)" in text
    assert "full state" in text


def test_a_wrong_failure_declaration_is_caught_in_the_data(lake):
    """Declared: a failure depends on the row only. Exploration that falls into holes shows
    that under `down` the column decides it too; {row} keeps the declared parent, so only the
    data can tell, and the DBN check names the key to fix."""
    _, _, dyn, _ = lake
    model = FactoredModel.from_dict(
        {
            "variables": {"row": {"size": 8}, "col": {"size": 8}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "dbn": {
                "default": {"row": ["row"], "col": ["col"]},
                "terminal": ["row", "col"],
                "failure": ["row"],
            },
            "abstractions": {"row": ["row"]},
        },
        source="holes_wrong_failure.toml",
    )
    live = np.array([s for s in range(64) if HOLES[s // 8][s % 8] not in "HG"])
    s = np.repeat(live, 4)
    a = np.tile(np.arange(4), len(live))
    s2 = dyn.next_states[s, a, 0]
    explore = Dataset(
        model,
        np.stack([s // 8, s % 8], 1),
        a,
        np.stack([s2 // 8, s2 % 8], 1),
        rewards=dyn.rewards[s, a, 0],
        terminated=dyn.terminated[s, a, 0],
    )
    flags = failing_ends(explore)
    np.testing.assert_array_equal(flags, np.isin(s2, HOLE_IDS))
    np.testing.assert_array_equal(possible_failures(model, explore), flags)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConsistencyWarning)
        report = check_consistency(model, explore)
    said = [str(w.message) for w in caught]
    assert any(
        "abstraction 'row' (row) is not safe: in the data, whether down from" in m
        and "is a failure changes with col (conflict)" in m
        for m in said
    )
    assert any("failure under down varies with col" in m for m in said)
    chk = report["row"]
    assert chk.consistent and not chk.terminal_consistent
    assert not any(v.structural for v in chk.terminal_violations)
    down = [v for v in chk.terminal_violations if v.action == "down"]
    assert down and all(v.test == "conflict" and v.parents_outside == ("col",) for v in down)
    v = down[0]
    assert v.failures >= 1 and v.transitions > v.failures and v.contexts >= 2
    ex = v.examples
    assert ex[0]["terminated"] and ex[0]["reward"] == 0.0 and not ex[1]["terminated"]
    got = {(d.action, d.node, d.parent, d.model_key) for d in report.dbn_violations}
    assert ("down", "failure", "col", "[dbn] failure") in got


def test_recovery_does_not_repeat_a_move_the_data_saw_fail():
    """The data shows `go` from pos 2 ending in a failure (colour 0). The recovery MDP of
    {pos} treats that move as absorbing with value 0 in every context, so recovery never
    takes it in colour 1 (regression: it used to plan through it, and a rule of its own,
    the "failing move", then called the abstraction unsafe). Nothing to compare (one
    context) and the failure parents (pos) are kept: {pos} is safe."""
    model = FactoredModel.from_dict(
        {
            "variables": {"pos": {"size": 4}, "colour": {"size": 2}},
            "actions": {"names": ["go", "stay"]},
            "dbn": {
                "default": {"pos": ["pos"], "colour": ["colour"]},
                "terminal": ["pos"],
                "failure": ["pos"],
            },
            "abstractions": {"pos": ["pos"]},
        }
    )
    data = Dataset(
        model,
        states=[[0, 0], [1, 0], [2, 0], [3, 1]],
        actions=[0, 0, 0, 1],
        next_states=[[1, 0], [2, 0], [3, 0], [3, 1]],
        rewards=[0.0, 0.0, -1.0, 1.0],
        terminated=[False, False, True, True],
    )
    checks = check_abstractions(model, data)
    chk = checks["pos"]
    assert chk.consistent and chk.safe and chk.terminal_violations == []
    assert chk.failing_transitions == 1
    assert chk.solution.policy([[2, 1]])[0] == REQUEST  # no recovery through the failing move
    assert chk.solution.policy([[1, 1]])[0] == REQUEST  # nor towards it
    # without rewards every end may be a failure, the goal's too
    bare = Dataset(model, data.states, data.actions, data.next_states, terminated=data.terminated)
    assert failing_ends(bare).tolist() == [False, False, True, True]


@pytest.fixture(scope="module")
def conservative_taxi(taxi_model):
    """Taxi declared the old way: the end on all four variables, no failure node."""
    d = taxi_model.to_dict()
    d["dbn"]["terminal"] = list(taxi_model.variable_names)
    del d["dbn"]["failure"], d["dbn"]["ends"]
    return FactoredModel.from_dict(d, source="taxi_terminal_only.toml")


def test_taxi_is_safe_with_its_honest_episode_end(taxi_model, taxi_data, conservative_taxi):
    names = ["y", "xy", "xyp", "x"]
    honest = quiet(check_consistency, taxi_model, taxi_data, names)
    assert [honest[n].consistent for n in names] == [True, True, True, False]
    assert honest.safe == ["y", "xy", "xyp"] and honest["x"].terminal_consistent
    data = Dataset(
        conservative_taxi,
        taxi_data.states,
        taxi_data.actions,
        taxi_data.next_states,
        taxi_data.rewards,
        taxi_data.terminated,
        taxi_data.episode,
    )
    old = quiet(check_consistency, conservative_taxi, data, names)
    # transitions: the same verdicts and findings whatever the episode end says
    for n in names:
        a, b = honest[n].to_dict(), old[n].to_dict()
        for key in (
            "relevant_actions",
            "structural_violations",
            "empirical_violations",
            "context_violations",
            "recoverable_states",
        ):
            assert a[key] == b[key], (n, key)
    # no failure node: every end may be a failure and depends on every variable
    assert old.safe == []
    for n in ("y", "xy", "xyp"):
        vs = old[n].terminal_violations
        assert vs and all(v.structural for v in vs)
        dropped = tuple(v for v in taxi_model.variable_names if v not in old[n].variables)
        assert {v.parents_outside for v in vs} == {dropped}
    # Safe Dynamic RECO equals Dynamic RECO on the honest model, falls back on the other
    from factored_reco.model.space import FactoredSpace

    states = FactoredSpace(taxi_model.sizes).all_states()
    safe = RecoAgent(taxi_model, taxi_data, abstractions="safe", greedy=True)
    dynamic = RecoAgent(taxi_model, taxi_data, greedy=True)
    np.testing.assert_array_equal(safe.act_batch(states), dynamic.act_batch(states))
    assert not safe.fallback_ and [s.mdp.name for s in safe.solutions_] == ["xyp", "xy", "y"]
    # a given list, safe ones only: {x} is not (the walls)
    some = RecoAgent(taxi_model, taxi_data, abstractions=["x", "y"], only_safe=True)
    assert some.abstractions_ == [("y",)] and set(some.checks_) == {"x", "y"}
    assert repr(some) == "RecoAgent(model='taxi', abstractions='safe: x, y', gamma=0.95)"
    fallback = RecoAgent(conservative_taxi, data, abstractions="safe", greedy=True)
    assert fallback.fallback_ and fallback.abstractions_ == [conservative_taxi.variable_names]
    acts = fallback.act_batch(states)
    np.testing.assert_array_equal(acts == REQUEST, ~data.contains(states))


def test_safe_agent_saves_and_loads(lake, tmp_path):
    model, _, _, data = lake
    agent = quiet(RecoAgent, model, data, abstractions="safe", seed=0)
    path = save_agent(agent, tmp_path / "safe.npz")
    again = load_agent(path, model)
    assert [s.mdp.variables for s in again.solutions_] == [("row", "col")]
    states = np.array([[r, c] for r in range(8) for c in range(8)])
    np.testing.assert_array_equal(
        again.act_batch(states) == REQUEST, agent.act_batch(states) == REQUEST
    )
    assert repr(agent) == "RecoAgent(model='holes', abstractions='safe', gamma=0.95)"


def test_report_json_round_trips_the_new_keys(lake):
    model, _, _, data = lake
    report = quiet(check_consistency, model, data)
    j = json.loads(report.to_json())
    assert j["safe_abstractions"] == [] and j["coverage"][
        "safe_request_share_uniform"
    ] == pytest.approx(report.imitation_request_share)
    assert j["dbn"]["down"]["ends"] == {
        "reward": ["row", "col"],
        "terminal": ["row", "col"],
        "failure": ["row", "col"],
    }
    for entry in j["abstractions"].values():
        assert {"terminal_consistent", "terminal_violations", "safe", "verdict"} <= set(entry)


# ------------------------------------------------------- check MODEL without data


@pytest.mark.parametrize("name", bundled_models())
@pytest.mark.parametrize("fmt", ["md", "json"])
def test_model_only_check_of_every_bundled_model(name, fmt, capsys):
    assert main(["check", name, "--format", fmt]) == 0
    out = capsys.readouterr().out
    model = load_model(name)
    if fmt == "json":
        j = json.loads(out)
        assert j["valid"] is True and j["data_source"] is None
        assert list(j["dbn"]) == list(model.actions)
        for a in model.actions:
            row = j["dbn"][a]
            assert row["variables"] == {
                v: list(model.dbn.parents(v, a)) for v in model.variable_names
            }
            assert row["ends"]["failure"] == list(model.dbn.failure_parents(a))
        assert set(j["abstractions"]) == set(model.abstractions)
        # an action that always ends the episode is never recovery-relevant
        moving = [a for a in model.actions if not model.dbn.ends_always(a)]
        for entry in j["abstractions"].values():
            vs = entry["variables"]
            want = [
                {"action": a, "variable": v, "parent": p}
                for a, v, p in model.dbn.violations(vs, moving)
            ]
            assert entry["structural_violations"] == want
            assert entry["terminal_violations"] == [
                {"action": a, "parents_outside": list(o), "kind": "structural", "test": "declared"}
                for a, o in model.dbn.end_violations(vs, moving)
            ]
        # suggestions: every proper variable set closed under the parents of those actions
        closed = {
            tuple(s) for s in model.dbn.closed_abstractions(moving) if len(s) < model.n_variables
        }
        assert {tuple(s) for s in j["suggested_abstractions"]} == closed
    else:
        assert out.startswith(f"# Model check: {model.name}\n")
        assert "## Declared DBN" in out and "## Abstractions" in out
        assert f"| `{model.actions[0]}` |" in out


def test_model_only_check_of_taxi_says_what_data_can_change(capsys, tmp_path):
    assert main(["check", "taxi", "--abstraction", "x", "--abstraction", "y,x"]) == 0
    out = capsys.readouterr().out
    assert (
        "| `x` | x | 5 | east, west | - | south, north, pickup, dropoff | violated (transitions) |"
        in out
    )
    assert "| `xy` | y, x | 25 | - | - |" in out and "**structurally safe**" in out
    assert "`check --data` decides" in out
    # --strict: a transition violation under some action; --plot needs the data
    assert main(["check", "taxi", "--abstraction", "x", "--strict"]) == 1
    assert main(["check", "taxi", "--strict"]) == 0
    capsys.readouterr()
    assert main(["check", "taxi", "--plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--plot draws the data's coverage; give --data DATA too" in err
    report = check_model("taxi_rainy")
    # rainy: y' under east and west has parent x (slips north and south are blocked by walls)
    assert not report["y"].structurally_consistent and report["y"].safe_actions == [
        "south",
        "north",
        "pickup",
        "dropoff",
    ]
