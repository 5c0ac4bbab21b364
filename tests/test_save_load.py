"""One persistence format behind ``save``/``load`` on every fitted object (factored_reco.data.archive).

Each object saves itself to one ``.npz`` archive whose every member numpy
reads with ``allow_pickle=False``; the loaded object answers as the original
(the same actions for the same seed, the random stream going on where it
was), and the module functions of ``factored_reco.agents.persistence`` are the same
methods under their old names.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import (
    Dataset,
    DynamicReco,
    ImitationPolicy,
    RecoAgent,
    RecoveryMDP,
    RecoverySolution,
    load_model,
)
from factored_reco.agents.persistence import load_agent, load_solution, save_agent, save_solution
from factored_reco.base import probabilities_of_actions
from factored_reco.data.archive import META_KEY, read_metadata
from factored_reco.exceptions import PersistenceError


def _members_without_pickle(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    assert META_KEY in arrays and all(a.dtype != object for a in arrays.values())
    return arrays


def _tabular_objects(model, data):
    return {
        "solution": RecoveryMDP.build(model, data, next(iter(model.abstractions))).solve(0.95),
        "imitation": ImitationPolicy(seed=3).fit(data),
        "reco": RecoAgent(model, data, abstractions=[next(iter(model.abstractions))], seed=4),
        "dynamic_reco": DynamicReco(model, data, seed=5),
    }


@pytest.mark.parametrize("domain", ["taxi", "hazard_grid"])
@pytest.mark.parametrize("name", ["solution", "imitation", "reco", "dynamic_reco"])
def test_tabular_round_trip(domain, name, tmp_path):
    from factored_reco.data.collection import collect

    model = load_model(domain)
    data = collect(model, 15, seed=1)
    obj = _tabular_objects(model, data)[name]
    path = obj.save(tmp_path / f"{name}.npz")
    _members_without_pickle(path)
    again = type(obj).load(path, model)
    assert type(again) is type(obj)
    rng = np.random.default_rng(0)
    states = np.stack([rng.integers(0, s, size=300) for s in model.sizes], axis=1)
    states = np.concatenate([states, data.states])
    if name == "solution":
        np.testing.assert_array_equal(again.values, obj.values)
        np.testing.assert_array_equal(again.policy(states), obj.policy(states))
        # the module function is the method
        again2 = load_solution(save_solution(obj, tmp_path / "s2.npz"), model)
        np.testing.assert_array_equal(again2.policy(states), obj.policy(states))
    else:
        # the loaded agent samples as the original does from the moment it was saved
        np.testing.assert_array_equal(again.act_batch(states), obj.act_batch(states))
        np.testing.assert_array_equal(
            again.action_probabilities(states), obj.action_probabilities(states)
        )
        other = load_agent(save_agent(obj, tmp_path / "a2.npz"), model)
        assert type(other) is type(obj)


def test_a_file_of_another_kind_names_the_loader(taxi_model, taxi_data, tmp_path):
    path = ImitationPolicy().fit(taxi_data).save(tmp_path / "imitation.npz")
    with pytest.raises(PersistenceError, match="RecoAgent.load cannot read it"):
        RecoAgent.load(path, taxi_model)
    with pytest.raises(PersistenceError, match="RecoverySolution.load cannot read it"):
        RecoverySolution.load(path, taxi_model)
    assert isinstance(load_agent(path, taxi_model), ImitationPolicy)


def test_the_supervised_column_is_saved(taxi_model, taxi_data, tmp_path):
    """An agent that learnt from a supervisor's answers keeps their flags through save/load."""
    agent = RecoAgent(taxi_model, taxi_data, abstractions=["xy"], seed=0)
    s = np.array([[4, 4, 3, 2]])
    answer = Dataset(
        taxi_model, s, [1], [[3, 4, 3, 2]], rewards=[-1.0], terminated=[False], supervised=[True]
    )
    agent.update(answer)
    path = agent.save(tmp_path / "agent.npz")
    assert "data.supervised" in _members_without_pickle(path)
    again = RecoAgent.load(path, taxi_model)
    assert again.imitation_.data_.n_supervised == agent.imitation_.data_.n_supervised == 1
    assert read_metadata(path)["data"]["arrays"] == sorted(
        ["states", "actions", "next_states", "episode", "rewards", "terminated", "supervised"]
        + ["failed"]  # taxi declares [failure]: collect and the answers carry the flags
    )


def test_continuous_learners_round_trip(tmp_path):
    pytest.importorskip("torch")
    from factored_reco.continuous.imitation import ContinuousImitation
    from factored_reco.continuous.transition import AbstractTransition
    from factored_reco.data.collection import collect_navigation
    from factored_reco.experts import NavigationExpert

    data = collect_navigation(NavigationExpert(), n_trajectories=4, seed=0)
    states = data.states[:50]
    imit = ContinuousImitation(hidden=8, epochs=20, seed=1).fit(data)
    path = imit.save(tmp_path / "imitation.npz")
    _members_without_pickle(path)
    np.testing.assert_array_equal(
        ContinuousImitation.load(path).act_batch(states), imit.act_batch(states)
    )
    model = data.model
    # the policy protocol of a deterministic continuous policy: all the mass on its action
    np.testing.assert_array_equal(
        imit.action_probabilities(states),
        probabilities_of_actions(imit.act_batch(states), model.n_actions),
    )
    trans = AbstractTransition(model.abstraction(["x", "y"]), hidden=8, epochs=20).fit(data)
    path = trans.save(tmp_path / "transition.npz")
    _members_without_pickle(path)
    again = AbstractTransition.load(path)
    sbar = states[:, [model.variable_index("x"), model.variable_index("y")]]
    np.testing.assert_array_equal(
        again.predict(sbar, data.actions[:50]), trans.predict(sbar, data.actions[:50])
    )


@pytest.mark.parametrize("kind", ["ContinuousImitation", "AbstractTransition"])
def test_a_file_of_the_early_continuous_layout_says_how_to_resave(kind, tmp_path):
    """Before the one format, the continuous learners wrote their own .npz (a ``meta`` JSON member)."""
    import json

    from factored_reco.continuous.imitation import ContinuousImitation
    from factored_reco.continuous.transition import AbstractTransition

    path = tmp_path / "early.npz"
    meta = np.frombuffer(json.dumps({"kind": kind, "version": 1}).encode(), dtype=np.uint8)
    np.savez(path, w1=np.zeros((2, 3)), b1=np.zeros(3), meta=meta)
    loader = {"ContinuousImitation": ContinuousImitation, "AbstractTransition": AbstractTransition}
    with pytest.raises(PersistenceError, match=f"a {kind} saved by an early version.*fit it again"):
        loader[kind].load(path)
