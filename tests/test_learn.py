"""learn_dbn and factored-reco learn-dbn: the DBN learned from transitions, with its evidence.

The references are gymnasium's own transition tables: ``tests/reference.py``
``true_dbn`` reads off, by brute force over every state, which variables each
node's distribution depends on under each action.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import tomllib
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from factored_reco import Dataset, FactoredModel, check_consistency, collect, load_model
from factored_reco.cli import main
from factored_reco.consistency import ConsistencyWarning
from factored_reco.exceptions import ConfigError, DatasetError, ModelFileError
from factored_reco.learn.learner import learn_dbn
from factored_reco.learn.results import dbn_differences
from factored_reco.recovery.mdp import RecoveryMDP
from tests.reference import true_dbn

DATA = Path(__file__).resolve().parent / "data"


def _cli(capsys, *argv) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _parents(dbn, node: str, action: str) -> tuple[str, ...]:
    if node in ("reward", "terminal", "failure"):
        return dbn.end_parents(node, action)
    return dbn.parents(node, action)


def _assert_equals_truth(model: FactoredModel, truth: dict) -> None:
    wrong = {
        (a, n): (ps, _parents(model.dbn, n, a))
        for (a, n), ps in truth.items()
        if set(_parents(model.dbn, n, a)) != set(ps)
    }
    assert wrong == {}


# ---------------------------------------------------------------------------
# taxi: walls learned from epsilon-greedy data, untestable from the expert's
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def taxi():
    return load_model("taxi")


@pytest.fixture(scope="module")
def taxi_expert(taxi):
    return collect(taxi, 100, seed=0)


@pytest.fixture(scope="module")
def taxi_explore(taxi):
    """Uniformly random actions from uniform start states: every (state, action) gets tried."""
    return collect(taxi, 2000, seed=1, start="uniform", epsilon=1.0, max_steps=50)


@pytest.fixture(scope="module")
def taxi_learned(taxi, taxi_expert, taxi_explore):
    return learn_dbn(taxi, taxi_expert, taxi_explore)


def test_bundled_taxi_models_declare_gymnasiums_structure():
    """Regression: the bundled models over-declared the reward (every variable under every
    action) and, in rainy taxi, x as a parent of y' under south and north; learn_dbn found it."""
    for name in ("taxi", "taxi_rainy"):
        model = load_model(name)
        env = gym.make(model.env, **model.env_kwargs)
        _assert_equals_truth(model, true_dbn(model, env.unwrapped.P))


def test_taxi_with_enough_exploration_learns_the_declared_dbn(taxi, taxi_learned):
    assert taxi_learned.untestable == []
    assert taxi_learned.differences() == []
    assert dbn_differences(taxi_learned.dbn, taxi.dbn) == []
    # every edge, every action, the reward, the episode end and the failure node (learned
    # from taxi's [failure], which declares that no step fails: no parents anywhere)
    assert len(taxi_learned.nodes) == 6 * (4 + 3) and "failure" not in taxi_learned.copied
    for a in taxi.actions:
        for node in taxi.variable_names + ("reward", "terminal", "failure"):
            assert set(_parents(taxi_learned.dbn, node, a)) == set(_parents(taxi.dbn, node, a))
    wall = taxi_learned.edge("east", "x", "y")
    assert wall.status == "learned" and wall.kept and wall.test == "conflict"
    assert wall.statistic > 0 and "without y" in wall.reason
    north = taxi_learned.edge("north", "x", "y")
    assert north.status == "rejected" and not north.kept
    assert north.configurations[0] == north.configurations[1] == 25
    assert taxi_learned.settings["failure"] == "learn"  # from the declared rule


def test_expert_only_taxi_leaves_the_walls_untestable(taxi, taxi_expert):
    """The expert never drives into a wall, so its data cannot show that x' under east and west
    depends on y: untestable, not absent; conservative keeps the edge, optimistic drops it."""
    conservative = learn_dbn(taxi, taxi_expert)
    for action in ("east", "west"):
        e = conservative.edge(action, "x", "y")
        assert e.status == "untestable" and e.kept
        assert f"never tried under {action}" in e.reason
        tried, seen = e.configurations
        assert 0 < tried < seen
        assert "y" in conservative.dbn.parents("x", action)
    assert conservative.edge("south", "y", "y").status == "learned"
    optimistic = learn_dbn(taxi, taxi_expert, assume="optimistic")
    assert optimistic.dbn.parents("x", "east") == ("x",)
    assert not optimistic.edge("east", "x", "y").kept
    assert optimistic.edge("east", "x", "y").status == "untestable"
    # the file says so, edge by edge
    text = conservative.to_toml()
    assert "untestable (kept)" in text and "assume conservative" in text


def test_learned_taxi_file_round_trips_and_checks_like_the_declared_model(
    tmp_path, taxi, taxi_expert, taxi_explore, taxi_learned
):
    path = taxi_learned.save(tmp_path / "learned.toml")
    loaded = load_model(path)
    assert loaded.content_hash == taxi_learned.model.content_hash
    assert dbn_differences(loaded.dbn, taxi.dbn) == []
    assert loaded.abstractions == taxi.abstractions and loaded.env == taxi.env
    text = path.read_text()
    assert text.startswith("# Learned by factored-reco learn-dbn")
    assert taxi_learned.sources[0]["sha256"] in text
    assert f"{len(taxi_explore)} transitions" in text
    # check on the learned file: the same verdicts as on the declared one
    data = Dataset.load(taxi_expert.save(tmp_path / "expert.npz"), loaded)
    declared = check_consistency(taxi, taxi_expert, warn=False)
    learned = check_consistency(loaded, data, warn=False)
    for name, c in declared.checks.items():
        d = learned[name]
        assert (d.structurally_consistent, d.empirically_consistent, d.safe) == (
            c.structurally_consistent,
            c.empirically_consistent,
            c.safe,
        )
    assert [s.variables for s in learned.suggestions] == [s.variables for s in declared.suggestions]


def test_check_agrees_with_the_declared_model_where_the_dbns_agree(taxi, taxi_expert):
    """A DBN learned from little exploration differs from the declared one in places; on every
    abstraction whose relevant actions' parents (and failure parents) agree, the verdicts agree."""
    some = collect(taxi, 150, seed=4, epsilon=0.3)
    learned = learn_dbn(taxi, taxi_expert, some).model
    data = Dataset(
        learned,
        taxi_expert.states,
        taxi_expert.actions,
        taxi_expert.next_states,
        taxi_expert.rewards,
        taxi_expert.terminated,
        taxi_expert.episode,
    )
    subsets = [["y"], ["x"], ["y", "x"], ["y", "x", "passenger"], ["passenger"], ["destination"]]
    declared = check_consistency(taxi, taxi_expert, subsets, warn=False)
    ours = check_consistency(learned, data, subsets, warn=False)
    agreeing = 0
    for c in declared:
        acts = c.relevant_actions
        same = all(
            set(taxi.dbn.parents(v, a)) == set(learned.dbn.parents(v, a))
            and set(taxi.dbn.failure_parents(a)) == set(learned.dbn.failure_parents(a))
            for v in c.variables
            for a in acts
        )
        o = ours[c.name]
        assert o.empirically_consistent == c.empirically_consistent  # data only
        if same:
            agreeing += 1
            assert (o.structurally_consistent, o.safe) == (c.structurally_consistent, c.safe)
        else:
            assert not o.structurally_consistent  # the learned one has more parents
    assert agreeing >= 1


# ---------------------------------------------------------------------------
# rainy taxi: the slip dependencies, from homogeneity tests
# ---------------------------------------------------------------------------


def test_rainy_taxi_learns_the_slip_dependencies():
    rainy = load_model("taxi_rainy")
    expert = collect(rainy, 100, seed=0)
    explore = collect(rainy, 200, seed=1, start="uniform", epsilon=1.0, max_steps=50)
    learned = learn_dbn(rainy, expert, explore, assume="optimistic")
    # a slip sideways happens only where the wall lets it: x' under south/north depends on y,
    # and y' under east/west on x
    for action, node, parent in [
        ("south", "x", "y"),
        ("north", "x", "y"),
        ("east", "y", "x"),
        ("west", "y", "x"),
    ]:
        e = learned.edge(action, node, parent)
        assert e.status == "learned", (action, node, parent, e.reason)
        assert e.test in ("chi2", "monte-carlo") and e.adjusted_p_value <= 0.01
    # whereas the move south or north happens whatever the column
    assert learned.edge("south", "y", "x").status == "rejected"
    assert learned.dbn.parents("y", "south") == ("y",)
    assert learned.differences() == []
    # untestable: pickup and dropoff in states the random walk did not reach with them
    for e in learned.untestable:
        assert e.action in ("pickup", "dropoff") and e.parent == "destination"


@pytest.mark.slow
def test_rainy_taxi_with_more_exploration_learns_the_declared_dbn_conservatively():
    rainy = load_model("taxi_rainy")
    expert = collect(rainy, 100, seed=0)
    explore = collect(rainy, 1000, seed=1, start="uniform", epsilon=1.0, max_steps=50)
    learned = learn_dbn(rainy, expert, explore)
    assert learned.untestable == [] and learned.differences() == []


# ---------------------------------------------------------------------------
# random small factored domains with known per-action parents
# ---------------------------------------------------------------------------


def _random_domain(rng: np.random.Generator, per_action: int = 400):
    """Variables of 2-3 values; per (action, variable) a random parent set of up to two and the
    next value ``(sum c_i * parent_i + offset) mod size`` (every parent changes it: a large
    effect), replaced by a uniform draw with probability ``noise[action]`` (0 for
    deterministic actions); the reward is the indicator of one variable's value, or constant."""
    k = int(rng.integers(2, 5))
    sizes = rng.integers(2, 4, size=k)
    n_a = int(rng.integers(1, 4))
    truth, funcs, noise = {}, {}, {}
    for a in range(n_a):
        noise[a] = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.1, 0.3))
        for v in range(k):
            ps = sorted(rng.choice(k, size=int(rng.integers(0, 3)), replace=False).tolist())
            funcs[(a, v)] = (ps, [int(rng.integers(1, sizes[v])) for _ in ps])
            truth[(a, f"v{v}")] = tuple(f"v{p}" for p in ps)
        j = int(rng.integers(0, k)) if rng.random() < 0.5 else None
        funcs[(a, "reward")] = j
        truth[(a, "reward")] = () if j is None else (f"v{j}",)
    model = FactoredModel.from_dict(
        {
            "variables": {f"v{i}": {"size": int(s)} for i, s in enumerate(sizes)},
            "actions": {"names": [f"a{j}" for j in range(n_a)]},
        }
    )
    T = per_action * n_a
    S = np.stack([rng.integers(0, s, T) for s in sizes], 1)
    A = rng.integers(0, n_a, T)
    N, R = np.zeros_like(S), np.zeros(T)
    for a in range(n_a):
        rows = np.flatnonzero(A == a)
        for v in range(k):
            ps, coef = funcs[(a, v)]
            val = (S[rows][:, ps] @ np.array(coef, dtype=np.int64)) % sizes[v]
            flip = rng.random(len(rows)) < noise[a]
            N[rows, v] = np.where(flip, rng.integers(0, sizes[v], len(rows)), val)
        j = funcs[(a, "reward")]
        R[rows] = 0.0 if j is None else (S[rows, j] == 0).astype(float)
    return model, Dataset(model, S, A, N, rewards=R), truth


def _learned_parents(learned, model, truth) -> dict:
    return {(a, n): _parents(learned.dbn, n, model.actions[a]) for (a, n) in truth}


@settings(
    max_examples=8,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(seed=st.integers(0, 2**31 - 1))
def test_random_domains_never_miss_a_tested_edge_with_a_large_effect(seed):
    model, data, truth = _random_domain(np.random.default_rng(seed))
    learned = learn_dbn(model, data, failure="none")
    for (a, node), ps in truth.items():
        action = model.actions[a]
        for p in ps:
            e = learned.edge(action, node, p)
            assert e.status == "learned", (seed, action, node, p, e.reason)
        for e in learned.edges:
            if e.action == action and e.node == node and e.status == "learned":
                # evidence: a conflict (deterministic) or a significant test (stochastic)
                assert e.test == "conflict" or e.adjusted_p_value <= 0.01
    # the written DBN holds every learned edge
    assert all(e.kept for e in learned.edges if e.status == "learned")


def test_random_domains_learn_the_true_parents_in_95_percent_of_cases():
    total = exact = 0
    for seed in range(20):
        model, data, truth = _random_domain(np.random.default_rng(1000 + seed))
        learned = learn_dbn(model, data, failure="none")
        got = _learned_parents(learned, model, truth)
        for key, ps in truth.items():
            total += 1
            exact += set(got[key]) == set(ps)
    assert total > 120 and exact / total >= 0.95


@pytest.mark.slow
def test_random_domains_learn_the_true_parents_in_95_percent_of_cases_many():
    total = exact = 0
    for seed in range(200):
        model, data, truth = _random_domain(np.random.default_rng(5000 + seed))
        got = _learned_parents(learn_dbn(model, data, failure="none"), model, truth)
        total += len(truth)
        exact += sum(set(got[k]) == set(v) for k, v in truth.items())
    assert exact / total >= 0.95


def test_an_xor_is_found_under_a_stochastic_action():
    """Each parent alone says nothing about an XOR; the joint test and the pair search do."""
    model = FactoredModel.from_dict(
        {"variables": {n: {"size": 2} for n in "abc"}, "actions": {"names": ["go"]}}
    )
    rng = np.random.default_rng(0)
    S = rng.integers(0, 2, (2000, 3))
    N = S.copy()
    xor = S[:, 0] ^ S[:, 1]
    N[:, 2] = np.where(rng.random(2000) < 0.2, rng.integers(0, 2, 2000), xor)
    learned = learn_dbn(model, Dataset(model, S, np.zeros(2000, int), N))
    assert learned.dbn.parents("c", "go") == ("a", "b")
    assert learned.edge("go", "c", "c").status == "rejected"


def test_the_score_method_learns_a_small_domain_with_pgmpy():
    """pgmpy's hill climbing (BIC and BDeu) on one parent per node; an XOR it cannot find
    one edge at a time (each parent alone does not raise the score), which the tests do."""
    pytest.importorskip("pgmpy")
    model = FactoredModel.from_dict(
        {"variables": {n: {"size": 3} for n in "abc"}, "actions": {"names": ["shift", "slip"]}}
    )
    rng = np.random.default_rng(3)
    T = 800
    S, A = rng.integers(0, 3, (T, 3)), rng.integers(0, 2, T)
    N = S.copy()
    N[A == 0, 1] = (S[A == 0, 0] + 1) % 3  # shift: b' = a + 1
    slip = (A == 1) & (rng.random(T) < 0.3)  # slip: c' = c, or a with probability 0.3
    N[slip, 2] = S[slip, 0]
    data = Dataset(model, S, A, N)
    truth = {
        ("shift", "a"): ("a",),
        ("shift", "b"): ("a",),
        ("shift", "c"): ("c",),
        ("slip", "a"): ("a",),
        ("slip", "b"): ("b",),
        ("slip", "c"): ("a", "c"),
    }
    for score in ("bic", "bdeu"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            learned = learn_dbn(model, data, method="score", score=score)
        got = {(a, v): learned.dbn.parents(v, a) for a, v in truth}
        assert got == truth, score
    for e in learned.edges:
        if e.status == "learned":
            assert e.test == "bdeu" and e.score_gain > 0
        elif e.status == "rejected":
            assert e.score_gain <= 0
    assert learned.settings["method"] == "score" and "BDEU" in learned.to_toml()
    xor = FactoredModel.from_dict(
        {"variables": {n: {"size": 2} for n in "abc"}, "actions": {"names": ["go"]}}
    )
    S = rng.integers(0, 2, (300, 3))
    N = S.copy()
    N[:, 2] = S[:, 0] ^ S[:, 1]
    d = Dataset(xor, S, np.zeros(300, int), N)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        assert learn_dbn(xor, d, method="score").dbn.parents("c", "go") != ("a", "b")
    assert learn_dbn(xor, d).dbn.parents("c", "go") == ("a", "b")


def test_same_seed_same_file(taxi, taxi_expert):
    model, data, _ = _random_domain(np.random.default_rng(11), per_action=60)
    assert learn_dbn(model, data, seed=7).to_toml() == learn_dbn(model, data, seed=7).to_toml()
    assert learn_dbn(taxi, taxi_expert).to_toml() == learn_dbn(taxi, taxi_expert).to_toml()


# ---------------------------------------------------------------------------
# the failure node, and nodes the data cannot give
# ---------------------------------------------------------------------------


def test_failure_node_copied_learned_or_left_undeclared(taxi, taxi_expert):
    hazard = load_model("hazard_grid")
    data = collect(hazard, 300, seed=0, start="uniform", epsilon=1.0)
    copied = learn_dbn(hazard, data, failure="copy")
    assert copied.settings["failure"] == "copy"
    assert copied.dbn.failure == ("row", "col") and "failure" in copied.copied
    # auto: the model declares [failure] (collect wrote its flags): learned from them
    learned = learn_dbn(hazard, data)
    assert learned.settings["failure"] == "learn"
    assert learned.settings["failure_source"] == "column"
    # a hazard ends the episode with -20, below the goal's +20: where the move lands
    for a in hazard.actions:
        assert set(learned.dbn.failure_parents(a)) <= {"row", "col"}
    assert any(learned.dbn.failure_parents(a) for a in hazard.actions)
    none = learn_dbn(hazard, data, failure="none")
    assert not none.dbn.declares("failure")
    bare = Dataset(taxi, taxi_expert.states, taxi_expert.actions, taxi_expert.next_states)
    unsaid = Dataset(hazard, data.states, data.actions, data.next_states)  # no rewards, no ends
    with pytest.raises(ConfigError, match="needs data that says which steps fail"):
        learn_dbn(hazard, unsaid, failure="learn")
    no_dbn = load_model(DATA / "frozen_lake.toml")
    lake = collect(no_dbn, 5, seed=0)
    with pytest.raises(ConfigError, match="needs a failure node in the input model"):
        learn_dbn(no_dbn, lake, failure="copy")
    # without rewards and ends: the reward and end nodes are copied from the input model
    # (taxi's [failure] declares no failure at all: that needs no column, so it is learned)
    r = learn_dbn(taxi, bare)
    assert set(r.copied) == {"reward", "terminal"}
    assert r.dbn.end_parents("terminal", "dropoff") == taxi.dbn.end_parents("terminal", "dropoff")


# ---------------------------------------------------------------------------
# the command line, and bad input
# ---------------------------------------------------------------------------


def test_learn_dbn_command_writes_the_model_file_and_the_evidence(tmp_path, capsys, taxi_expert):
    expert = taxi_expert.save(tmp_path / "expert.npz")
    # less exploration than the fixture's: a few (pickup, destination) edges stay untestable,
    # and --assume optimistic drops them
    explore = collect("taxi", 250, seed=1, start="uniform", epsilon=1.0, max_steps=50)
    explore = explore.save(tmp_path / "explore.npz")
    out, report = tmp_path / "learned.toml", tmp_path / "evidence.json"
    code, stdout, err = _cli(
        capsys,
        "learn-dbn",
        "taxi",
        "--data",
        expert,
        "--explore",
        explore,
        "-o",
        out,
        "--report",
        report,
        "--assume",
        "optimistic",
    )
    assert code == 0, err
    assert "equal in structure to the DBN of" in stdout and f"wrote {out}" in stdout
    text = out.read_text()
    assert hashlib.sha256(explore.read_bytes()).hexdigest() in text
    assert "[dbn.action.east]" in text and 'x = ["y", "x"]' in text
    doc = tomllib.loads(text)
    assert doc["dbn"]["reward"] == [] and doc["dbn"]["ends"]["pickup"] == {
        "reward": ["y", "x", "passenger"]
    }
    evidence = json.loads(report.read_text())
    assert evidence["differences_from_input"] == []
    assert {e["status"] for e in evidence["edges"]} == {"learned", "rejected", "untestable"}
    assert not any(e["kept"] for e in evidence["edges"] if e["status"] == "untestable")
    # and the whole pipeline runs on it
    code, stdout, _ = _cli(capsys, "check", out, "--data", expert, "--explore", explore)
    assert code == 0 and "exploration transitions" in stdout and "**safe**" in stdout
    code, stdout, _ = _cli(
        capsys, "solve", out, "--data", expert, "--abstraction", "xy", "-o", tmp_path / "r.npz"
    )
    assert code == 0 and "recoverable" in stdout


def test_learn_dbn_bad_input(tmp_path, capsys, taxi_expert):
    expert = taxi_expert.save(tmp_path / "expert.npz")
    # no data: argparse, one line, exit 2
    code, _, err = _cli(capsys, "learn-dbn", "taxi", "-o", tmp_path / "x.toml")
    assert code == 2 and "--data" in err and err.count("\n") == 1
    # data of another model: its columns do not fit
    cliff = collect(load_model(DATA / "frozen_lake_declared.toml"), 3, seed=0)
    other = cliff.save(tmp_path / "lake.npz")
    code, _, err = _cli(capsys, "learn-dbn", "taxi", "--data", other, "-o", tmp_path / "x.toml")
    assert code == 2 and "lake.npz" in err and err.count("\n") == 1
    assert not (tmp_path / "x.toml").exists()
    # an empty data set
    empty = taxi_expert.select(np.zeros(len(taxi_expert), bool)).save(tmp_path / "empty.npz")
    code, _, err = _cli(capsys, "learn-dbn", "taxi", "--data", empty, "-o", tmp_path / "x.toml")
    assert code == 2 and "no transitions; nothing to learn a DBN from" in err
    # a data set too small for any test: every edge untestable, said so, exit 0
    tiny = taxi_expert.first_episodes(1).select(np.arange(3)).save(tmp_path / "tiny.npz")
    code, out, err = _cli(capsys, "learn-dbn", "taxi", "--data", tiny, "-o", tmp_path / "t.toml")
    assert code == 0, err
    assert "0 candidate edges tested and rejected" in out and "untestable" in out
    assert "no transitions under" in out  # the actions never taken
    learned = load_model(tmp_path / "t.toml")
    assert learned.dbn.parents("x", "east") == learned.variable_names  # conservative
    # an in-memory data set of another model is refused by name
    with pytest.raises(DatasetError, match="belongs to model 'frozen_lake'"):
        learn_dbn("taxi", cliff)
    with pytest.raises(ConfigError, match=r"min_coverage must be a number in \(0, 1\]"):
        learn_dbn("taxi", taxi_expert, min_coverage=0)
    code, _, err = _cli(
        capsys, "learn-dbn", "taxi", "--data", expert, "--method", "magic", "-o", tmp_path / "y"
    )
    assert code == 2 and "invalid choice: 'magic'" in err


# ---------------------------------------------------------------------------
# exploration data: collect --epsilon, the explored column, --explore
# ---------------------------------------------------------------------------


def test_collect_epsilon_marks_the_explored_steps(tmp_path, capsys, taxi):
    plain = collect(taxi, 30, seed=5)
    assert plain.explored is None
    same = collect(taxi, 30, seed=5, epsilon=0.0)
    assert np.array_equal(plain.states, same.states) and same.explored is None
    eps = collect(taxi, 300, seed=5, epsilon=0.25)
    assert eps.explored is not None and abs(eps.n_explored / len(eps) - 0.25) < 0.03
    # the explored steps' actions are uniform draws; the others the expert's
    from factored_reco import OptimalExpert
    from factored_reco.envs import dynamics_for

    expert = OptimalExpert(dynamics_for(taxi))
    ours = ~eps.explored
    assert np.array_equal(eps.actions[ours], expert.act_ids(eps.state_ids[ours]))
    counts = np.bincount(eps.actions[eps.explored], minlength=6)
    assert counts.min() > 0.1 * eps.n_explored
    # both file formats keep the column
    for suffix in (".npz", ".csv"):
        back = Dataset.load(eps.save(tmp_path / f"e{suffix}"), taxi)
        assert np.array_equal(back.explored, eps.explored)
    assert "explored" in eps.to_csv().splitlines()[0].split(",")
    code, out, _ = _cli(
        capsys,
        "collect",
        "taxi",
        "--trajectories",
        "20",
        "--epsilon",
        "0.5",
        "-o",
        tmp_path / "x.npz",
    )
    assert code == 0 and "explored: epsilon 0.5" in out
    code, _, err = _cli(
        capsys, "collect", "taxi", "--trajectories", "2", "--epsilon", "2", "-o", tmp_path / "y"
    )
    assert code == 2 and "expected a number in [0, 1]; got 2" in err


def test_only_the_experts_steps_define_s_d(taxi):
    eps = collect(taxi, 60, seed=6, epsilon=0.4)
    expert = eps.expert_steps()
    assert len(expert) == len(eps) - eps.n_explored
    mdp = RecoveryMDP.build(taxi, eps, "xy")
    assert mdp.goal.sum() == expert.n_visited < eps.n_visited
    from factored_reco.agents.imitation import ImitationPolicy

    pol = ImitationPolicy(greedy=True).fit(eps)
    assert pol.data_.n_visited == expert.n_visited
    # the consistency report: S_D from the expert's steps, the tests on all of them
    report = check_consistency(taxi, eps, ["xy"], warn=False)
    assert report.data.n_visited == expert.n_visited
    assert report.to_dict()["dynamics_transitions"] == len(eps)
    with pytest.raises(DatasetError, match="every step of the data is marked explored"):
        check_consistency(taxi, collect(taxi, 5, seed=0, epsilon=1.0))


def test_check_explore_informs_the_tests(tmp_path, capsys, taxi, taxi_expert):
    """A model that forgets the walls: the expert's data cannot contradict it, exploration can."""
    d = taxi.to_dict()
    del d["dbn"]["action"]["east"], d["dbn"]["action"]["west"]
    no_walls = FactoredModel.from_dict(d, source="no_walls.toml")
    path = tmp_path / "no_walls.toml"
    path.write_text(no_walls.to_toml())
    expert = taxi_expert.save(tmp_path / "expert.npz")
    explore = collect(taxi, 100, seed=2, epsilon=0.5).save(tmp_path / "explore.npz")
    code, out, _ = _cli(capsys, "check", path, "--data", expert, "--format", "json")
    alone = json.loads(out)
    code, out, _ = _cli(
        capsys, "check", path, "--data", expert, "--explore", explore, "--format", "json"
    )
    both = json.loads(out)
    assert code == 0
    found = {(v["action"], v["variable"], v["parent"]) for v in both["dbn_violations"]}
    assert {("east", "x", "y"), ("west", "x", "y")} <= found
    assert len(alone["dbn_violations"]) < len(both["dbn_violations"])
    assert both["states_in_data"] == alone["states_in_data"]  # S_D: the expert's
    assert both["dynamics_transitions"] > both["transitions"]
    code, _, err = _cli(capsys, "check", path, "--explore", explore)
    assert code == 2 and "give the expert data with --data DATA too" in err


# ---------------------------------------------------------------------------
# a model without a DBN, and a held-out domain nobody wrote for
# ---------------------------------------------------------------------------


def test_a_model_without_a_dbn_is_valid_and_the_dbn_users_say_so(tmp_path, capsys):
    model = load_model(DATA / "frozen_lake.toml")
    assert model.dbn is None and not model.has_dbn
    assert "[dbn" not in model.to_toml()
    data = collect(model, 30, seed=0)
    from factored_reco.baselines.factored_batch_rl import FactoredBatchRL

    with pytest.raises(ModelFileError, match="needs the DBN.*learn-dbn"):
        FactoredBatchRL(model)
    with pytest.warns(ConsistencyWarning, match="declares no DBN"):
        report = check_consistency(model, data)
    assert report.suggestions == [] and report.dbn_violations == []
    assert all(c.verdict in ("no DBN", "context changes", "inconsistent") for c in report)
    assert report.to_dict()["abstractions"]["cell"]["structurally_consistent"] is None
    assert "learn-dbn" in report.to_markdown()
    code, out, _ = _cli(capsys, "check", DATA / "frozen_lake.toml")
    assert code == 0 and "no DBN" in out and "learn-dbn" in out
    # solve and imitation need no DBN
    path = data.save(tmp_path / "lake.npz")
    code, out, err = _cli(
        capsys,
        "solve",
        DATA / "frozen_lake.toml",
        "--data",
        path,
        "--abstraction",
        "cell",
        "-o",
        tmp_path / "cell.npz",
    )
    assert code == 0, err
    from factored_reco import RecoAgent

    agent = RecoAgent(model, data, abstractions="safe")  # nothing is safe without a DBN
    assert agent.fallback_ and agent.abstractions_ == [model.variable_names]
    assert 0 <= agent.act(data.states[0]) < model.n_actions  # a state of the data: imitation
    from factored_reco.experiments.tabular import TabularConfig

    cfg = TabularConfig(model=str(DATA / "frozen_lake.toml")).validate()
    assert "factored_batch_rl" not in cfg.agents and "imitation" in cfg.agents
    with pytest.raises(ModelFileError, match="agent 'factored_batch_rl' needs the DBN"):
        TabularConfig(
            model=str(DATA / "frozen_lake.toml"), agents=("factored_batch_rl",)
        ).validate()


def test_held_out_frozen_lake_whole_pipeline(tmp_path, capsys):
    """FrozenLake-v1 (slippery), a model file without a DBN: learn it, compare with the
    structure worked out by hand and with gymnasium's P table, then check, solve, experiment."""
    bare, declared = DATA / "frozen_lake.toml", load_model(DATA / "frozen_lake_declared.toml")
    env = gym.make("FrozenLake-v1")
    desc = env.unwrapped.desc.ravel()
    live = [i for i in range(16) if desc[i] in (b"S", b"F")]
    _assert_equals_truth(declared, true_dbn(declared, env.unwrapped.P, live))
    expert, explore = tmp_path / "expert.npz", tmp_path / "explore.npz"
    assert _cli(capsys, "collect", bare, "--trajectories", "200", "-o", expert)[0] == 0
    assert (
        _cli(
            capsys,
            "collect",
            bare,
            "--trajectories",
            "600",
            "--seed",
            "1",
            "--start",
            "uniform",
            "--epsilon",
            "1",
            "-o",
            explore,
        )[0]
        == 0
    )
    learned_path = tmp_path / "learned.toml"
    code, out, err = _cli(
        capsys, "learn-dbn", bare, "--data", expert, "--explore", explore, "-o", learned_path
    )
    assert code == 0, err
    learned = load_model(learned_path)
    assert dbn_differences(learned.dbn, declared.dbn) == []
    assert "failure: learned from the default rule" in learned_path.read_text()
    code, out, _ = _cli(
        capsys, "check", learned_path, "--data", expert, "--explore", explore, "--format", "json"
    )
    report = json.loads(out)
    assert code == 0 and report["safe_abstractions"] == ["cell"]
    assert report["abstractions"]["row"]["structurally_consistent"] is True
    assert report["abstractions"]["row"]["context_violations"]  # a slip changes the column
    code, out, _ = _cli(
        capsys,
        "solve",
        learned_path,
        "--data",
        expert,
        "--abstraction",
        "cell",
        "-o",
        tmp_path / "rec.npz",
    )
    assert code == 0
    code, out, err = _cli(
        capsys,
        "experiment",
        learned_path,
        "--trials",
        "1",
        "--trajectories",
        "2",
        "--episodes",
        "5",
        "--no-progress",
        "--out",
        tmp_path / "exp",
    )
    assert code == 0, err
    rows = (tmp_path / "exp" / "results.csv").read_text().splitlines()
    assert any(r.startswith("factored_batch_rl,") for r in rows)
    assert any(r.startswith("reco_cell,") for r in rows)


def test_learn_dbn_refuses_an_output_path_before_any_work(tmp_path, capsys, taxi_expert):
    expert = taxi_expert.save(tmp_path / "expert.npz")
    (tmp_path / "folder").mkdir()
    code, out, err = _cli(capsys, "learn-dbn", "taxi", "--data", expert, "-o", tmp_path / "folder")
    assert code == 2 and "is a directory" in err and out == "" and err.count("\n") == 1


def test_learn_dbn_to_stdout(tmp_path, capsys, taxi_expert):
    expert = taxi_expert.save(tmp_path / "expert.npz")
    code, out, err = _cli(capsys, "learn-dbn", "taxi", "--data", expert, "-o", "-")
    assert code == 0 and out.startswith("# Learned by factored-reco learn-dbn")
    assert tomllib.loads(out)["model"]["name"] == "taxi"
    assert "wrote the model file to standard output" in err


def test_learned_edges_report_a_monte_carlo_floor_as_a_bound(tmp_path):
    """The same rule as the consistency report: a p-value no Monte Carlo table reached is ``p <= 1/N``."""
    from tests.test_consistency import sticky_data

    model, data = sticky_data(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        learned = learn_dbn(model, data)
    (edge,) = [e for e in learned.to_dict()["edges"] if (e["node"], e["parent"]) == ("a", "b")]
    assert edge["status"] == "learned" and edge["test"] == "monte-carlo"
    assert edge["p_value_is_bound"] is True
    n = round(1 / edge["p_value"])
    assert f"p <= 1/{n} (Bonferroni-adjusted <= " in edge["reason"]
    assert not any(
        e["p_value_is_bound"] for e in learned.to_dict()["edges"] if e["test"] in ("chi2", "none")
    )


# -------------------------------------------- defaults that fit exploration data

LAKE8 = """\
[model]
name = "lake8"
env = "FrozenLake-v1"
env_kwargs = { map_name = "8x8", is_slippery = false }

[variables]
row = { size = 8 }
col = { size = 8 }

[actions]
names = ["left", "down", "right", "up"]
"""


def _live_truth(model, env):
    """The true DBN of the variables (brute force over gymnasium's P) on the cells an episode can be in."""
    desc = env.unwrapped.desc.ravel()
    live = [i for i in range(len(desc)) if desc[i] in (b"S", b"F")]
    nodes = list(range(model.n_variables)) + ["reward", "terminal", "failure"]
    return true_dbn(model, env.unwrapped.P, live, nodes=nodes)


def test_random_exploration_from_reset_recovers_every_parent_set_by_default(tmp_path):
    """The bug this guards: min_coverage=1 left edges untestable after thousands of random
    episodes on FrozenLake 8x8, because a few rarely visited cells near the goal had not
    been tried under every action. Coverage counts the data's states: those few do not."""
    path = tmp_path / "lake8.toml"
    path.write_text(LAKE8)
    model = load_model(path)
    truth = _live_truth(model, gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False))
    expert = collect(model, 20, seed=0)
    explore = collect(model, 2000, seed=1, epsilon=1.0, max_steps=100)  # from gymnasium's reset
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        learned = learn_dbn(model, expert, explore)
        strict = learn_dbn(model, expert, explore, min_coverage=1.0)
    assert learned.untestable == [] and learned.settings["min_coverage"] == 0.99
    for (action, node), parents in truth.items():  # every variable, the reward and both ends
        got = (
            learned.dbn.end_parents(node, action)
            if node in ("reward", "terminal", "failure")
            else learned.dbn.parents(node, action)
        )
        assert set(got) == set(parents), (action, node)
    assert strict.untestable  # every configuration tried: more than random walks give
    untested = [e for e in learned.edges if e.status == "rejected" and e.untried]
    assert untested, "the run leaves some cells untried: the report must name them"
    for e in untested:
        assert e.coverage >= 0.99 and e.untried[0] in e.reason
        assert e.untried[0].startswith("row=") and ", col=" in e.untried[0]
    assert "rejected edges tested without some states of the data" in learned.summary()


CLIFF_BARE = """\
[model]
name = "cliff"
env = "CliffWalking-v1"

[variables]
row = { size = 4 }
col = { size = 12 }

[actions]
names = ["up", "right", "down", "left"]
"""


def test_a_cell_the_data_visits_often_but_never_tries_keeps_its_edge(tmp_path):
    """Coverage by visits, not by configurations: the expert never steps right from the start
    cell (the cliff), which the data visits in every episode; the one untried configuration is
    where col' under right depends on row, so the edge must stay untestable (kept), never
    rejected, as a share of configurations (36 of 37 tried) would have it."""
    path = tmp_path / "cliff.toml"
    path.write_text(CLIFF_BARE)
    model = load_model(path)
    expert = collect(model, 100, seed=0)
    explore = collect(model, 250, seed=1, start="uniform", epsilon=0.1, max_steps=50)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        learned = learn_dbn(model, expert, explore)
    e = learned.edge("right", "col", "row")
    assert e.status == "untestable" and e.kept
    assert e.configurations == (36, 37) and e.untried == ("row=3, col=0",)
    assert "they hold" in e.reason and "min_coverage=0.99" in e.reason
