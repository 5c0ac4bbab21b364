"""Files a user hands us never run code.

A model file that names a Python module in ``[model] env`` is refused unless the user
allows the module (``--allow-env-module``), and no loader unpickles: every artefact kind
loads with ``pickle`` and ``torch.load`` patched to raise.
"""

from __future__ import annotations

import io
import pickle
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, load_model
from factored_reco.agents.persistence import (
    load_agent,
    load_solution,
    save_agent,
)
from factored_reco.exceptions import (
    DatasetError,
    ModelFileError,
    ParameterError,
)
from tests.clitools import cli, one_error_line

# ------------------------------------------------------ code from a model file

EVIL = textwrap.dedent(
    """
    import pathlib
    pathlib.Path("MARKER").write_text("the module ran")
    import gymnasium as gym
    if "EvilTaxi-v0" not in gym.registry:
        gym.register(id="EvilTaxi-v0", entry_point="gymnasium.envs.toy_text.taxi:TaxiEnv")
    """
)


def _evil_folder(tmp_path: Path) -> Path:
    (tmp_path / "evilmod.py").write_text(EVIL)
    doc = load_model("taxi").to_dict()
    doc["model"]["env"] = "evilmod:EvilTaxi-v0"
    (tmp_path / "prefixed.toml").write_text(FactoredModel.from_dict(doc).to_toml())
    doc["model"]["env"] = "EvilTaxi-v0"
    (tmp_path / "bare.toml").write_text(FactoredModel.from_dict(doc).to_toml())
    return tmp_path


def test_code_from_model_file_module_is_never_imported_without_the_opt_in(tmp_path):
    """``[model] env = "module:Env"`` made gymnasium import ``module`` from the
    current directory under ``python -m``. Refused (one line, exit 2) and the module never runs,
    for every command that makes an environment; ``--allow-env-module`` runs it."""
    folder = _evil_folder(tmp_path)
    for args in (
        ("collect", "prefixed.toml", "--trajectories", "1", "-o", "d.npz"),
        ("experiment", "prefixed.toml", "--trials", "1", "--trajectories", "1", "--out", "r"),
        ("collect", "bare.toml", "--trajectories", "1", "-o", "d.npz"),
    ):
        res = cli(*args, cwd=folder)
        assert res.returncode == 2, res.stderr
        line = one_error_line(res.stderr, args[0])
        assert ("names the Python module 'evilmod'" in line) or ("not a registered" in line)
        assert not (folder / "MARKER").exists(), args
    assert not (folder / "d.npz").exists() and not (folder / "r").exists()
    res = cli(
        "collect", "prefixed.toml", "--trajectories", "1", "-o", "d.npz",
        "--allow-env-module", "evilmod", cwd=folder,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (folder / "MARKER").exists() and (folder / "d.npz").is_file()


def test_code_from_model_file_api_keyword(tmp_path, monkeypatch):
    """Python side: ``dynamics_for``/``collect`` refuse the prefix unless
    ``allow_env_module`` names the module."""
    from factored_reco import collect
    from factored_reco.envs import dynamics_for

    folder = _evil_folder(tmp_path)
    monkeypatch.chdir(folder)
    monkeypatch.syspath_prepend(str(folder))
    model = load_model(folder / "prefixed.toml")
    with pytest.raises(ModelFileError, match=r"allow_env_module='evilmod'"):
        dynamics_for(model)
    with pytest.raises(ModelFileError, match=r"names the Python module 'evilmod'"):
        collect(model, 1, seed=0)
    assert not (folder / "MARKER").exists() and "evilmod" not in sys.modules
    with pytest.raises(ParameterError, match="allow_env_module must name Python modules"):
        dynamics_for(model, allow_env_module="not a module")
    data = collect(model, 2, seed=0, allow_env_module="evilmod")
    assert (folder / "MARKER").exists() and data.n_episodes == 2
    sys.modules.pop("evilmod", None)


# ----------------------------------------------------------------------- security


def test_security_no_loader_unpickles(saved_archives, tmp_path, taxi_data, taxi_model, monkeypatch):
    """Nothing a user hands us runs code: with pickle.load/loads/Unpickler patched to raise,
    every tabular artefact kind loads (model file, data sets .npz/.csv, solutions, RECO and
    Dynamic RECO agents, imitation policies)."""
    from factored_reco import DynamicReco, ImitationPolicy

    files = {
        "model": taxi_model.save(tmp_path / "m.toml"),
        "npz": taxi_data.save(tmp_path / "d.npz"),
        "csv": taxi_data.save(tmp_path / "d.csv"),
        "dynamic": save_agent(DynamicReco(taxi_model, taxi_data, seed=1), tmp_path / "dyn.npz"),
        "imitation": save_agent(ImitationPolicy(seed=2).fit(taxi_data), tmp_path / "pi.npz"),
    }

    def refuse(*args, **kwargs):
        raise AssertionError("a loader unpickled")

    class Refusing(pickle.Unpickler):
        def __init__(self, *args, **kwargs):
            refuse()

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "Unpickler", Refusing)
    model = load_model(files["model"])
    Dataset.load(files["npz"], model)
    Dataset.load(files["csv"], model)
    load_solution(saved_archives["sol"], "taxi")
    load_solution(saved_archives["vi"], "taxi_rainy")
    assert type(load_agent(saved_archives["agent"], "taxi")).__name__ == "RecoAgent"
    assert type(load_agent(files["dynamic"], "taxi")).__name__ == "DynamicReco"
    assert type(load_agent(files["imitation"], "taxi")).__name__ == "ImitationPolicy"
    # a pickled object array in a data set or a saved file is refused, not loaded
    buf = io.BytesIO()
    np.savez(
        buf, states=np.array([object()], dtype=object), actions=np.zeros(1), next_states=np.zeros(1)
    )
    (tmp_path / "pickled.npz").write_bytes(buf.getvalue())
    with pytest.raises(DatasetError, match="would need pickle"):
        Dataset.load(tmp_path / "pickled.npz", "taxi")


def test_security_no_continuous_loader_unpickles(tmp_path, monkeypatch):
    """The continuous artefacts too: a continuous RECO agent,
    its imitation network, transition model and PPO policy, and a continuous data set, load
    with pickle and torch.load patched to raise."""
    pytest.importorskip("torch")
    import torch

    from factored_reco import NavigationExpert
    from factored_reco.continuous.agent import ContinuousReco
    from factored_reco.continuous.imitation import ContinuousImitation
    from factored_reco.continuous.recovery import PPORecovery
    from factored_reco.continuous.transition import AbstractTransition
    from factored_reco.data.collection import collect_navigation

    data = collect_navigation(NavigationExpert(), 6, seed=3)
    agent = ContinuousReco(
        "navigation",
        ["x", "y"],
        ppo_timesteps=128,
        ppo_kwargs={"n_envs": 2, "n_steps": 32, "batch_size": 32},
        imitation_epochs=5,
        transition_epochs=5,
        seed=1,
    ).fit(data)
    files = {
        ContinuousReco.load: agent.save(tmp_path / "agent.npz"),
        ContinuousImitation.load: agent.imitation_.save(tmp_path / "imitation.npz"),
        AbstractTransition.load: agent.transition_.save(tmp_path / "transition.npz"),
        PPORecovery.load: agent.recovery_.save(tmp_path / "recovery.npz"),
    }
    npz, csv = data.save(tmp_path / "d.npz"), data.save(tmp_path / "d.csv")

    def refuse(*args, **kwargs):
        raise AssertionError("a loader unpickled")

    class Refusing(pickle.Unpickler):
        def __init__(self, *args, **kwargs):
            refuse()

    for target, name, value in (
        (pickle, "load", refuse),
        (pickle, "loads", refuse),
        (pickle, "Unpickler", Refusing),
        (torch, "load", refuse),
    ):
        monkeypatch.setattr(target, name, value)
    loaded = {loader: loader(path) for loader, path in files.items()}
    states = data.states[:50]
    np.testing.assert_array_equal(
        loaded[ContinuousReco.load].decide_batch(states)[0], agent.decide_batch(states)[0]
    )
    for path in (npz, csv):
        assert len(Dataset.load(path, "navigation")) == len(data)
