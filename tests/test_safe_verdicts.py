"""The check's safety verdicts the short way (factored_reco.consistency._verdicts) against the full check.

On deterministic, failure-free data ``safe_verdicts`` must say exactly what
``check_abstractions(...)[name].safe`` says, for safe and unsafe
abstractions alike (conflicts, dropped variables that change, structural
violations); elsewhere it declines (None) and the check runs.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, RecoveryMDP, collect, load_model
from factored_reco.consistency import check_abstractions
from factored_reco.consistency._verdicts import safe_verdicts
from factored_reco.data.failures import label_failures
from factored_reco.envs import dynamics_for
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.model.space import FactoredSpace
from tests.test_consistency import _random_deterministic_domain

TAXI_SETS = [
    ["y"],
    ["y", "x"],
    ["y", "x", "passenger"],
    ["x"],
    ["passenger"],
    ["destination"],
    ["x", "passenger", "destination"],
    ["y", "destination"],
]


def _both(model, data, sets):
    mdps = [RecoveryMDP.build(model, data, list(vs)) for vs in sets]
    short = safe_verdicts(model, data, mdps)
    full = [c.safe for c in check_abstractions(model, data, [list(vs) for vs in sets]).values()]
    return short, full


def _random_actions(model, n: int, seed: int) -> Dataset:
    dyn = taxi_dynamics()
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 500, size=n)
    a = rng.integers(0, 6, size=n)
    s2, r, term = dyn.step(s, a, rng)
    space = FactoredSpace(model.sizes)
    return Dataset(model, space.decode(s), a, space.decode(s2), r, term)


@pytest.mark.parametrize("n", [1, 5, 40, 150])
def test_short_verdicts_equal_the_check_on_taxi_demonstrations(n):
    model = load_model("taxi")
    for seed in range(3):
        short, full = _both(model, collect(model, n, seed=seed, warn=False), TAXI_SETS)
        assert short == full
    assert not all(full)  # unsafe abstractions among them ({x}: the walls)


def test_short_verdicts_equal_the_check_with_random_actions():
    """Random actions hit walls and pick up where no passenger is: conflicts and context changes."""
    model = load_model("taxi")
    seen = set()
    for n, seed in [(30, 0), (300, 1), (3000, 2)]:
        data = Dataset.concatenate(
            [collect(model, 20, seed=seed, warn=False), _random_actions(model, n, seed)]
        )
        short, full = _both(model, data, TAXI_SETS)
        assert short == full
        seen.update(full)
    assert seen == {True, False}


@pytest.mark.parametrize("seed", range(12))
def test_short_verdicts_equal_the_check_on_random_deterministic_domains(seed):
    model, _, _, full_data, expert = _random_deterministic_domain(seed)
    sets = [[v] for v in model.variable_names] + [list(model.variable_names[:2])]
    for data in (expert, full_data):
        short, full = _both(model, data, sets)
        assert short == full


def test_the_short_way_declines_stochastic_data_failures_and_models_without_a_dbn():
    rainy = load_model("taxi_rainy")
    data = collect(rainy, 40, seed=0, warn=False)
    assert safe_verdicts(rainy, data, [RecoveryMDP.build(rainy, data, "xy")]) is None
    hazard = load_model("hazard_grid")
    expert = collect(hazard, 40, seed=0, warn=False)  # the optimal expert never fails
    assert _both(hazard, expert, [["row"], ["row", "col"]]) == ([False, True], [False, True])
    dyn = dynamics_for(hazard)
    rng = np.random.default_rng(0)
    s, a = rng.integers(0, dyn.n_states, 400), rng.integers(0, dyn.n_actions, 400)
    s2, r, term = dyn.step(s, a, rng)
    space = FactoredSpace(hazard.sizes)
    data = label_failures(
        Dataset.concatenate(
            [expert, Dataset(hazard, space.decode(s), a, space.decode(s2), r, term)]
        )
    )
    assert data.failed.any()  # random steps into the hazards
    assert safe_verdicts(hazard, data, [RecoveryMDP.build(hazard, data, "cell")]) is None
    bare = FactoredModel.from_dict(
        {
            "variables": {"a": {"size": 2}},
            "actions": {"names": ["go"]},
            "abstractions": {"a": ["a"]},
        }
    )
    data = Dataset(bare, [[0]], [0], [[1]])
    assert safe_verdicts(bare, data, [RecoveryMDP.build(bare, data, "a")]) is None
