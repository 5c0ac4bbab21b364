"""Continuous artefacts save and load without pickle; damaged or edited files give one PersistenceError.

Regression tests for a loader that unpickled: ``ContinuousReco.load`` used to unpickle
stable-baselines3's zip (a crafted file ran code). Now the PPO policy is its
``state_dict`` as plain arrays in the project's archive format, rebuilt on load.
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import numpy as np
import pytest

from factored_reco import NavigationExpert, load_model
from factored_reco.agents.persistence import META_KEY
from factored_reco.continuous.agent import ContinuousReco, DynamicContinuousReco
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.collection import collect_navigation
from factored_reco.envs.navigation import NavigationParams, sample_starts
from factored_reco.exceptions import PersistenceError


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A small Dynamic continuous RECO agent and its parts, each saved once."""
    data = collect_navigation(NavigationExpert(), 12, seed=3)
    agent = DynamicContinuousReco(
        "navigation",
        [["x", "y"], "xyv"],
        ppo_timesteps=512,
        ppo_kwargs={"n_envs": 4, "n_steps": 64, "batch_size": 64},
        imitation_epochs=40,
        transition_epochs=40,
        seed=1,
    ).fit(data)
    folder = tmp_path_factory.mktemp("continuous")
    paths = {
        "agent": agent.save(folder / "agent.npz"),
        "imitation": agent.imitation_.save(folder / "imitation.npz"),
        "transition": agent.transition_.save(folder / "transition.npz"),
        "recovery": agent.recovery_.save(folder / "recovery.npz"),
    }
    return agent, paths


LOADERS = {
    "agent": ContinuousReco.load,
    "imitation": ContinuousImitation.load,
    "transition": AbstractTransition.load,
    "recovery": PPORecovery.load,
}


def test_every_continuous_artefact_loads_without_unpickling(saved, monkeypatch):
    """No loader may unpickle: pickle and torch.load are made to raise, and every artefact still loads."""
    import torch

    def refuse(*args, **kwargs):
        raise AssertionError("a loader tried to unpickle")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    agent, paths = saved
    back = {k: LOADERS[k](p) for k, p in paths.items()}
    s = sample_starts(NavigationParams(), 200, seed=5, start="anywhere")
    a1, s1, w1 = agent.decide_details(s)
    a2, s2, w2 = back["agent"].decide_details(s)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(w1, w2)
    assert isinstance(back["agent"], DynamicContinuousReco)
    assert back["agent"].thresholds_ == agent.thresholds_
    np.testing.assert_array_equal(back["recovery"].value(s), agent.recovery_.value(s))
    np.testing.assert_array_equal(back["recovery"].act_batch(s), agent.recovery_.act_batch(s))
    np.testing.assert_array_equal(back["imitation"].logits(s), agent.imitation_.logits(s))
    np.testing.assert_array_equal(
        back["transition"].predict(s[:, :2], np.zeros(200, dtype=int)),
        agent.transition_.predict(s[:, :2], np.zeros(200, dtype=int)),
    )


def test_the_saved_agent_carries_its_model_file(saved, tmp_path):
    """A saved agent carries its model: a user's model file need not be passed again (nor be on disk)."""
    agent, paths = saved
    text = load_model("navigation").to_toml().replace('name = "navigation"', 'name = "my_nav"')
    own = tmp_path / "my_nav.toml"
    own.write_text(text)
    from factored_reco.data.collection import collect_navigation as collect

    data = collect(NavigationExpert(), 4, seed=0, model=str(own))
    mine = ContinuousReco(
        str(own),
        "xyv",
        ppo_timesteps=256,
        ppo_kwargs={"n_envs": 2, "n_steps": 64, "batch_size": 64},
        imitation_epochs=10,
        transition_epochs=10,
        seed=0,
        warn=False,
    ).fit(data)
    path = mine.save(tmp_path / "mine.npz")
    own.unlink()
    back = ContinuousReco.load(path)
    assert back.model.name == "my_nav" and back.model.content_hash == mine.model.content_hash
    with pytest.raises(
        PersistenceError, match="saved for model 'my_nav'.*not for model 'navigation'"
    ):
        ContinuousReco.load(path, "navigation")


def _members(path) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
    return meta, arrays


def _rewrite(path, out, meta, arrays) -> None:
    """Write members as they are (no checksum recomputed, no validation): an edited file."""
    with zipfile.ZipFile(out, "w") as zf:
        for key, arr in {
            META_KEY: np.frombuffer(json.dumps(meta).encode(), np.uint8),
            **arrays,
        }.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            zf.writestr(f"{key}.npy", buf.getvalue())


def _kind_meta(meta):
    return meta[meta["kind"]]


def _first(arrays, suffix):
    return next(k for k in sorted(arrays) if k.endswith(suffix))


EDITS = {
    "hidden_changed": lambda m, a: (
        _kind_meta(m).update(hidden=7)
        if "hidden" in _kind_meta(m)
        else _kind_meta(m)["imitation"].update(hidden=7)
        if "imitation" in _kind_meta(m)
        else _kind_meta(m)["params"].update(net_arch=[7])
    ),
    "nan_weight": lambda m, a: a[
        _first(a, "w1" if any(k.endswith("w1") for k in a) else "policy0")
    ].__setitem__((0, 0), np.nan),
    "array_dropped": lambda m, a: a.pop(
        _first(a, "b1" if any(k.endswith("b1") for k in a) else "policy1")
    ),
    "array_reshaped": lambda m, a: a.__setitem__(_first(a, "lows"), np.zeros(3)),
    "ints_for_floats": lambda m, a: a.__setitem__(
        _first(a, "highs"), np.ones(len(a[_first(a, "highs")]), dtype=np.int64)
    ),
    "kind_changed": lambda m, a: m.update(kind="something_else"),
    "meta_not_table": lambda m, a: m.update({m["kind"]: [1, 2]}),
}


@pytest.mark.parametrize("what", sorted(LOADERS))
@pytest.mark.parametrize("edit", sorted(EDITS))
def test_edited_artefacts_give_one_persistence_error(saved, tmp_path, what, edit):
    _, paths = saved
    meta, arrays = _members(paths[what])
    EDITS[edit](meta, arrays)
    out = tmp_path / f"{what}_{edit}.npz"
    _rewrite(paths[what], out, meta, arrays)
    with pytest.raises(PersistenceError, match=str(out).replace(".", r"\.")):
        LOADERS[what](out)


AGENT_EDITS = {
    "model_toml_edited": (
        lambda m, a: _kind_meta(m).update(
            model_toml=_kind_meta(m)["model_toml"].replace("high = 60.0", "high = 61.0", 1)
        ),
        "content hash|saved for model",
    ),
    "model_toml_broken": (
        lambda m, a: _kind_meta(m).update(model_toml="[[["),
        "stored model file is not valid",
    ),
    "unknown_param": (lambda m, a: _kind_meta(m)["params"].update(bogus=1), "unknown keys"),
    "bad_distance": (
        lambda m, a: _kind_meta(m)["params"].update(distance="cosine"),
        "unknown distance",
    ),
    "data_out_of_bounds": (
        lambda m, a: a["data.states"].__setitem__((0, 0), 1e9),
        "saved data set does not fit",
    ),
    "action_out_of_range": (
        lambda m, a: a["data.actions"].__setitem__(0, 9),
        r"data\.actions\[0\] = 9 is outside 0\.\.3",
    ),
    "parts_missing": (lambda m, a: _kind_meta(m).update(parts=[]), "one part per abstraction"),
    "state_dict_renamed": (
        lambda m, a: _kind_meta(m)["parts"][0]["recovery"]["state_dict"].reverse(),
        "do not match the policy",
    ),
    "zeta_mu_nan": (
        lambda m, a: _kind_meta(m)["thresholds"]["zeta_mu"].update({"x+y": -1.0}),
        "no positive value",
    ),
    "class_unknown": (
        lambda m, a: _kind_meta(m).update({"class": "os.system"}),
        "expected ContinuousReco or DynamicContinuousReco",
    ),
}


@pytest.mark.parametrize("edit", sorted(AGENT_EDITS))
def test_edited_agents_name_what_is_wrong(saved, tmp_path, edit):
    _, paths = saved
    meta, arrays = _members(paths["agent"])
    change, message = AGENT_EDITS[edit]
    change(meta, arrays)
    out = tmp_path / f"agent_{edit}.npz"
    _rewrite(paths["agent"], out, meta, arrays)
    with pytest.raises(PersistenceError, match=message):
        ContinuousReco.load(out)


@pytest.mark.parametrize("what", sorted(LOADERS))
def test_damaged_bytes_give_one_persistence_error(saved, tmp_path, what):
    _, paths = saved
    raw = paths[what].read_bytes()
    rng = np.random.default_rng(0)
    cases = {
        "truncated": raw[: len(raw) // 2],
        "empty": b"",
        "two_bytes": b"PK",
        "not_a_zip": b"hello world" * 10,
    }
    for i in range(8):  # flipped bytes anywhere in the file
        b = bytearray(raw)
        pos = int(rng.integers(len(b)))
        b[pos] ^= 0xFF
        cases[f"flip{i}"] = bytes(b)
    for name, blob in cases.items():
        out = tmp_path / f"{what}_{name}.npz"
        out.write_bytes(blob)
        try:
            LOADERS[what](out)
        except PersistenceError:
            continue
        # a flip in a place nothing reads (zip padding, a name) may leave a loadable file;
        # then it must still load as a valid object (no crash, no other exception)


def test_legacy_folder_and_folders_are_refused(tmp_path):
    legacy = tmp_path / "old"
    legacy.mkdir()
    (legacy / "agent.json").write_text("{}")
    (legacy / "recovery.zip").write_bytes(b"PK")
    with pytest.raises(PersistenceError, match=r"cannot be read without unpickling\); refit"):
        ContinuousReco.load(legacy)
    with pytest.raises(PersistenceError, match="no such file"):
        ContinuousReco.load(tmp_path / "missing.npz")
