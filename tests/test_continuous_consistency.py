"""Consistency of continuous abstractions, structural (DBN) and empirical (held-out residuals)."""

from __future__ import annotations

import json

import numpy as np

from factored_reco import Dataset, FactoredModel, NavigationExpert
from factored_reco.cli import main
from factored_reco.continuous.consistency import check_continuous_consistency
from factored_reco.data.collection import collect_navigation


def _model(parents_of_a):
    return FactoredModel.from_dict(
        {
            "model": {"name": "planted"},
            "variables": {v: {"low": 0.0, "high": 1.0} for v in ("a", "b", "c")},
            "actions": {"names": ["up", "down"]},
            "dbn": {"default": {"a": parents_of_a, "b": ["b"], "c": ["c"]}},
            "abstractions": {"a_only": ["a"], "ab": ["a", "b"]},
        }
    )


def _episodes(model, seed, planted: bool, n_episodes=30, steps=12):
    """a moves by the action; with ``planted``, also by the dropped context c; b and c never change."""
    rng = np.random.default_rng(seed)
    S, A, S2, E = [], [], [], []
    for e in range(n_episodes):
        s = rng.random(3)
        for _ in range(steps):
            a = int(rng.integers(2))
            nxt = s.copy()
            step = 0.04 * (1 if a == 0 else -1) + rng.normal(0, 0.01)
            if planted:
                step += 0.15 * (s[2] - 0.5)
            nxt[0] = np.clip(s[0] + step, 0.0, 1.0)
            S.append(s), A.append(a), S2.append(nxt), E.append(e)
            s = nxt
    return Dataset(model, np.array(S), np.array(A), np.array(S2), episode=np.array(E))


def test_a_planted_dependency_is_found_structurally_and_empirically():
    model = _model(["a", "c"])
    for seed in range(5):
        report = check_continuous_consistency(
            model, _episodes(model, seed, True, n_episodes=60), warn=False
        )
        chk = report["a_only"]
        assert not chk.structurally_consistent
        assert ("up", "a", "c") in chk.structural_violations
        assert not chk.empirically_consistent, seed
        assert {v["dropped_variable"] for v in chk.empirical_violations} == {"c"}
        assert all(v["effect_size"] > 0.3 for v in chk.empirical_violations)
        assert not chk.context_violations  # c never changes: only the residual test sees it


def test_an_honest_abstraction_is_not_flagged_at_a_fixed_rate():
    """Over 40 seeds at alpha = 0.01 the honest abstraction is flagged at most twice (expected: 0.4)."""
    model = _model(["a"])
    flagged = 0
    for seed in range(40):
        report = check_continuous_consistency(
            model, _episodes(model, 100 + seed, False), warn=False
        )
        chk = report["a_only"]
        assert chk.structurally_consistent
        flagged += not chk.empirically_consistent
    assert flagged <= 2, flagged


def test_navigation_xyv_is_honest_about_the_goal():
    """The goal never moves the point: dropping it is consistent on the real navigation task."""
    for seed in range(3):
        data = collect_navigation(NavigationExpert(), 30, seed=seed)
        chk = check_continuous_consistency("navigation", data, warn=False)["xyv"]
        assert chk.consistent, chk.empirical_violations
        assert chk.relevant_actions == ["north", "south", "west", "east"]


def test_cli_check_on_a_continuous_model(tmp_path, capsys):
    model = _model(["a", "c"])
    path = tmp_path / "planted.toml"
    model.save(path)
    data = _episodes(FactoredModel.from_dict(model.to_dict(), source=str(path)), 0, True)
    data.save(tmp_path / "d.npz")
    code = main(
        ["check", str(path), "--data", str(tmp_path / "d.npz"), "--format", "json", "--strict"]
    )
    assert code == 1  # --strict: a declared abstraction is inconsistent
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "continuous" and out["transitions"] == len(data)
    a = out["abstractions"]["a_only"]
    assert a["structurally_consistent"] is False and a["empirically_consistent"] is False
    assert a["empirical_violations"][0]["dropped_variable"] == "c"
    # without data the model-only check answers (structural, for any model)
    assert main(["check", str(path)]) == 0
    capsys.readouterr()
    no_data = check_continuous_consistency(model, None, warn=False)
    assert not no_data["a_only"].structurally_consistent
    assert no_data["a_only"].empirically_consistent is None
    assert "no data: the structural check only" in no_data.to_markdown()


def _ends_model(dbn):
    return FactoredModel.from_dict(
        {
            "model": {"name": "ends"},
            "variables": {v: {"low": 0.0, "high": 1.0} for v in ("a", "b", "c")},
            "actions": {"names": ["up", "down"]},
            **(
                {"dbn": {"default": {"a": ["a"], "b": ["b"], "c": ["c"]}, **dbn}}
                if dbn is not None
                else {}
            ),
            "abstractions": {"a_only": ["a"], "ab": ["a", "b"]},
        }
    )


def test_an_abstraction_dropping_a_failure_parent_is_not_safe():
    """Episode ends (SPEC "Episode ends"): consistent for transitions, unsafe when the failure needs c."""
    cases = {
        # failure depends on c: every abstraction drops it
        "failure on c": ({"terminal": ["a", "c"], "failure": ["c"]}, set(), {"a_only", "ab"}),
        # failure on a alone; the goal end (terminal) needs c, which is no failure
        "goal on c": ({"terminal": ["a", "c"], "failure": ["a"]}, {"a_only", "ab"}, set()),
        # no failure node: every end counts as a possible failure, b and c decide it
        "no failure node": ({"terminal": ["a", "b"]}, {"ab"}, {"a_only"}),
        # per action: only down fails on b
        "per action": (
            {"terminal": [], "ends": {"down": {"terminal": ["b"], "failure": ["b"]}}},
            {"ab"},
            {"a_only"},
        ),  # fmt: skip
    }
    for case, (dbn, safe, unsafe) in cases.items():
        model = _ends_model(dbn)
        for data in (None, _episodes(model, 0, False)):
            report = check_continuous_consistency(model, data, warn=False)
            assert set(report.safe) == safe and set(report.unsafe) == unsafe, case
            for name in unsafe:
                chk = report[name]
                assert chk.consistent and not chk.terminal_consistent, case
                assert chk.verdict == "unsafe ends"
                assert all(v.structural for v in chk.terminal_violations)
            d = report.to_dict()
            assert d["safe_abstractions"] == report.safe
            assert {n for n, a in d["abstractions"].items() if a["safe"]} == safe
            md = report.to_markdown()
            assert ("the failure node has parents" in md) == bool(unsafe), case
    chk = check_continuous_consistency(_ends_model({"failure": ["c"]}), None, warn=False)["a_only"]
    assert [(v.action, v.parents_outside) for v in chk.terminal_violations] == [
        ("up", ("c",)),
        ("down", ("c",)),
    ]


def test_a_continuous_model_without_a_dbn_is_never_called_safe():
    model = _ends_model(None)
    report = check_continuous_consistency(model, _episodes(model, 0, False), warn=False)
    for chk in report:
        assert not chk.safe and chk.verdict == "no DBN"
        assert chk.to_dict()["structurally_consistent"] is None
        assert chk.empirically_consistent is not None  # the data still answers
    assert report.safe == [] and "no DBN" in report.to_markdown()


def test_bundled_continuous_models_declare_their_failures_honestly():
    """Crashes depend on the motion only, the goal end on the goal: dropping the goal is safe."""
    for name, abstraction in (("navigation", "xyv"), ("continuous_taxi", "xyv")):
        report = check_continuous_consistency(name, None, warn=False)
        assert report[abstraction].terminal_consistent, name
        # the goal end is no failure, but it does depend on the goal: declared so
        dbn = report.model.dbn
        assert set(dbn.end_parents("terminal", "north")) > set(
            report.model.abstraction(abstraction)
        )


def test_the_unsafe_warning_names_the_failure_parents():
    import pytest

    from factored_reco.consistency import ConsistencyWarning

    model = _ends_model({"terminal": ["a", "b"]})
    with pytest.warns(ConsistencyWarning, match="'a_only' .* is not safe: the failure node under up "
                      r"has parents b, which it drops \(no failure parents declared"):  # fmt: skip
        check_continuous_consistency(model, _episodes(model, 0, False))


# ------------------------------------------------------------- no verdict without power


def _pair_model():
    """``a`` and a second variable ``c``; the abstraction ``a`` drops ``c``, a declared parent."""
    return FactoredModel.from_dict(
        {
            "model": {"name": "pair"},
            "variables": {v: {"low": 0.0, "high": 1.0} for v in ("a", "c")},
            "actions": {"names": ["up", "down"]},
            "dbn": {"default": {"a": ["a", "c"], "c": ["c"]}},
            "abstractions": {"a": ["a"]},
        }
    )


def _follower_data(model, seed, *, follows: bool, n_episodes=30, steps=12):
    """``a`` moves by the action and by ``c``; ``c`` follows ``a`` (the data cannot separate
    them) or stays at a value drawn on its own."""
    rng = np.random.default_rng(seed)
    S, A, S2, E = [], [], [], []
    for e in range(n_episodes):
        s = rng.random(2)
        if follows:
            s[1] = s[0]
        for _ in range(steps):
            a = int(rng.integers(2))
            nxt = s.copy()
            step = 0.04 * (1 if a == 0 else -1) + rng.normal(0, 0.01) + 0.15 * (s[1] - 0.5)
            nxt[0] = np.clip(s[0] + step, 0.0, 1.0)
            if follows:
                nxt[1] = nxt[0]
            S.append(s), A.append(a), S2.append(nxt), E.append(e)
            s = nxt
    return Dataset(model, np.array(S), np.array(A), np.array(S2), episode=np.array(E))


def test_a_dropped_variable_the_kept_ones_predict_gives_no_verdict():
    """The residual test called an abstraction empirically consistent where the expert made the
    dropped variable a function of the kept one (p = 1: the data cannot separate them). Such a
    test gives no verdict, with the R² in the note, in the JSON and in the summary line; where
    the dropped variable varies on its own the same dependence is a violation."""
    model = _pair_model()
    for seed in range(3):
        data = _follower_data(model, seed, follows=True)
        chk = check_continuous_consistency(model, data, warn=False)["a"]
        assert chk.empirically_consistent is None, seed
        assert chk.tests_without_verdict == len(chk.empirical_tests) == 2
        for t in chk.empirical_tests:
            assert t["verdict"] == "no verdict" and t["dropped_r2"]["c"] > 0.95
            assert "predicted by the kept ones in this data (c: R² = " in t["note"]
        separable = _follower_data(model, seed, follows=False, n_episodes=60)
        chk = check_continuous_consistency(model, separable, warn=False)["a"]
        assert chk.empirically_consistent is False and chk.tests_without_verdict == 0
    report = check_continuous_consistency(model, data, warn=False)
    d = report.to_dict()["abstractions"]["a"]
    assert d["empirically_consistent"] is None and d["tests_without_verdict"] == d["tests"] == 2
    assert "| a | a | up, down | **no** | no verdict (2 tests) |" in report.to_markdown()
    # the structural verdict still decides: c is a declared parent of a, so {a} is unsafe
    assert not report["a"].consistent and not report["a"].safe


def test_too_few_transitions_give_no_verdict():
    model = _model(["a"])
    data = _episodes(model, 0, False, n_episodes=8, steps=4)
    chk = check_continuous_consistency(model, data, warn=False, min_transitions=50)["a_only"]
    assert [t["note"] for t in chk.empirical_tests] == ["fewer than 50 transitions: no verdict"] * 2
    assert chk.empirically_consistent is None and chk.structurally_consistent


def test_acrobot_with_link_two_held_in_line_gives_no_verdict_for_link_one():
    """gymnasium's Acrobot-v1 with an expert that holds link 2 in line with link 1: the
    abstraction keeping link 1 only was reported consistent (held-out error lower without
    link 2 than with it, p = 1). The data cannot separate the links: no verdict."""
    from factored_reco.continuous.collect import collect_continuous

    names = ["cos1", "sin1", "cos2", "sin2", "w1", "w2"]
    bounds = [1.0, 1.0, 1.0, 1.0, 4 * np.pi, 9 * np.pi]
    model = FactoredModel.from_dict(
        {
            "model": {"name": "acrobot", "env": "Acrobot-v1"},
            "variables": {n: {"low": -b, "high": b} for n, b in zip(names, bounds)},
            "actions": {"names": ["neg", "zero", "pos"]},
            "dbn": {"default": {n: list(names) for n in names}},
            "abstractions": {"link1": ["cos1", "sin1", "w1"]},
        }
    )

    def in_line(s):  # a PD law on link 2's angle, nudged by link 1's velocity
        u = -8.0 * np.arctan2(s[3], s[2]) - s[5] + 0.5 * np.sign(s[4])
        return 2 if u > 0.3 else 0 if u < -0.3 else 1

    data, _ = collect_continuous(model, in_line, 8, seed=0)
    chk = check_continuous_consistency(model, data, warn=False)["link1"]
    assert chk.empirically_consistent is None and chk.tests_without_verdict == len(
        chk.empirical_tests
    )
    assert all(t["dropped_r2"]["w2"] > 0.95 for t in chk.empirical_tests)
