"""Issue 16 item 2: consistency of continuous abstractions, structural (DBN) and empirical (held-out residuals)."""

from __future__ import annotations

import json

import numpy as np

from factored_reco import Dataset, FactoredModel, NavigationExpert
from factored_reco.cli import main
from factored_reco.collection import collect_navigation
from factored_reco.continuous.consistency import check_continuous_consistency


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
