"""Tests of factored_reco.consistency: relevant actions, structural and empirical checks, report, CLI."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, OptimalExpert, RecoveryMDP, collect, load_model
from factored_reco.consistency import (
    ABSTRACTION_KEYS,
    REPORT_KEYS,
    ConsistencyWarning,
    check_consistency,
)
from factored_reco.consistency._statistics import _holm
from factored_reco.envs import dynamics_for
from factored_reco.envs.tabular import TabularDynamics
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.exceptions import AbstractionError, ConfigError, DatasetError, ModelFileError
from factored_reco.model.space import FactoredSpace

ROOT = Path(__file__).resolve().parent.parent
NO_WALL_MODEL = ROOT / "tests" / "data" / "consistency" / "taxi_no_wall_parent.toml"
PY = (
    str(ROOT / ".venv" / "bin" / "python")
    if (ROOT / ".venv" / "bin" / "python").exists()
    else sys.executable
)


class EpsilonExpert:
    """The optimal expert, with a uniformly random action with probability ``eps`` (it hits walls)."""

    def __init__(self, dynamics: TabularDynamics, eps: float, seed: int):
        self.expert = OptimalExpert(dynamics)
        self.eps = eps
        self.n_actions = dynamics.n_actions
        self.rng = np.random.default_rng(seed)

    def act_ids(self, ids):
        a = self.expert.act_ids(ids).copy()
        explore = self.rng.random(len(a)) < self.eps
        a[explore] = self.rng.integers(0, self.n_actions, int(explore.sum()))
        return a


def planted_dynamics(
    dyn: TabularDynamics, model, column: int, value: int, action: int, p_fail: float = 0.5
):
    """``dyn`` where ``action`` fails (the state stays) with probability ``p_fail`` when ``column == value``.

    A move's outcome then depends on a variable that the DBN does not name.
    """
    states = FactoredSpace(model.sizes).all_states()
    S, A, _ = dyn.probs.shape

    def pad(x):
        return np.concatenate([x, x[:, :, :1]], axis=2)

    probs = np.concatenate([dyn.probs, np.zeros((S, A, 1))], axis=2)
    nxt, rew, term = pad(dyn.next_states), pad(dyn.rewards), pad(dyn.terminated)
    sel = np.flatnonzero(states[:, column] == value)
    sel = sel[nxt[sel, action, 0] != sel]  # where the intended move happens
    probs[sel, action, 3] = probs[sel, action, 0] * p_fail
    probs[sel, action, 0] *= 1 - p_fail
    nxt[sel, action, 3] = sel
    return TabularDynamics(probs, nxt, rew, term, dyn.initial)


def quiet_check(*args, **kwargs):
    kwargs.setdefault("warn", False)
    return check_consistency(*args, **kwargs)


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def taxi():
    return load_model("taxi")


@pytest.fixture(scope="module")
def taxi_data():
    return collect("taxi", 50, seed=0)


@pytest.fixture(scope="module")
def taxi_report(taxi, taxi_data):
    return quiet_check(taxi, taxi_data, ["y", "xy", "xyp", "x"])


@pytest.fixture(scope="module")
def explore_data():
    """gymnasium Taxi-v4 driven by an expert that takes a random action 30% of the time."""
    return collect("taxi", 60, seed=3, expert=EpsilonExpert(dynamics_for("taxi"), 0.3, seed=3))


@pytest.fixture(scope="module")
def rainy():
    return load_model("taxi_rainy")


@pytest.fixture(scope="module")
def rainy_data(rainy):
    return collect(rainy, 100, seed=0)


@pytest.fixture(scope="module")
def planted_data(rainy):
    """Rainy taxi where south fails half the time while the passenger is in the taxi."""
    dyn = dynamics_for(rainy)
    bad = planted_dynamics(
        dyn, rainy, rainy.variable_index("passenger"), 4, rainy.action_index("south")
    )
    return collect(rainy, 100, seed=0, expert=OptimalExpert(dyn), dynamics=bad)


# ------------------------------------------------- structural (Definition 5)


@pytest.mark.parametrize("name", ["y", "xy", "xyp"])
def test_taxi_declared_abstractions_are_structurally_consistent(taxi_report, name):
    assert taxi_report[name].structurally_consistent
    assert taxi_report[name].structural_violations == []


def test_taxi_x_alone_is_structurally_inconsistent_because_of_the_walls(taxi_report):
    chk = taxi_report["x"]
    assert not chk.structurally_consistent and not chk.consistent
    got = {(v.action, v.variable, v.parent) for v in chk.structural_violations}
    assert got == {("east", "x", "y"), ("west", "x", "y")}
    assert chk.relevant_actions == ["east", "west"]
    assert taxi_report.inconsistent == ["x"]


# ------------------------------------------------- relevant actions (Definition 4)


def test_relevant_actions_of_xy_are_the_four_moves(taxi_report):
    assert taxi_report["xy"].relevant_actions == ["south", "north", "east", "west"]
    assert taxi_report["y"].relevant_actions == ["south", "north"]
    assert taxi_report["xyp"].relevant_actions == list(load_model("taxi").actions)


def _brute_relevant(model, data, variables) -> list[str]:
    cols = [model.variable_index(v) for v in variables]
    out = set()
    for s, a, s2 in zip(data.states.tolist(), data.actions.tolist(), data.next_states.tolist()):
        if any(s[c] != s2[c] for c in cols):
            out.add(int(a))
    return [model.actions[a] for a in sorted(out)]


@pytest.mark.parametrize(
    "variables",
    [
        v
        for r in range(1, 5)
        for v in itertools.combinations(("y", "x", "passenger", "destination"), r)
    ],
    ids=lambda v: "+".join(v),
)
def test_relevant_actions_match_brute_force(taxi, explore_data, variables):
    report = quiet_check(taxi, explore_data, [list(variables)])
    assert next(iter(report)).relevant_actions == _brute_relevant(taxi, explore_data, variables)


# ------------------------------------------------- coverage and recoverable counts


def test_recoverable_counts_come_from_the_recovery_mdp(taxi, taxi_data, taxi_report):
    assert taxi_report.data.n_visited == taxi_data.n_visited == len(np.unique(taxi_data.state_ids))
    for chk in taxi_report:
        sol = RecoveryMDP.build(taxi, taxi_data, list(chk.variables)).solve(0.95)
        assert (chk.recoverable_states, chk.unrecoverable_states) == (
            sol.n_recoverable,
            sol.n_unrecoverable,
        )
        assert (
            chk.recoverable_states + chk.unrecoverable_states + taxi_data.n_visited == taxi.n_states
        )
        assert chk.request_share == pytest.approx(chk.unrecoverable_states / taxi.n_states)
        ab = taxi_data.abstract(list(chk.variables))
        assert chk.abstract_states_seen == len(set(ab.states.tolist()))
        assert chk.abstract_transitions == len(
            set(zip(ab.states.tolist(), ab.actions.tolist(), ab.next_states.tolist()))
        )
    assert taxi_report.imitation_request_share == pytest.approx(
        1 - taxi_data.n_visited / taxi.n_states
    )
    # Dynamic RECO over the consistent ones: states recovered by none of y, xy, xyp
    covered = set(taxi_data.visited_ids.tolist())
    for name in ("y", "xy", "xyp"):
        covered |= set(
            np.flatnonzero(taxi_report[name].solution.by_ground_id("distance") > 0).tolist()
        )
    assert taxi_report.dynamic_request_share == pytest.approx(1 - len(covered) / taxi.n_states)


def _reach_data_in_real_taxi(data, sol) -> tuple[int, int]:
    """Follow pi_O in gymnasium's Taxi from every state of S_P; how many reach S_D?"""
    dyn = taxi_dynamics()
    dist = sol.by_ground_id("distance")
    start = np.flatnonzero(dist > 0)
    cur = start.copy()
    for _ in range(int(dist.max())):
        a = sol.policy(data.space.decode(cur))
        done = data.contains_ids(cur)
        cur = np.where(done, cur, dyn.next_states[cur, np.maximum(a, 0), 0])
    return int(data.contains_ids(cur).sum()), len(start)


def test_consistent_abstractions_recover_in_the_real_environment(taxi_data, taxi_report):
    """SPEC: with model-consistency, every state of S_P reaches S_D in the real environment under pi_O."""
    for name in ("y", "xy", "xyp"):
        reached, total = _reach_data_in_real_taxi(taxi_data, taxi_report[name].solution)
        assert total > 0 and reached == total, name
    reached, total = _reach_data_in_real_taxi(taxi_data, taxi_report["x"].solution)
    assert reached < total  # {x} steers into walls


# ------------------------------------------------- empirical, deterministic


def _brute_conflicts(model, data, variables, relevant) -> set[tuple[str, str]]:
    cols = [model.variable_index(v) for v in variables]
    seen: dict[tuple, set] = {}
    for s, a, s2 in zip(data.states.tolist(), data.actions.tolist(), data.next_states.tolist()):
        if model.actions[a] in relevant:
            seen.setdefault((tuple(s[c] for c in cols), a), set()).add(tuple(s2[c] for c in cols))
    out = set()
    for (sb, a), outs in seen.items():
        if len(outs) > 1:
            out.add(
                (
                    ", ".join(
                        f"{v}={model.variables[c].values[x]}"
                        for v, c, x in zip(variables, cols, sb)
                    ),
                    model.actions[a],
                )
            )
    return out


def test_x_is_contradicted_by_data_that_hits_walls(taxi, explore_data):
    report = quiet_check(taxi, explore_data, ["x", "xy"])
    chk = report["x"]
    got = {(v.abstract_state, v.action) for v in chk.empirical_violations}
    assert got and got == _brute_conflicts(taxi, explore_data, ("x",), chk.relevant_actions)
    v = chk.empirical_violations[0]
    assert v.test == "conflict" and len(v.outcomes) >= 2 and len(v.examples) == 2
    e1, e2 = v.examples
    # the two examples are real rows, with different outcomes, decoded by the model
    for e in v.examples:
        row = e["row"]
        assert e["state"] == taxi.format_state(explore_data.states[row])
        assert e["next_state"] == taxi.format_state(explore_data.next_states[row])
        assert e["action"] == v.action
    x = taxi.variable_index("x")
    assert explore_data.next_states[e1["row"], x] != explore_data.next_states[e2["row"], x]
    assert report["xy"].empirically_consistent


def _random_domain(seed: int):
    """A random small deterministic factored domain: variable 'b' depends on 'a' under action 'go'."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(2, 4, size=3)
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": int(k)} for n, k in zip("abc", sizes)},
            "actions": {"names": ["go", "wait"]},
            "dbn": {"default": {"a": ["a"], "b": ["a", "b"], "c": ["c"]}},
            "abstractions": {"b_only": ["b"], "ab": ["a", "b"]},
        }
    )
    table = rng.integers(0, sizes[1], size=(sizes[0], sizes[1]))  # b' = table[a, b] under go
    T = 60
    s = np.stack([rng.integers(0, k, T) for k in sizes], 1)
    act = rng.integers(0, 2, T)
    s2 = s.copy()
    go = act == 0
    s2[go, 1] = table[s[go, 0], s[go, 1]]
    return model, Dataset(model, s, act, s2)


@pytest.mark.parametrize("seed", range(5))
def test_random_domain_conflicts_match_brute_force(seed):
    model, data = _random_domain(seed)
    report = quiet_check(model, data)
    for chk in report:
        got = {(v.abstract_state, v.action) for v in chk.empirical_violations}
        assert got == _brute_conflicts(model, data, chk.variables, chk.relevant_actions)
    assert report["ab"].consistent
    assert {(v.action, v.variable, v.parent) for v in report["b_only"].structural_violations} <= {
        ("go", "b", "a")
    }
    assert report.dbn_violations == []  # the declared DBN is the truth


def test_random_domain_wrong_dbn_is_caught():
    """Declaring b' to depend on b only, while it follows a, is a DBN contradiction."""
    model, data = _random_domain(1)
    wrong = FactoredModel.from_dict(
        {**model.to_dict(), "dbn": {"default": {"a": ["a"], "b": ["b"], "c": ["c"]}}}
    )
    data = Dataset(wrong, data.states, data.actions, data.next_states)
    report = quiet_check(wrong, data)
    assert {(v.action, v.variable, v.parent) for v in report.dbn_violations} == {("go", "b", "a")}


# ------------------------------------------------- the DBN against the data


def test_model_omitting_a_real_parent_is_caught_on_gymnasium_taxi(explore_data):
    bad = load_model(NO_WALL_MODEL)
    data = Dataset(
        bad,
        explore_data.states,
        explore_data.actions,
        explore_data.next_states,
        explore_data.rewards,
        explore_data.terminated,
        explore_data.episode,
    )
    with pytest.warns(ConsistencyWarning) as caught:
        report = check_consistency(bad, data)
    assert any("contradicts the declared DBN: x' under" in str(w.message) for w in caught)
    got = {(v.action, v.variable, v.parent) for v in report.dbn_violations}
    assert got and got <= {("east", "x", "y"), ("west", "x", "y")}
    v = report.dbn_violations[0]
    assert v.declared_parents == ("x",) and v.test == "conflict"
    assert any("given x=" in line for line in v.evidence)
    assert sum(line.strip().startswith("row ") for line in v.evidence) >= 2
    # the wrong DBN makes {x} look structurally fine; the data still contradicts it
    assert report["x"].structurally_consistent and not report["x"].empirically_consistent


def test_correct_taxi_model_gives_no_false_dbn_violation(taxi, explore_data, taxi_data):
    for data in (explore_data, taxi_data):
        assert quiet_check(taxi, data, ["xy"]).dbn_violations == []


# ------------------------------------------------- stochastic (taxi is_rainy)


def test_rainy_homogeneity_test_gives_no_false_violation(rainy, rainy_data):
    report = quiet_check(rainy, rainy_data, seed=0)
    assert report.stochastic_actions == ["south", "north", "east", "west"]
    for name in ("xy", "xyp"):
        chk = report[name]
        assert chk.consistent, chk.empirical_violations
        assert chk.tests > 0 and chk.stochastic_actions
    assert not report["y"].structurally_consistent  # slips: y' under east depends on the walls
    assert report.dbn_violations == []
    assert report.dbn_tests > 0


def test_rainy_planted_dependence_is_found(rainy, planted_data):
    report = quiet_check(rainy, planted_data, seed=0)
    chk = report["xy"]
    assert not chk.empirically_consistent
    v = chk.empirical_violations[0]
    assert v.action == "south" and v.varies_with == "passenger"
    assert v.test in ("monte-carlo", "chi2") and v.adjusted_p_value <= report.settings["alpha"]
    assert (
        v.abstract_state.startswith("y=") and len(v.context_outcomes) == 2 and len(v.examples) == 2
    )
    assert report["xyp"].empirically_consistent  # passenger is inside {y, x, passenger}
    assert ("south", "y", "passenger") in {
        (d.action, d.variable, d.parent) for d in report.dbn_violations
    }


def test_same_seed_gives_the_same_report(rainy, planted_data):
    a = quiet_check(rainy, planted_data, ["xy"], seed=7).to_dict()
    b = quiet_check(rainy, planted_data, ["xy"], seed=7).to_dict()
    assert a == b


@pytest.mark.slow
@pytest.mark.parametrize("n_trajectories", [50, 150])
def test_rainy_false_violations_are_rare_over_seeds(rainy, n_trajectories):
    runs_with_findings = 0
    for seed in range(10):
        report = quiet_check(
            rainy, collect(rainy, n_trajectories, seed=100 + seed), ["xy", "xyp"], seed=seed
        )
        runs_with_findings += bool(report.inconsistent or report.dbn_violations)
    assert runs_with_findings <= 1


@pytest.mark.slow
def test_rainy_planted_dependence_is_found_over_seeds(rainy):
    dyn = dynamics_for(rainy)
    bad = planted_dynamics(
        dyn, rainy, rainy.variable_index("passenger"), 4, rainy.action_index("south")
    )
    expert = OptimalExpert(dyn)
    found = 0
    for seed in range(6):
        report = quiet_check(
            rainy, collect(rainy, 150, seed, expert=expert, dynamics=bad), ["xy"], seed=seed
        )
        found += not report["xy"].empirically_consistent
    assert found >= 5


def test_holm_matches_a_direct_computation():
    rng = np.random.default_rng(0)
    p = rng.random(7) ** 3
    order = np.argsort(p)
    ref = np.empty(7)
    running = 0.0
    for i, j in enumerate(order):
        running = max(running, min(1.0, (7 - i) * p[j]))
        ref[j] = running
    np.testing.assert_allclose(_holm(p), ref)


# ------------------------------------------------- suggestions


def _brute_closed_sets(model, data):
    """Variable sets whose relevant actions keep every abstracted variable's parents inside."""
    out = set()
    names = model.variable_names
    for r in range(1, len(names) + 1):
        for vs in itertools.combinations(names, r):
            rel = _brute_relevant(model, data, vs)
            if not model.dbn.violations(vs, rel):
                out.add(vs)
    return out


def test_suggestions_are_the_closed_sets_ranked(taxi, taxi_data, taxi_report):
    suggested = [s.variables for s in taxi_report.suggestions]
    assert set(suggested) | set(taxi_report.not_suggested) == _brute_closed_sets(taxi, taxi_data)
    assert ("x",) not in suggested
    for vs in [("y",), ("y", "x"), ("y", "x", "passenger")]:
        assert vs in suggested
    assert all(s.recoverable_states > 0 for s in taxi_report.suggestions)
    keys = [(not s.empirically_consistent, -s.abstract_states) for s in taxi_report.suggestions]
    assert keys == sorted(keys)
    assert taxi_report.to_dict()["suggested_abstractions"] == [list(v) for v in suggested]


def test_suggest_adds_full_checks(taxi, taxi_data):
    report = quiet_check(taxi, taxi_data, ["xy"], suggest=True)
    assert report["xy"].declared
    extra = [c for c in report if not c.declared]
    assert {c.variables for c in extra} == {s.variables for s in report.suggestions} - {("y", "x")}
    assert all(c.structurally_consistent for c in extra)


# ------------------------------------------------- outputs


def test_json_has_the_documented_keys(taxi_report):
    d = json.loads(json.dumps(taxi_report.to_dict()))
    assert set(REPORT_KEYS) <= set(d)
    assert d["model"] == "taxi" and d["transitions"] == 658 and d["states_in_data"] == 194
    assert list(d["abstractions"]) == ["y", "xy", "xyp", "x"]
    for entry in d["abstractions"].values():
        assert set(ABSTRACTION_KEYS) <= set(entry)
        assert isinstance(entry["recoverable_states"], int) and isinstance(
            entry["structurally_consistent"], bool
        )
    assert d["abstractions"]["x"]["structural_violations"][0] == {
        "action": "east",
        "variable": "x",
        "parent": "y",
    }
    assert d["abstractions"]["xy"]["relevant_actions"] == ["south", "north", "east", "west"]
    assert isinstance(d["dbn_violations"], list)


def test_json_dbn_violation_entries(explore_data):
    bad = load_model(NO_WALL_MODEL)
    data = Dataset(bad, explore_data.states, explore_data.actions, explore_data.next_states)
    d = quiet_check(bad, data).to_dict()
    assert d["dbn_violations"]
    for v in d["dbn_violations"]:
        assert {"action", "variable", "parent", "evidence"} <= set(v)
        assert all(isinstance(line, str) for line in v["evidence"])


def test_markdown_has_the_summary_table_first(taxi_report):
    md = taxi_report.to_markdown()
    assert md.index("## Summary") < md.index("## Evidence")
    lines = md.splitlines()
    head = lines.index(next(ln for ln in lines if ln.startswith("| abstraction | variables |")))
    assert (
        "structural" in lines[head]
        and "recoverable" in lines[head]
        and lines[head + 1].startswith("|---")
    )
    rows = lines[head + 2 : head + 6]
    assert [r.split("|")[1].strip() for r in rows] == ["`y`", "`xy`", "`xyp`", "`x`"]
    assert "**violated** (2)" in rows[3]
    assert "`x'` under `east` has parent `y`" in md


def test_markdown_decodes_ground_states(taxi, explore_data):
    md = quiet_check(taxi, explore_data, ["x"]).to_markdown()
    assert "passenger=" in md and "destination=" in md and "--east-->" in md


# ------------------------------------------------- errors and warnings


def test_inconsistent_abstraction_warns(taxi, taxi_data):
    with pytest.warns(ConsistencyWarning, match="abstraction 'x'.*x' under east has parent y"):
        check_consistency(taxi, taxi_data, ["x"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_consistency(taxi, taxi_data, ["xy"])


def test_bad_inputs_raise(taxi, taxi_data, rainy):
    with pytest.raises(DatasetError, match="belongs to model 'taxi'"):
        check_consistency(rainy, taxi_data)
    with pytest.raises(DatasetError, match="no transitions"):
        check_consistency(taxi, taxi_data.select(np.zeros(len(taxi_data), dtype=bool)))
    with pytest.raises(AbstractionError, match="unknown abstraction 'nope'"):
        check_consistency(taxi, taxi_data, ["nope"])
    with pytest.raises(ConfigError, match=r"alpha must be a number in \[1e-12, 0\.5\]"):
        check_consistency(taxi, taxi_data, alpha=1.5)
    with pytest.raises(ConfigError, match=r"min_count must be an integer in 1\.\.1000000000"):
        check_consistency(taxi, taxi_data, min_count=0)
    with pytest.raises(DatasetError, match="no such data set file"):
        check_consistency(taxi, "no/such/file.npz")
    cont = FactoredModel.from_dict(
        {
            "variables": {"p": {"low": 0.0, "high": 1.0}},
            "actions": {"names": ["a"]},
            "dbn": {"default": {"p": ["p"]}},
        }
    )
    with pytest.raises(ModelFileError, match="needs a tabular model"):
        check_consistency(cont, Dataset(cont, [[0.5]], [0], [[0.6]]))


# ------------------------------------------------- CLI


def _cli(*args, cwd=ROOT):
    return subprocess.run(
        [PY, "-m", "factored_reco", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


@pytest.fixture(scope="module")
def taxi_npz(tmp_path_factory, taxi_data):
    path = tmp_path_factory.mktemp("data") / "taxi50.npz"
    taxi_data.save(path)
    return path


def test_cli_markdown_and_strict(taxi_npz):
    r = _cli("check", "models/taxi.toml", "--data", taxi_npz)
    assert r.returncode == 0, r.stderr
    assert "## Summary" in r.stdout and "| `xy` | y, x | 25 |" in r.stdout
    r = _cli(
        "check",
        "models/taxi.toml",
        "--data",
        taxi_npz,
        "--abstraction",
        "x",
        "--abstraction",
        "xy",
        "--strict",
    )
    assert r.returncode == 1
    assert "warning: abstraction 'x'" in r.stderr and "Traceback" not in r.stderr
    r = _cli("check", "models/taxi.toml", "--data", taxi_npz, "--abstraction", "y,x", "--strict")
    assert r.returncode == 0, r.stderr
    assert "| `xy` |" in r.stdout  # the list y,x is the declared xy


def test_cli_json_to_file(taxi_npz, tmp_path):
    out = tmp_path / "report.json"
    r = _cli(
        "check", "models/taxi.toml", "--data", taxi_npz, "--format", "json", "-o", out, "--suggest"
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert set(REPORT_KEYS) <= set(d)
    assert {"y", "xy", "xyp", "y+x+destination"} <= set(d["abstractions"])
    assert d["abstractions"]["y+x+destination"]["declared"] is False


def test_cli_catches_the_wrong_model_file(explore_data, tmp_path):
    bad = load_model(NO_WALL_MODEL)
    path = tmp_path / "explore.npz"
    Dataset(bad, explore_data.states, explore_data.actions, explore_data.next_states).save(path)
    r = _cli("check", NO_WALL_MODEL, "--data", path, "--format", "json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert {(v["action"], v["variable"], v["parent"]) for v in d["dbn_violations"]} <= {
        ("east", "x", "y"),
        ("west", "x", "y"),
    }
    assert d["dbn_violations"] and "contradicts the declared DBN" in r.stderr


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--abstraction", "nope"], "unknown abstraction 'nope'"),
        (["--context", "passenger=R"], "give --plot DIR too"),
        (["--plot", "PLOTDIR", "--context", "passenger=Q"], "unknown value 'Q'"),
        (["--plot", "PLOTDIR", "--context", "y=1"], "'y' is a grid axis"),
    ],
    ids=["abstraction", "context-without-plot", "context-value", "context-grid-axis"],
)
def test_cli_bad_input_exits_2_with_one_line(taxi_npz, tmp_path, extra, message):
    extra = [str(tmp_path / "plots") if e == "PLOTDIR" else e for e in extra]
    r = _cli("check", "models/taxi.toml", "--data", taxi_npz, *extra)
    assert r.returncode == 2
    assert (
        message in r.stderr
        and len(r.stderr.strip().splitlines()) == 1
        and "Traceback" not in r.stderr
    )
    assert not (tmp_path / "plots").exists()


def test_cli_missing_data_and_no_grid(taxi_npz, tmp_path):
    r = _cli("check", "models/taxi.toml", "--data", tmp_path / "missing.npz")
    assert r.returncode == 2 and "no such data set file" in r.stderr
    text = (ROOT / "models" / "taxi.toml").read_text().replace('grid = ["y", "x"]\n', "")
    nogrid = tmp_path / "taxi_nogrid.toml"
    nogrid.write_text(text)
    r = _cli("check", nogrid, "--data", taxi_npz, "--plot", tmp_path / "plots")
    assert r.returncode == 2 and "plots need [model] grid" in r.stderr


def test_cli_plot_writes_the_figures(taxi_npz, tmp_path):
    r = _cli(
        "check",
        "models/taxi.toml",
        "--data",
        taxi_npz,
        "--plot",
        tmp_path / "figs",
        "--context",
        "passenger=R,destination=G",
        "-o",
        tmp_path / "r.md",
    )
    assert r.returncode == 0, r.stderr
    for name in ("consistency_coverage.png", "consistency_relevant_actions.png"):
        data = (tmp_path / "figs" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 300_000


# ------------------------------------------------- context changes (Definition 1 keeps the context)


def _two_variable_model(v1_parents_under_a1=("v1",)):
    """a1 sets v0 := 1 (no parents) and toggles v1; a0 changes nothing."""
    return FactoredModel.from_dict(
        {
            "model": {"name": "toggle"},
            "variables": {"v0": {"size": 2}, "v1": {"size": 2}},
            "actions": {"names": ["a0", "a1"]},
            "dbn": {
                "default": {"v0": ["v0"], "v1": ["v1"]},
                "action": {"a1": {"v0": [], "v1": list(v1_parents_under_a1)}},
            },
            "abstractions": {"v0_only": ["v0"]},
        }
    )


def _toggle_step(state, action):
    """The true dynamics of the two-variable domain."""
    v0, v1 = state
    return (1, 1 - v1) if action == 1 else (v0, v1)


def _toggle_data(model):
    # (0,1) -a1-> (1,0), then a0 at (1,0) ends the episode: S_D = {(0,1), (1,0)}
    return Dataset(
        model, [[0, 1], [1, 0]], [1, 0], [[1, 0], [1, 0]], terminated=[False, True], source="toggle"
    )


def test_context_change_voids_an_abstraction_the_dbn_calls_closed():
    """Regression: {v0} is closed under the DBN for a1, yet a1 toggles the dropped v1, so the
    recovery MDP's (0,0) -> (1,0) is (1,1) in truth and S_P need not reach S_D."""
    model = _two_variable_model()
    data = _toggle_data(model)
    with pytest.warns(ConsistencyWarning, match=r"v1 under a1 in 1 of 1 transition"):
        report = check_consistency(model, data)
    chk = report["v0_only"]
    assert chk.relevant_actions == ["a1"]
    assert chk.structurally_consistent and chk.empirical_violations == []
    assert chk.structural_context_warnings == []  # v1' <- v1 only: the DBN cannot see it
    assert report.dbn_violations == []
    (v,) = chk.context_violations
    assert (v.action, v.variable, v.transitions, v.action_transitions, v.share) == (
        "a1",
        "v1",
        1,
        1,
        1.0,
    )
    assert v.examples == [
        {"row": 0, "state": "v0=0, v1=1", "action": "a1", "next_state": "v0=1, v1=0"}
    ]
    assert not chk.empirically_consistent and not chk.consistent
    assert report.inconsistent == ["v0_only"] and report.dynamic_request_share is None
    # what the finding protects against: the recovery MDP calls (0,0) recoverable via a1 ...
    sol = chk.solution
    assert sol.recoverable([[0, 0]])[0] and sol.policy([[0, 0]])[0] == 1
    # ... but in truth a1 leads to (1,1), outside S_D, from which the recovery MDP has no way back
    nxt = _toggle_step((0, 0), 1)
    assert nxt == (1, 1) and not data.contains([nxt])[0] and not sol.recoverable([nxt])[0]
    # JSON: a new key per abstraction, every old one kept
    d = json.loads(json.dumps(report.to_dict()))["abstractions"]["v0_only"]
    assert set(ABSTRACTION_KEYS) <= set(d)
    assert d["empirically_consistent"] is False and d["empirical_violations"] == []
    assert d["context_violations"] == [
        {
            "action": "a1",
            "variable": "v1",
            "transitions": 1,
            "action_transitions": 1,
            "share": 1.0,
            "examples": v.examples,
        }
    ]
    assert d["structural_context_warnings"] == []
    md = report.to_markdown()
    assert "**context changes** (1)" in md
    assert "`v1` changes under `a1` in 1 of 1 transition (100.0%)" in md
    assert "`row 0: v0=0, v1=1 --a1--> v0=1, v1=0`" in md
    # the suggestion ranking puts uncontradicted sets first; {v0} is contradicted
    (s0,) = [s for s in report.suggestions if s.variables == ("v0",)]
    assert not s0.empirically_consistent and s0.context_violations == 1


def test_structural_context_warning_is_a_hint_not_a_violation():
    model = _two_variable_model(v1_parents_under_a1=("v0", "v1"))
    report = quiet_check(model, _toggle_data(model))
    chk = report["v0_only"]
    assert [w.to_dict() for w in chk.structural_context_warnings] == [
        {"action": "a1", "variable": "v1", "parent": "v0"}
    ]
    assert chk.structurally_consistent  # a hint does not make it structurally inconsistent
    assert "Hint from the DBN" in report.to_markdown()
    # with data in which v1 keeps its value, the hint stays a hint: the abstraction is consistent
    data = Dataset(model, [[0, 1], [1, 1]], [1, 0], [[1, 1], [1, 1]])
    report = quiet_check(model, data)
    assert report["v0_only"].consistent and report["v0_only"].structural_context_warnings


def test_taxi_declared_abstractions_keep_their_context(taxi_report, taxi, rainy):
    """Passenger and destination never change under the moves; under pickup/dropoff the
    passenger is inside {y, x, passenger}; and the DBN gives no hint either."""
    for name in ("y", "xy", "xyp"):
        chk = taxi_report[name]
        assert chk.context_violations == [] and chk.structural_context_warnings == []
        assert chk.consistent
    assert taxi_report["xyp"].terminal_transitions_skipped == taxi_report.data.n_episodes == 50
    rainy_report = quiet_check(rainy, collect(rainy, 80, seed=0))
    for name in ("xy", "xyp"):
        assert rainy_report[name].consistent, rainy_report[name].context_violations
    # rainy {y}: x moves under every move (slips under south/north), and the DBN says x' <- y
    y = rainy_report["y"]
    assert {(v.action, v.variable) for v in y.context_violations} == {
        (a, "x") for a in ("south", "north", "east", "west")
    }
    assert {(w.action, w.variable, w.parent) for w in y.structural_context_warnings} == {
        (a, "x", "y") for a in ("south", "north", "east", "west")
    }


def _brute_context_changes(model, data, variables, relevant):
    """``{(action, variable): (changed, checked)}`` row by row, skipping episode ends."""
    keep = {model.variable_index(v) for v in variables}
    counts, totals = {}, {}
    term = data.terminated if data.terminated is not None else np.zeros(len(data), bool)
    for s, a, s2, t in zip(
        data.states.tolist(), data.actions.tolist(), data.next_states.tolist(), term
    ):
        name = model.actions[a]
        if name not in relevant or t:
            continue
        totals[name] = totals.get(name, 0) + 1
        for c in range(model.n_variables):
            if c not in keep and s[c] != s2[c]:
                key = (name, model.variable_names[c])
                counts[key] = counts.get(key, 0) + 1
    return {k: (n, totals[k[0]]) for k, n in counts.items()}


def test_planted_context_change_on_taxi_data(taxi, taxi_data):
    north = taxi.action_index("north")
    dest = taxi.variable_index("destination")
    ends = taxi_data.terminated
    planted = np.flatnonzero((taxi_data.actions == north) & ~ends)[[0, 5, 9]]
    end_row = int(np.flatnonzero(ends)[0])  # a dropoff that ends the episode
    nxt = taxi_data.next_states.copy()
    nxt[planted, dest] = (nxt[planted, dest] + 1) % 4
    nxt[end_row, dest] = (nxt[end_row, dest] + 1) % 4
    data = Dataset(
        taxi, taxi_data.states, taxi_data.actions, nxt, taxi_data.rewards, ends, taxi_data.episode
    )
    report = quiet_check(taxi, data)
    n_north = int(np.count_nonzero((taxi_data.actions == north) & ~ends))
    for name in ("y", "xy", "xyp"):
        chk = report[name]
        got = {
            (v.action, v.variable): (v.transitions, v.action_transitions)
            for v in chk.context_violations
        }
        assert got == {("north", "destination"): (3, n_north)}, name
        assert got == _brute_context_changes(taxi, data, chk.variables, chk.relevant_actions)
        (v,) = chk.context_violations
        assert v.share == pytest.approx(3 / n_north)
        assert {e["row"] for e in v.examples} == set(planted.tolist())
        for e in v.examples:
            assert e["state"] == taxi.format_state(data.states[e["row"]])
            assert e["next_state"] == taxi.format_state(data.next_states[e["row"]])
        assert not chk.empirically_consistent
    assert report.inconsistent == ["y", "xy", "xyp"]
    # the changed dropoff ends its episode, so it is not counted (documented choice); without
    # terminated flags it is
    no_flags = Dataset(taxi, data.states, data.actions, data.next_states)
    chk = quiet_check(taxi, no_flags, ["xyp"])["xyp"]
    assert {(v.action, v.variable) for v in chk.context_violations} == {
        ("north", "destination"),
        ("dropoff", "destination"),
    }
    assert chk.terminal_transitions_skipped == 0


def _random_deterministic_domain(seed: int):
    """Random true dynamics on 3 small variables: per (action, variable) the identity or a
    random function of a random parent set; full data (every state and action) and expert data."""
    rng = np.random.default_rng(seed)
    sizes = [int(x) for x in rng.integers(2, 4, size=3)]
    n_actions = int(rng.integers(2, 4))
    names = ["v0", "v1", "v2"]
    space = FactoredSpace(sizes)
    S = space.all_states()
    nxt = np.repeat(S[:, None, :], n_actions, axis=1)
    for a in range(n_actions):
        for v in range(3):
            if rng.random() < 0.7:
                continue
            ps = [p for p in range(3) if rng.random() < 0.3]
            table = rng.integers(0, sizes[v], size=[sizes[p] for p in ps] or [1])
            nxt[:, a, v] = table[tuple(S[:, p] for p in ps)] if ps else table[0]
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": s} for n, s in zip(names, sizes)},
            "actions": {"names": [f"a{a}" for a in range(n_actions)]},
            "dbn": {"default": {n: list(names) for n in names}},
        }
    )
    full = Dataset(
        model, np.repeat(S, n_actions, 0), np.tile(np.arange(n_actions), len(S)), nxt.reshape(-1, 3)
    )
    policy = rng.integers(0, n_actions, len(S))
    rows = []
    for _ in range(int(rng.integers(1, 8))):
        s = int(rng.integers(len(S)))
        for _ in range(int(rng.integers(1, 8))):
            a = int(policy[s]) if rng.random() < 0.7 else int(rng.integers(n_actions))
            s2 = int(space.encode(nxt[s, a]))
            rows.append((s, a, s2))
            s = s2
    ids = np.array(rows)
    expert = Dataset(model, S[ids[:, 0]], ids[:, 1], S[ids[:, 2]])
    return model, space, nxt, full, expert


def test_empirically_consistent_on_full_data_means_recovery_reaches_the_data():
    """SPEC: with model-consistency every state of S_P reaches S_D in the real environment under
    pi_O. On data with every (state, action) the empirical verdict is exact. Regression: before
    the context-change finding, abstractions whose relevant action moves a dropped variable
    passed, and their S_P did not always reach S_D."""
    checked = groups_only_failures = 0
    for seed in range(40):
        model, space, nxt, full, expert = _random_deterministic_domain(seed)
        subsets = [list(c) for r in (1, 2) for c in itertools.combinations(model.variable_names, r)]
        for chk in quiet_check(model, full, subsets):
            got = {
                (v.action, v.variable): (v.transitions, v.action_transitions)
                for v in chk.context_violations
            }
            assert got == _brute_context_changes(model, full, chk.variables, chk.relevant_actions)
            if chk.empirical_violations:
                continue
            sol = RecoveryMDP.build(model, expert, list(chk.variables)).solve(0.95)
            dist = sol.by_ground_id("distance")
            cur = np.flatnonzero(dist > 0)
            if len(cur) == 0:
                continue
            for _ in range(int(dist.max())):
                a = sol.policy(space.decode(cur))
                step = nxt[cur, np.maximum(a, 0)]
                cur = np.where(expert.contains_ids(cur), cur, space.encode(step))
            reached = bool(expert.contains_ids(cur).all())
            if chk.empirically_consistent:
                checked += 1
                assert reached, (seed, chk.variables)
            else:
                groups_only_failures += not reached
    assert checked >= 20  # enough non-trivial cases
    assert groups_only_failures > 0  # without the context finding the property would fail


# ------------------------------------------------- the reward and episode-end nodes


def test_reward_and_terminal_parents_are_checked_against_gymnasium_taxi(taxi, explore_data):
    """A model file whose reward and episode end forget the destination (a dropoff at another
    landmark gives -1 and goes on; at the destination +20 and ends)."""
    d = taxi.to_dict()
    d["dbn"]["ends"]["dropoff"]["reward"] = ["y", "x", "passenger"]
    d["dbn"]["ends"]["dropoff"]["terminal"] = ["y", "x", "passenger"]
    bad = FactoredModel.from_dict(d, source="taxi_no_destination.toml")
    e = explore_data
    data = Dataset(bad, e.states, e.actions, e.next_states, e.rewards, e.terminated, e.episode)
    with pytest.warns(ConsistencyWarning, match="reward under dropoff varies with destination"):
        report = check_consistency(bad, data, ["xy"])
    got = {(v.action, v.node, v.variable, v.parent) for v in report.dbn_violations}
    assert got == {
        ("dropoff", "reward", "reward", "destination"),
        ("dropoff", "terminal", "terminal", "destination"),
    }
    v = next(v for v in report.dbn_violations if v.node == "reward")
    assert v.declared_parents == ("y", "x", "passenger") and v.test == "conflict"
    assert any("reward=20" in line and "reward=-1" in line for line in v.evidence)
    rows = [line for line in v.evidence if line.strip().startswith("row ")]
    assert len(rows) >= 2 and all(line.endswith(")") and "(reward=" in line for line in rows)
    md = report.to_markdown()
    assert (
        "add `destination` to `[dbn.ends.dropoff] reward`" in md
        and "add `destination` to `[dbn.ends.dropoff] terminal`" in md
    )
    j = report.to_dict()["dbn_violations"]
    assert {x["node"] for x in j} == {"reward", "terminal"}
    assert {x["model_key"] for x in j} == {
        "[dbn.ends.dropoff] reward",
        "[dbn.ends.dropoff] terminal",
    }
    # 24 (action, variable) pairs plus, per action, the reward, the episode end and the
    # failure end, whose parents all leave out a variable
    assert report.dbn_pairs_checked == 24 + 18
    # the taxi model: every variable is a parent of the reward under dropoff only (nothing to
    # check there); the reward elsewhere, the episode end (no parents except under dropoff)
    # and the failure end (none) are checked, and hold
    good = quiet_check(taxi, explore_data, ["xy"])
    assert good.dbn_violations == [] and good.dbn_pairs_checked == 24 + 5 + 5 + 6


def _reward_domain(reward_parents):
    return FactoredModel.from_dict(
        {
            "variables": {"b": {"size": 3}, "c": {"size": 2}},
            "actions": {"names": ["go", "stay"]},
            "dbn": {"default": {"b": ["b"], "c": ["c"]}, "reward": list(reward_parents)},
        }
    )


@pytest.mark.parametrize(("declared", "found"), [([], True), (["c"], False)], ids=["none", "c"])
def test_stochastic_reward_depending_on_an_undeclared_parent(declared, found):
    """Bernoulli rewards with P(1) = 0.2 if c == 0 else 0.8: a homogeneity test decides."""
    model = _reward_domain(declared)
    rng = np.random.default_rng(5)
    T = 400
    s = np.stack([rng.integers(0, 3, T), rng.integers(0, 2, T)], 1)
    r = (rng.random(T) < np.where(s[:, 1] == 0, 0.2, 0.8)).astype(float)
    data = Dataset(model, s, rng.integers(0, 2, T), s, rewards=r)
    report = quiet_check(model, data, [["b"]], seed=0)
    got = {(v.action, v.node, v.parent) for v in report.dbn_violations}
    if found:
        assert got == {("go", "reward", "c"), ("stay", "reward", "c")}
        v = report.dbn_violations[0]
        assert v.test in ("chi2", "monte-carlo") and v.adjusted_p_value <= 0.01
    else:
        assert got == set()
    assert report.dbn_tests > 0
    # without rewards in the data the node is skipped
    bare = quiet_check(model, Dataset(model, s, data.actions, s), [["b"]])
    assert bare.dbn_violations == [] and bare.dbn_pairs_checked == 4


def test_cli_strict_fails_on_a_context_change(tmp_path):
    model = _two_variable_model()
    model_path = model.save(tmp_path / "toggle.toml")
    data_path = _toggle_data(model).save(tmp_path / "toggle.npz")
    r = _cli("check", model_path, "--data", data_path, "--strict", "--format", "json")
    assert r.returncode == 1, r.stderr
    assert "warning: abstraction 'v0_only'" in r.stderr and "v1 under a1" in r.stderr
    entry = json.loads(r.stdout)["abstractions"]["v0_only"]
    assert entry["empirically_consistent"] is False
    assert [(v["action"], v["variable"]) for v in entry["context_violations"]] == [("a1", "v1")]
    r = _cli("check", model_path, "--data", data_path)
    assert r.returncode == 0 and "**context changes** (1)" in r.stdout


# ------------------------------------------- stochastic evidence before a verdict


def _slippery_lake(terminal):
    """gymnasium's own FrozenLake-v1 4x4, slippery: a move goes one of three ways."""
    return FactoredModel.from_dict(
        {
            "model": {
                "name": "slippery_lake",
                "env": "FrozenLake-v1",
                "env_kwargs": {"map_name": "4x4", "is_slippery": True},
            },
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "dbn": {"default": {"row": ["row"], "col": ["col"]}, "terminal": list(terminal)},
            "abstractions": {"row": ["row"], "col": ["col"]},
        }
    )


def test_few_slippery_trajectories_give_no_false_contradiction():
    """Regression (a stratum seen once per context was called inconsistent): with 3 slippery trajectories, a (s, left) seen once per
    state looked deterministic for col', so "outcomes differ" declared "add row to
    [dbn.action.left] col" (seed 5) and contradicted {col}. The DBN is right: row' depends on
    row only, col' on col only. Left is stochastic in the data, so only a test may decide."""
    model = _slippery_lake(["row", "col"])
    for seed in range(8):
        data = collect(model, 3, seed=seed)
        report = quiet_check(model, data)
        assert "left" in report.stochastic_actions
        assert report.dbn_violations == [], seed
        for chk in report:
            assert chk.empirical_violations == [], (seed, chk.name)


def test_a_planted_wrong_dbn_is_still_caught_on_slippery_data():
    """Declared: the episode ends depending on the row only; the holes say otherwise."""
    model = _slippery_lake(["row"])
    few = quiet_check(model, collect(model, 3, seed=1))
    assert few.dbn_violations == []  # too little data for a verdict
    report = quiet_check(model, collect(model, 30, seed=1))
    got = {(v.action, v.node, v.parent) for v in report.dbn_violations}
    assert ("left", "terminal", "col") in got and ("left", "failure", "col") in got
    v = next(v for v in report.dbn_violations if v.node == "terminal")
    assert v.test in ("chi2", "monte-carlo") and v.adjusted_p_value <= 0.01
    assert v.model_key == "[dbn] terminal"


def test_stochastic_failing_ends_need_a_test():
    """Declared: falling into a hole depends on the row only; {row} keeps it, so only the
    data can say otherwise. Under slippery moves a contradiction takes the homogeneity test:
    no conflict (and no verdict of a rule of its own) from a few trajectories, the column
    named once the data suffices."""
    d = _slippery_lake(["row", "col"]).to_dict()
    d["dbn"]["failure"] = ["row"]
    model = FactoredModel.from_dict(d, source="slippery_wrong_failure.toml")
    for seed in range(4):
        few = quiet_check(model, collect(model, 3, seed=seed), ["row"])["row"]
        assert all(v.test != "conflict" for v in few.terminal_violations), seed
    chk = quiet_check(model, collect(model, 30, seed=1), ["row"])["row"]
    assert chk.terminal_tests > 0 and not chk.terminal_consistent
    tested = [v for v in chk.terminal_violations if v.test in ("chi2", "monte-carlo")]
    assert tested and all(v.parents_outside == ("col",) for v in tested)
    assert all(v.adjusted_p_value <= 0.01 for v in tested)


# ------------------------------------------------- p-values that are bounds

STICKY = """\
[model]
name = "sticky"

[variables]
a = { size = 10 }
b = { size = 2 }

[actions]
names = ["go"]

[dbn.default]
a = ["a"]
b = ["b"]

[abstractions]
a = ["a"]
"""


def sticky_data(tmp_path, scale: int = 1) -> tuple[FactoredModel, Dataset]:
    """``go`` moves ``a`` on with probability 1/4 when ``b = 0`` and always when ``b = 1``.

    Ten strata of one sparse 2x2 table each (expected counts below 5 at
    ``scale=1``): the Monte Carlo test, and no table of 1999 as extreme as the
    data, so its p-value is the floor 1/2000, an upper bound.
    """
    path = tmp_path / "sticky.toml"
    path.write_text(STICKY)
    model = load_model(path)
    states, nexts = [], []
    for a in range(10):
        for b, outcomes in ((0, [a, a, a, (a + 1) % 10]), (1, [(a + 1) % 10] * 4)):
            for o in outcomes * scale:
                states.append([a, b])
                nexts.append([o, b])
    states = np.array(states)
    return model, Dataset(model, states, np.zeros(len(states), dtype=int), np.array(nexts))


def test_a_monte_carlo_p_value_at_its_floor_is_reported_as_a_bound(tmp_path):
    """The bug this guards: the floor ``1/(1 + tables)`` was printed as ``p = 0.0005``, a value."""
    model, data = sticky_data(tmp_path)
    report = quiet_check(model, data, ["a"], seed=0)
    (v,) = report["a"].empirical_violations
    assert v.test == "monte-carlo" and v.p_value_is_bound
    assert v.p_value == pytest.approx(1 / 2001)  # no draw as extreme: (1 + 0) / (1 + 2000)
    doc = json.loads(report.to_json())
    (j,) = doc["abstractions"]["a"]["empirical_violations"]
    assert j["p_value_is_bound"] is True and j["p_value"] == v.p_value
    (dbn,) = doc["dbn_violations"]
    assert dbn["p_value_is_bound"] is True
    md = report.to_markdown()
    assert "(monte-carlo test, p <= 1/2001, Holm-adjusted <= 1/2001); here:" in md
    assert "statistic 60.9, p <= 1/2001 (Holm-adjusted <= 1/2001, alpha 0.01)" in md
    assert "p = 0.0005" not in md and "p = 0.0004" not in md


def test_a_chi_square_p_value_is_reported_as_a_value(tmp_path):
    model, data = sticky_data(tmp_path, scale=5)  # expected counts >= 5: chi-square
    report = quiet_check(model, data, ["a"], seed=0)
    (v,) = report["a"].empirical_violations
    assert v.test == "chi2" and not v.p_value_is_bound
    assert json.loads(report.to_json())["dbn_violations"][0]["p_value_is_bound"] is False
    assert f"(chi2 test, p = {v.p_value:.3g}, Holm-adjusted" in report.to_markdown()


@pytest.mark.parametrize("rainy_or_not", [False, True], ids=["taxi", "rainy"])
def test_an_abstract_outcome_varies_only_where_the_whole_outcome_does(rainy_or_not):
    """Why the empirical check reads the data's stochastic actions once for every abstraction.

    Two ``s_bar'`` after one ground ``(s, a)`` are two ``s'``: the actions whose
    abstract outcome varies under some ``(s, a)`` are among those whose whole
    outcome ``(s', r, terminated)`` does, on data with random actions too.
    """
    from factored_reco.consistency._empirical import _outcome_ids, _stochastic_actions

    model = load_model("taxi_rainy" if rainy_or_not else "taxi")
    dyn = taxi_dynamics(rainy_or_not)
    rng = np.random.default_rng(4)
    s = rng.integers(0, 500, size=3000)
    a = rng.integers(0, 6, size=3000)
    s2, r, term = dyn.step(s, a, rng)
    space = FactoredSpace(model.sizes)
    data = Dataset(model, space.decode(s), a, space.decode(s2), r, term)
    whole = _stochastic_actions(data, _outcome_ids(data))
    assert whole.any() == rainy_or_not
    for vs in (["y"], ["x"], ["y", "x"], ["y", "x", "passenger"], ["destination"]):
        abstract = _stochastic_actions(data, data.abstract(vs).next_states)
        assert not np.any(abstract & ~whole), vs
