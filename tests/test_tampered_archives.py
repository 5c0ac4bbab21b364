"""Saved solutions and agents that were edited or damaged: an invariant or the content
checksum refuses them with a ``PersistenceError``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from factored_reco.agents.persistence import (
    META_KEY,
    content_checksum,
    load_agent,
    load_solution,
    read_metadata,
)
from factored_reco.exceptions import (
    PersistenceError,
)


def _rewrite(
    path: Path, out: Path, *, meta=None, arrays=None, sign: bool = True, raw_meta=None
) -> Path:
    """A copy of a saved file with metadata or arrays changed; ``sign``: recompute the checksum
    (so that the invariants, not the checksum, must catch the change)."""
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    stored = json.loads(content.pop(META_KEY).tobytes())
    m = stored if meta is None else meta
    content.update(arrays or {})
    if sign:
        m["checksum"]["digest"] = content_checksum(m, content)
    text = raw_meta if raw_meta is not None else json.dumps(m).encode()
    content[META_KEY] = np.frombuffer(text, dtype=np.uint8)
    np.savez(out, **content)
    return out


@pytest.fixture
def saved(saved_archives):
    """A solution (BFS), a value-iteration solution and an agent, saved (conftest)."""
    return saved_archives


def _tampered_solution_cases(saved):
    sol = saved["solution"]
    values = sol.values.copy()
    values[3, 4] = np.nan
    above = sol.values.copy()
    above[0, 0] = 1.5
    probs = np.load(saved["vi"])["transition_prob"].copy()
    probs[0] *= 0.5  # a row that no longer sums to 1
    policy = sol.policy_table.copy()
    r, c = np.argwhere(sol.distance > 1)[0]
    policy[r, c] = (policy[r, c] + 1) % 6
    meta = read_metadata(saved["sol"])
    gamma5 = json.loads(json.dumps(meta))
    gamma5["solution"]["gamma"] = 5
    gamma_nan = json.loads(json.dumps(meta))
    gamma_nan["solution"]["gamma"] = float("nan")
    other = json.loads(json.dumps(meta))
    other["solution"]["variables"] = ["y", "x", "passenger"]
    return [
        (
            "values-nan",
            "sol",
            {"arrays": {"values": values}},
            r"values\[3, 4\] = nan is not a value in \[0, 1\]",
        ),
        (
            "values-above-1",
            "sol",
            {"arrays": {"values": above}},
            r"values\[0, 0\] = 1\.5 is not a value in \[0, 1\]",
        ),
        (
            "rows-not-summing-to-1",
            "vi",
            {"arrays": {"transition_prob": probs}},
            r"transition_\* are not the maximum-likelihood transitions",
        ),
        (
            "gamma-5",
            "sol",
            {"meta": gamma5},
            r"solution\.gamma = 5 is not a finite number in \(0\.0, 1\.0\)",
        ),
        ("gamma-nan", "sol", {"meta": gamma_nan}, r"solution\.gamma = nan is not a finite number"),
        (
            "abstraction-disagrees",
            "sol",
            {"meta": other},
            r"array 'values' has shape \(25, 20\); the model needs \(125, 4\)",
        ),
        (
            "policy-entry",
            "sol",
            {"arrays": {"policy_table": policy}},
            r"policy_table\[\d+, \d+\] = \d does not move one step closer to S_D",
        ),
    ]


def test_tampered_archives_break_an_invariant_even_when_re_signed(saved, tmp_path):
    """damaged files loaded silently with values NaN or above 1, transition rows
    not summing to 1, gamma 5 or NaN, abstractions disagreeing with the stored solutions and
    a changed policy entry. Each is a PersistenceError naming what is wrong, even with a
    recomputed checksum."""
    for name, which, change, message in _tampered_solution_cases(saved):
        out = tmp_path / f"{name}.npz"
        meta = change.get("meta")
        if meta is not None:
            meta = json.loads(json.dumps(meta))
        _rewrite(saved[which], out, meta=meta, arrays=change.get("arrays"))
        with pytest.raises(PersistenceError, match=message):
            load_solution(out, "taxi_rainy" if which == "vi" else "taxi")


def test_tampered_archives_checksum_catches_any_other_change(saved, tmp_path):
    """a change that breaks no invariant (a policy entry swapped for another one
    step closer, a metadata field) is caught by the content checksum."""
    sol = saved["solution"]
    mdp = sol.mdp
    # find a pair with two actions one step closer: swapping them keeps every invariant
    policy = sol.policy_table.copy()
    from factored_reco.recovery.solve import _deterministic_successors

    succ = _deterministic_successors(mdp.transitions, mdp.n_abstract)
    swapped = False
    for r, c in np.argwhere(sol.distance > 0):
        for a in range(6):
            nxt = succ[a, r]
            if (
                a != policy[r, c]
                and nxt < mdp.n_abstract
                and sol.distance[nxt, c] == sol.distance[r, c] - 1
            ):
                policy[r, c] = a
                swapped = True
                break
        if swapped:
            break
    assert swapped
    _rewrite(saved["sol"], tmp_path / "resigned.npz", arrays={"policy_table": policy})
    load_solution(tmp_path / "resigned.npz", "taxi")  # every invariant holds
    _rewrite(saved["sol"], tmp_path / "swap.npz", arrays={"policy_table": policy}, sign=False)
    with pytest.raises(
        PersistenceError, match=r"swap\.npz: content checksum mismatch .*changed or damaged"
    ):
        load_solution(tmp_path / "swap.npz", "taxi")
    meta = read_metadata(saved["agent"])
    meta["library_version"] = "9.9"
    _rewrite(saved["agent"], tmp_path / "meta.npz", meta=meta, sign=False)
    with pytest.raises(PersistenceError, match="content checksum mismatch"):
        load_agent(tmp_path / "meta.npz", "taxi")


def test_tampered_archives_agents(saved, tmp_path, taxi_data):
    """Agents: solutions that are not the agent's abstractions, a solution of
    another data set, and damaged bytes (zlib.error, AttributeError, RecursionError ...)."""
    meta = read_metadata(saved["agent"])
    m = json.loads(json.dumps(meta))
    m["agent"]["abstractions"] = [["y"], ["y", "x"], ["y", "x", "destination"]]
    _rewrite(saved["agent"], tmp_path / "abs.npz", meta=m)
    with pytest.raises(
        PersistenceError, match=r"the solutions are for .* but the agent's abstractions"
    ):
        load_agent(tmp_path / "abs.npz", "taxi")
    # a solution relabelled to other variables of the same sizes is consistent in itself, but
    # not with the agent's data set
    m = json.loads(json.dumps(meta))
    i = [s["variables"] for s in m["solutions"]].index(["y", "x"])
    m["solutions"][i]["variables"] = ["y", "passenger"]
    m["agent"]["abstractions"] = [s["variables"] for s in m["solutions"]]
    _rewrite(saved["agent"], tmp_path / "relabel.npz", meta=m)
    with pytest.raises(
        PersistenceError, match=rf"solution{i}\.abstract_states does not match the saved data set"
    ):
        load_agent(tmp_path / "relabel.npz", "taxi")
    with np.load(saved["agent"]) as npz:
        states = npz["data.states"].copy()
    states[0, 3] = (states[0, 3] + 1) % 4
    _rewrite(saved["agent"], tmp_path / "data.npz", arrays={"data.states": states})
    with pytest.raises(
        PersistenceError, match="does not match the saved data set|imitation.action_counts"
    ):
        load_agent(tmp_path / "data.npz", "taxi")
    good = Path(saved["agent"]).read_bytes()
    for i, spot in enumerate((200, len(good) // 2, len(good) - 400)):
        bad = bytearray(good)
        bad[spot : spot + 16] = bytes(16)
        (tmp_path / f"bytes{i}.npz").write_bytes(bytes(bad))
        with pytest.raises(PersistenceError):
            load_agent(tmp_path / f"bytes{i}.npz", "taxi")
    deep = json.loads(json.dumps(meta))
    deep["agent"]["abstractions"] = "DEEP"
    raw = json.dumps(deep).replace('"DEEP"', "[" * 3000 + "]" * 3000).encode()
    _rewrite(saved["agent"], tmp_path / "deep.npz", sign=False, raw_meta=raw)
    with pytest.raises(PersistenceError):
        load_agent(tmp_path / "deep.npz", "taxi")


def test_tampered_archives_version_1_files_still_load(saved, tmp_path):
    """Format 2 added the checksum; a version-1 file (no checksum) loads with every invariant
    checked."""
    meta = read_metadata(saved["sol"])
    del meta["checksum"]
    meta["format_version"] = 1
    _rewrite(saved["sol"], tmp_path / "v1.npz", meta=meta, sign=False)
    again = load_solution(tmp_path / "v1.npz", "taxi")
    assert np.array_equal(again.values, saved["solution"].values)
    meta["format_version"] = 2
    _rewrite(saved["sol"], tmp_path / "v2.npz", meta=meta, sign=False)
    with pytest.raises(PersistenceError, match="has no sha256 content checksum"):
        load_solution(tmp_path / "v2.npz", "taxi")
