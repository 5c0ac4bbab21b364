"""One failure semantics: the ``[failure]`` table, the ``failed`` column, and the one definition everywhere.

SPEC.md, "Episode ends and failures": a failure is an event of a step (an
end or not); the model declares it (``reward_below``, ``end_reward_below``,
``every_end``), a data set's ``failed`` column overrides, and without either
a failure is an end whose reward is below the best end's in the data. These
tests run the definition through the model file, the data formats, the
collectors, ``learn-dbn`` and the experiments (on gymnasium's CliffWalking,
whose cliff costs -100 and teleports to the start without ending the episode).
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, load_model
from factored_reco.data.collection import collect
from factored_reco.data.failures import (
    episode_failures,
    failure_judge,
    failure_source,
    failure_steps,
    label_failures,
)
from factored_reco.exceptions import ModelFileError
from factored_reco.model.failure import FailureRule

CLIFF = {
    "model": {"name": "cliff", "env": "CliffWalking-v1"},
    "variables": {"row": {"size": 4}, "col": {"size": 12}},
    "actions": {"names": ["up", "right", "down", "left"]},
    "failure": {"reward_below": -50.0},
    "dbn": {
        "reward": ["row", "col"],
        "terminal": ["row", "col"],
        "default": {"row": ["row", "col"], "col": ["row", "col"]},
    },
    "abstractions": {"col": ["col"], "row": ["row"]},
}


def _cliff(**changes) -> FactoredModel:
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in CLIFF.items()}
    doc.update(changes)
    return FactoredModel.from_dict(doc)


# ------------------------------------------------------------------ the rule


@pytest.mark.parametrize(
    "table, rewards, terminated, expected",
    [
        ({"reward_below": -50}, [-1, -100, -1], [False, False, True], [False, True, False]),
        ({"end_reward_below": 0}, [-1, 0, -1], [True, True, False], [True, False, False]),
        ({"every_end": True}, [1, 1, 1], [False, True, True], [False, True, True]),
        ({}, [-1, -100, 20], [False, False, True], [False, False, False]),
        (
            {"reward_below": -50, "every_end": True},
            [-100, 1, 1],
            [False, True, False],
            [True, True, False],
        ),
    ],
    ids=["cliff", "loss", "crash", "none", "either"],
)
def test_declared_rules_combine_with_or(table, rewards, terminated, expected):
    rule = FailureRule.from_table(table)
    assert rule.flags(np.array(rewards, float), np.array(terminated)).tolist() == expected


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"reward_below": "low"}, "reward_below must be a finite number or None; got str 'low'"),
        ({"end_reward_below": float("nan")}, "end_reward_below must be a finite number"),
        ({"reward_below": True}, "reward_below must be a finite number or None; got bool"),
        ({"every_end": 1}, "every_end must be True or False; got int 1"),
    ],
    ids=["text", "nan", "boolean", "every-end-number"],
)
def test_a_rule_built_in_python_is_checked(kwargs, match):
    from factored_reco.exceptions import ParameterError

    with pytest.raises(ParameterError, match=match):
        FailureRule(**kwargs)


def test_the_table_round_trips_through_the_model_file(tmp_path):
    model = _cliff(failure={"reward_below": -50.0, "every_end": True})
    path = model.save(tmp_path / "cliff.toml")
    back = load_model(path)
    assert back.failure == model.failure and back.content_hash == model.content_hash
    assert "[failure]\nreward_below = -50.0\nevery_end = true" in path.read_text()
    assert load_model("taxi").failure == FailureRule()  # declared: no step fails


def test_failure_parents_under_a_step_that_does_not_end_need_reward_below():
    """A cliff's failure node has parents under actions that never end; legal with reward_below."""
    ends = {"right": {"terminal": [], "failure": ["row", "col"]}}
    dbn = dict(CLIFF["dbn"], ends=ends)
    model = _cliff(dbn=dbn)
    assert model.dbn.failure_parents("right") == ("row", "col")
    with pytest.raises(ModelFileError, match=r"declare \[failure\] reward_below = R"):
        _cliff(dbn=dbn, failure={"end_reward_below": 0.0})
    # undeclared: the parents of the reward and the end, where a step can fail
    assert _cliff().dbn.failure_parents("up") == ("row", "col")


# ------------------------------------------------------------------ the data


def test_the_failed_column_overrides_the_rule():
    model = _cliff()
    args = (model, [[2, 1], [3, 0]], [2, 1], [[3, 1], [3, 0]])
    ruled = Dataset(*args, rewards=[-100.0, -100.0], terminated=[False, False])
    assert failure_steps(ruled).tolist() == [True, True] and failure_source(ruled) == "rule"
    column = Dataset(*args, rewards=[-100.0, -100.0], terminated=[False, False], failed=[0, 1])
    assert failure_steps(column).tolist() == [False, True] and failure_source(column) == "column"
    # the recovery MDP and the checks read the same flags
    assert column.abstract("col").failed.tolist() == [False, True]


def test_without_a_declaration_the_default_rule_compares_with_the_best_end():
    plain = FactoredModel.from_dict({k: v for k, v in CLIFF.items() if k != "failure"})
    d = Dataset(
        plain,
        [[0, 0]] * 3,
        [0, 0, 0],
        [[0, 0]] * 3,
        rewards=[5.0, 20.0, -100.0],
        terminated=[True, True, False],
    )
    assert failure_steps(d).tolist() == [True, False, False] and failure_source(d) == "default"
    # a fixed reference for new episodes: the same judgment whatever else is in them
    judge = failure_judge(plain, d)
    assert judge(np.array([5.0, 20.0]), np.array([True, True])).tolist() == [True, False]


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_the_failed_column_survives_npz_and_csv(tmp_path, suffix):
    data = collect(_cliff(), 3, seed=0, start="uniform")
    flags = np.zeros(len(data), dtype=bool)
    flags[::2] = True  # not the rule's flags: the column must come back as written
    marked = Dataset(
        data.model,
        data.states,
        data.actions,
        data.next_states,
        data.rewards,
        data.terminated,
        data.episode,
        failed=flags,
    )
    back = Dataset.load(marked.save(tmp_path / f"d{suffix}"), data.model)
    np.testing.assert_array_equal(back.failed, flags)
    assert Dataset.concatenate([back, data]).failed[: len(back)].tolist() == flags.tolist()


def test_the_failed_column_survives_minari(tmp_path):
    pytest.importorskip("minari")
    from factored_reco.data.minari_io import from_minari, to_minari

    model = _cliff()
    data = label_failures(
        Dataset(
            model,
            [[3, 0], [3, 0], [2, 0]],
            [1, 0, 1],
            [[3, 0], [2, 0], [2, 1]],
            rewards=[-100.0, -1.0, -1.0],
            terminated=[False, False, False],
        )
    )
    assert data.failed.tolist() == [True, False, False]
    to_minari(data, "cliff/failures-v0", root=tmp_path)
    back = from_minari("cliff/failures-v0", model, root=tmp_path)
    np.testing.assert_array_equal(back.failed, data.failed)


def test_collect_writes_the_failed_column_by_the_model_rule():
    data = collect(_cliff(), 40, seed=0, start="uniform", epsilon=0.5)
    np.testing.assert_array_equal(data.failed, data.rewards < -50)
    assert data.failed.any() and not data.terminated[data.failed].any()  # the cliff goes on
    assert collect("taxi", 2, seed=0).failed.tolist() == [False] * len(collect("taxi", 2, seed=0))
    assert episode_failures([True, True, False], [4, 4, 9]).tolist() == [2, 0]


# ------------------------------------------------------------------ the uses


def test_the_cliff_makes_abstractions_that_drop_its_variables_unsafe():
    """Structural: the failure node under a move depends on row and col; data: the cliff conflicts."""
    from factored_reco.consistency import check_consistency

    model = _cliff()
    data = collect(model, 30, seed=0, start="uniform", epsilon=0.2)
    report = check_consistency(model, data, warn=False)
    for name in ("col", "row"):
        chk = report[name]
        assert not chk.safe and chk.terminal_violations
        assert chk.terminal_violations[0].structural
    found = [v for v in report["col"].terminal_violations if not v.structural]
    assert found and found[0].test == "conflict" and found[0].parents_outside == ("row",)
    assert report.to_dict()["failures"]["failure_steps"] == int(data.failed.sum())


def test_learn_dbn_learns_the_failure_parents_from_the_declared_rule():
    from factored_reco import learn_dbn

    model = _cliff(dbn={"default": {"row": ["row", "col"], "col": ["row", "col"]}})
    data = collect(model, 60, seed=1, start="uniform", epsilon=0.3)
    assert data.failed is not None and data.failed.any()  # collect wrote the rule's flags
    learned = learn_dbn(model, data)
    assert learned.settings["failure"] == "learn"
    assert learned.settings["failure_source"] == "column"
    bare = Dataset(
        model,
        data.states,
        data.actions,
        data.next_states,
        data.rewards,
        data.terminated,
        data.episode,
        explored=data.explored,
    )
    assert learn_dbn(model, bare).settings["failure_source"] == "rule"
    # stepping down onto the cliff depends on the row (row 2, above it) and the column (1..10)
    assert set(learned.model.dbn.failure_parents("down")) == {"row", "col"}
    assert learned.model.failure == model.failure


SLIPPERY_LAKE = """\
[model]
name = "lake"
env = "FrozenLake-v1"
env_kwargs = { is_slippery = true }

[variables]
row = { size = 4 }
col = { size = 4 }

[actions]
names = ["left", "down", "right", "up"]

[dbn]
reward = ["row", "col"]
terminal = ["row", "col"]

[dbn.default]
row = ["row", "col"]
col = ["row", "col"]
"""


def test_a_fixed_policy_fails_as_often_whatever_the_trial_data_size(tmp_path):
    """frac_episodes_failed judges episodes against one reference per experiment, never each
    trial's data (regression: with the lowest end of each trial's data as the threshold, the
    expert of the slippery lake 'failed' in every hole with one trajectory that reached the
    goal, and never with ten, some of which ended in a hole). No [failure]: the default rule."""
    from factored_reco.experiments.tabular import TabularConfig, failure_outcomes, run

    path = tmp_path / "lake.toml"
    path.write_text(SLIPPERY_LAKE)
    one, ten = (
        TabularConfig(
            model=str(path), trajectories=(n,), trials=4, episodes=100, agents=("expert",)
        )
        for n in (1, 10)
    )
    # the same judgment of every outcome, whatever the grid of data sizes
    np.testing.assert_array_equal(failure_outcomes(one), failure_outcomes(ten))
    rates = [
        np.mean([r["frac_episodes_failed"] for r in run(c, progress=False)]) for c in (one, ten)
    ]
    assert min(rates) > 0.05  # the expert falls into holes on the slippery lake
    assert abs(rates[0] - rates[1]) < 0.1  # 4 x 100 episodes each: about 4 standard errors


def test_a_cliff_walker_fails_by_the_rule_in_the_tabular_experiment():
    """Failure steps that do not end the episode are counted (the cliff's teleport)."""
    from factored_reco.experiments.tabular import TabularConfig, failure_outcomes

    cfg = TabularConfig(model="hazard_grid")
    outcomes = failure_outcomes(cfg)
    dyn_rewards = (
        __import__("factored_reco.envs", fromlist=["dynamics_for"])
        .dynamics_for(load_model("hazard_grid"))
        .rewards
    )
    np.testing.assert_array_equal(outcomes, dyn_rewards < -10)
