"""Saving and loading recovery solutions and fitted agents (factored_reco.agents.persistence)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from factored_reco import (
    Dataset,
    DynamicReco,
    FactoredModel,
    ImitationPolicy,
    RecoAgent,
    RecoveryMDP,
    load_model,
)
from factored_reco.agents.persistence import (
    FORMAT_VERSION,
    META_KEY,
    load_agent,
    load_solution,
    read_metadata,
    save_agent,
    save_solution,
)
from factored_reco.cli import main
from factored_reco.exceptions import NotFittedError, PersistenceError

ROOT = Path(__file__).resolve().parent.parent


def _same_solution(a, b) -> None:
    assert a.mdp.variables == b.mdp.variables
    assert a.gamma == b.gamma and a.method == b.method
    assert a.iterations == b.iterations and a.residual == b.residual
    for name in ("values", "distance", "policy_table"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert np.array_equal(a.mdp.goal, b.mdp.goal)
    assert a.mdp.deterministic == b.mdp.deterministic
    assert np.array_equal(a.mdp.expert_counts, b.mdp.expert_counts)
    assert a.mdp.relevant_actions() == b.mdp.relevant_actions()
    for P, Q in zip(a.mdp.transitions, b.mdp.transitions, strict=True):
        assert (P != Q).nnz == 0 and P.shape == Q.shape
    states = a.mdp.index.space.all_states()
    assert np.array_equal(a.value(states), b.value(states))
    assert np.array_equal(a.policy(states), b.policy(states))
    assert np.array_equal(a.recoverable(states), b.recoverable(states))


def _rewrite(path: Path, out: Path, *, meta=None, arrays=None, drop=()) -> None:
    """Copy a saved file with its metadata or arrays changed (to build corrupt files)."""
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files if k not in drop}
    if meta is not None:
        content[META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    content.update(arrays or {})
    np.savez(out, **content)


@pytest.fixture(scope="module")
def taxi_solution(taxi_model, taxi_data):
    return RecoveryMDP.build(taxi_model, taxi_data, "xy").solve(0.95)


# ------------------------------------------------------------------ solutions


@pytest.mark.parametrize("abstraction", ["y", "xy", "xyp"])
@pytest.mark.parametrize("which", ["taxi", "rainy"])
def test_solution_round_trip(which, abstraction, request, tmp_path):
    model = request.getfixturevalue(f"{which}_model")
    data = request.getfixturevalue(f"{which}_data")
    sol = RecoveryMDP.build(model, data, abstraction).solve(0.9)
    if which == "rainy":
        assert sol.method == "vi" and not sol.mdp.deterministic
    path = save_solution(sol, tmp_path / "sol.npz")
    _same_solution(sol, load_solution(path, model))


def test_solution_round_trip_vi_on_deterministic_data(taxi_model, taxi_data, tmp_path):
    sol = RecoveryMDP.build(taxi_model, taxi_data, "xyp").solve(0.95, method="vi")
    _same_solution(sol, load_solution(save_solution(sol, tmp_path / "s.npz"), taxi_model))


def test_file_is_numeric_npz_with_json_metadata(taxi_solution, taxi_model, tmp_path):
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    with np.load(path, allow_pickle=False) as npz:
        assert META_KEY in npz.files
        assert all(not npz[k].dtype.hasobject for k in npz.files)
        meta = json.loads(npz[META_KEY].tobytes().decode("utf-8"))
    assert meta == read_metadata(path)
    assert meta["format"] == "factored_reco" and meta["format_version"] == FORMAT_VERSION
    assert meta["kind"] == "recovery_solution"
    assert meta["model"]["content_hash"] == taxi_model.content_hash
    assert meta["solution"]["variables"] == ["y", "x"]


def test_saving_is_reproducible(taxi_solution, tmp_path):
    """The same solution gives the same bytes (fixed zip time stamps, sorted JSON)."""
    a = save_solution(taxi_solution, tmp_path / "a.npz").read_bytes()
    b = save_solution(taxi_solution, tmp_path / "b.npz").read_bytes()
    assert a == b


def test_write_is_atomic(taxi_solution, tmp_path, monkeypatch):
    """A failed save leaves the previous file intact and no temporary file behind."""
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    before = path.read_bytes()
    calls = {"n": 0}
    real = np.lib.format.write_array

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", failing)
    with pytest.raises(OSError, match="disk full"):
        save_solution(taxi_solution, path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]


# --------------------------------------------------------------------- agents


def test_agent_acts_identically_after_loading(taxi_model, taxi_data, tmp_path):
    """Same seed, same actions: the loaded agent continues the original's random stream."""
    agent = RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=7)
    path = save_agent(agent, tmp_path / "agent.npz")
    loaded = load_agent(path, taxi_model)
    fresh = RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=7)
    assert type(loaded) is RecoAgent
    states = np.tile(taxi_model_states(taxi_model), (3, 1))
    for _ in range(3):
        a, b, c = agent.act_batch(states), loaded.act_batch(states), fresh.act_batch(states)
        assert np.array_equal(a, b) and np.array_equal(a, c)
    assert loaded.source_names == agent.source_names
    assert [s.mdp.variables for s in loaded.solutions_] == [
        s.mdp.variables for s in agent.solutions_
    ]
    for s, t in zip(agent.solutions_, loaded.solutions_, strict=True):
        _same_solution(s, t)
    assert np.array_equal(
        loaded.imitation_.data_.action_counts, agent.imitation_.data_.action_counts
    )
    assert (loaded.gamma, loaded.greedy, loaded.method, loaded.seed) == (0.95, False, "auto", 7)


def taxi_model_states(model) -> np.ndarray:
    from factored_reco.model.space import FactoredSpace

    return FactoredSpace(model.sizes).all_states()


def test_agent_saved_mid_stream(taxi_model, taxi_data, tmp_path):
    """An agent that has already sampled actions is restored with its current random state."""
    rng = np.random.default_rng(3)  # a Generator, not an int: the state is what is saved
    agent = DynamicReco(taxi_model, taxi_data, seed=rng)
    states = taxi_model_states(taxi_model)
    agent.act_batch(states)
    loaded = load_agent(save_agent(agent, tmp_path / "a.npz"), taxi_model)
    assert type(loaded) is DynamicReco and loaded.seed is None
    for _ in range(2):
        assert np.array_equal(agent.act_batch(states), loaded.act_batch(states))
        assert np.array_equal(agent.decide_batch(states)[1], loaded.decide_batch(states)[1])


def test_stochastic_agent_round_trip(rainy_model, rainy_data, tmp_path):
    agent = RecoAgent(rainy_model, rainy_data, greedy=True)
    loaded = load_agent(save_agent(agent, tmp_path / "a.npz"), "taxi_rainy")
    states = taxi_model_states(rainy_model)
    assert np.array_equal(agent.act_batch(states), loaded.act_batch(states))
    assert loaded.greedy and loaded.imitation_.greedy


def test_imitation_policy_round_trip(taxi_data, taxi_model, tmp_path):
    pi = ImitationPolicy(seed=11).fit(taxi_data)
    loaded = load_agent(save_agent(pi, tmp_path / "pi.npz"), taxi_model)
    assert type(loaded) is ImitationPolicy and loaded.seed == 11
    states = np.repeat(taxi_data.states[:50], 20, axis=0)
    assert np.array_equal(pi.act_batch(states), loaded.act_batch(states))
    assert np.array_equal(loaded.data_.states, taxi_data.states)
    assert np.array_equal(loaded.data_.episode, taxi_data.episode)
    assert np.array_equal(loaded.data_.rewards, taxi_data.rewards)
    assert read_metadata(tmp_path / "pi.npz")["kind"] == "imitation_policy"


def test_save_agent_refuses_unfitted_and_unknown(taxi_model, taxi_solution, tmp_path):
    with pytest.raises(NotFittedError, match="not fitted yet"):
        save_agent(RecoAgent(taxi_model, abstractions=["xy"]), tmp_path / "a.npz")
    with pytest.raises(
        PersistenceError,
        match="save_agent can save RecoAgent, DynamicReco and ImitationPolicy; got RecoverySolution",
    ):
        save_agent(taxi_solution, tmp_path / "a.npz")
    with pytest.raises(
        PersistenceError, match="save_solution needs a RecoverySolution; got RecoAgent"
    ):
        save_solution(RecoAgent(taxi_model, abstractions=["xy"]), tmp_path / "a.npz")
    assert not (tmp_path / "a.npz").exists()


# -------------------------------------------------------------------- refusals


def test_other_model_is_refused(taxi_solution, taxi_model, rainy_model, tmp_path):
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    assert rainy_model.content_hash != taxi_model.content_hash
    with pytest.raises(
        PersistenceError,
        match=r"s\.npz: saved for model 'taxi' \(content hash [0-9a-f]{12}, .*\), "
        r"not for model 'taxi_rainy' .*; load it with the model it was saved with",
    ):
        load_solution(path, rainy_model)
    # same name, one more abstraction: another content, another hash
    doc = taxi_model.to_dict()
    doc["abstractions"]["x_only"] = ["x"]
    edited = FactoredModel.from_dict(doc, source="edited.toml")
    with pytest.raises(
        PersistenceError, match="saved for model 'taxi'.*not for model 'taxi' .*edited.toml"
    ):
        load_solution(path, edited)


def test_model_file_comments_do_not_change_the_hash(taxi_solution, taxi_model, tmp_path):
    """The hash is of the model's content (canonical TOML), not of its formatting."""
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    copy = tmp_path / "taxi_copy.toml"
    copy.write_text("# a comment\n" + taxi_model.to_toml().replace("\n", "\n\n"))
    _same_solution(taxi_solution, load_solution(path, copy))


def test_wrong_kind_is_refused(taxi_model, taxi_data, taxi_solution, tmp_path):
    sol_path = save_solution(taxi_solution, tmp_path / "s.npz")
    agent_path = save_agent(
        RecoAgent(taxi_model, taxi_data, abstractions=["xy"]), tmp_path / "a.npz"
    )
    with pytest.raises(
        PersistenceError,
        match=r"a\.npz: holds a RECO agent \(load it with load_agent\), not a recovery solution",
    ):
        load_solution(agent_path, taxi_model)
    with pytest.raises(
        PersistenceError,
        match=r"s\.npz: holds a recovery solution \(load it with load_solution\), not a RECO agent or an imitation policy",
    ):
        load_agent(sol_path, taxi_model)


def test_newer_format_is_refused(taxi_solution, tmp_path):
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    meta = read_metadata(path)
    meta["format_version"] = FORMAT_VERSION + 1
    _rewrite(path, tmp_path / "new.npz", meta=meta)
    with pytest.raises(
        PersistenceError,
        match=rf"new\.npz: written in format version {FORMAT_VERSION + 1}, newer than .*upgrade factored_reco",
    ):
        load_solution(tmp_path / "new.npz", "taxi")
    meta["format_version"] = "1"
    _rewrite(path, tmp_path / "bad.npz", meta=meta)
    with pytest.raises(
        PersistenceError, match=r"format_version must be a positive integer; got '1'"
    ):
        load_solution(tmp_path / "bad.npz", "taxi")


def test_files_that_are_not_saves(taxi_data, taxi_solution, tmp_path):
    with pytest.raises(PersistenceError, match=r"missing\.npz: no such file"):
        load_solution(tmp_path / "missing.npz", "taxi")
    data_path = taxi_data.save(tmp_path / "data.npz")
    with pytest.raises(
        PersistenceError,
        match=r"data\.npz: has no __meta__ array, so it was not written by factored_reco \(arrays: actions, episode, ",
    ):
        load_solution(data_path, "taxi")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(
        PersistenceError,
        match=r"text\.npz: not a file saved by factored_reco \(expected an \.npz zip archive",
    ):
        load_agent(tmp_path / "text.npz", "taxi")
    good = save_solution(taxi_solution, tmp_path / "s.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(
        PersistenceError, match=r"cut\.npz: not a readable \.npz file \(damaged zip archive"
    ):
        load_solution(tmp_path / "cut.npz", "taxi")
    buf = io.BytesIO()
    np.savez(buf, **{META_KEY: np.array([{"format": "factored_reco"}], dtype=object)})
    (tmp_path / "pickled.npz").write_bytes(buf.getvalue())
    with pytest.raises(
        PersistenceError,
        match=r"pickled\.npz: holds object arrays, which would need pickle to load",
    ):
        load_solution(tmp_path / "pickled.npz", "taxi")
    _rewrite(
        save_solution(taxi_solution, tmp_path / "s2.npz"),
        tmp_path / "nojson.npz",
        arrays={META_KEY: np.frombuffer(b"\xff{", dtype=np.uint8)},
    )
    with pytest.raises(PersistenceError, match=r"nojson\.npz: __meta__ is not UTF-8 JSON"):
        load_solution(tmp_path / "nojson.npz", "taxi")


@pytest.mark.parametrize(
    "key,value,message",
    [
        (
            "values",
            np.zeros((25, 19)),
            r"array 'values' has shape \(25, 19\); the model needs \(25, 20\)",
        ),
        (
            "distance",
            np.zeros((25, 20)),
            r"array 'distance' has dtype float64 and 2 dimensions; expected 2 dimension\(s\) of kind 'iu'",
        ),
        (
            "policy_table",
            np.full((25, 20), 6, dtype=np.int8),
            r"policy_table\[0\] = 6 is outside -1\.\.5",
        ),
        ("abstract_actions", np.full(3, 9), r"abstract_actions\[0\] = 9 is outside 0\.\.5"),
        ("transition_prob", None, r"missing array 'transition_prob'"),
    ],
    ids=[
        "values-shape",
        "distance-dtype",
        "policy-range",
        "abstract-action-range",
        "missing-array",
    ],
)
def test_corrupt_arrays_are_refused(taxi_solution, tmp_path, key, value, message):
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    if value is None:
        _rewrite(path, tmp_path / "bad.npz", drop=(key,))
    else:
        _rewrite(path, tmp_path / "bad.npz", arrays={key: value})
    with pytest.raises(PersistenceError, match=r"bad\.npz: " + message):
        load_solution(tmp_path / "bad.npz", "taxi")


def test_tampered_counts_are_refused(taxi_model, taxi_data, tmp_path):
    path = save_agent(ImitationPolicy().fit(taxi_data), tmp_path / "a.npz")
    with np.load(path) as npz:
        counts = npz["imitation.action_counts"].copy()
    counts[0, 0] += 1
    _rewrite(path, tmp_path / "bad.npz", arrays={"imitation.action_counts": counts})
    with pytest.raises(
        PersistenceError, match="imitation.action_counts does not match the saved data set"
    ):
        load_agent(tmp_path / "bad.npz", taxi_model)


# ------------------------------------------------------------------------ CLI


def test_cli_solve_writes_a_loadable_solution(taxi_model, taxi_data, tmp_path):
    """`factored-reco solve` end to end, in a subprocess, against the in-process solve."""
    data_path = taxi_data.save(tmp_path / "expert.npz")
    out = tmp_path / "recovery.npz"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "solve",
            "taxi",
            "--data",
            str(data_path),
            "--abstraction",
            "xy",
            "--gamma",
            "0.9",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}" in proc.stdout
    expected = RecoveryMDP.build(taxi_model, Dataset.load(data_path, taxi_model), "xy").solve(0.9)
    loaded = load_solution(out, taxi_model)
    _same_solution(expected, loaded)
    assert f"{loaded.n_recoverable} recoverable" in proc.stdout


def test_cli_solve_variable_list_and_vi(taxi_model, taxi_data, tmp_path, capsys):
    data_path = taxi_data.save(tmp_path / "expert.csv")
    out = tmp_path / "r.npz"
    assert (
        main(
            [
                "solve",
                "taxi",
                "--data",
                str(data_path),
                "--abstraction",
                "x,y",
                "--method",
                "vi",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    capsys.readouterr()
    loaded = load_solution(out, taxi_model)
    assert loaded.mdp.variables == ("y", "x") and loaded.method == "vi"
    _same_solution(
        RecoveryMDP.build(taxi_model, taxi_data, ["y", "x"]).solve(0.95, method="vi"), loaded
    )


def test_saved_archive_members_are_plain_npy(taxi_solution, tmp_path):
    """Any numpy reads the file: a zip of .npy members, the metadata a uint8 vector."""
    path = save_solution(taxi_solution, tmp_path / "s.npz")
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert f"{META_KEY}.npy" in names and all(n.endswith(".npy") for n in names)
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    assert load_model("taxi").content_hash == read_metadata(path)["model"]["content_hash"]
