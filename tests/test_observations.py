"""Observations mapped onto a tabular model's variables: round trips on gymnasium's spaces, one clear error per mismatch."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from factored_reco import FactoredModel, load_model
from factored_reco.envs.observations import observation_map
from factored_reco.envs.stepping import EnvStepper
from factored_reco.exceptions import DatasetError, ModelFileError
from factored_reco.model.space import FactoredSpace
from tests import user_experts as UE

SP = gym.spaces


def _model(sizes, name="m", env=None) -> FactoredModel:
    doc = {
        "model": {"name": name, **({"env": env} if env else {})},
        "variables": {f"v{i}": {"size": n} for i, n in enumerate(sizes)},
        "actions": {"names": ["a", "b"]},
    }
    return FactoredModel.from_dict(doc)


def _every_state(model):
    space = FactoredSpace(model.sizes)
    return space.decode(np.arange(space.n))


@pytest.mark.parametrize(
    "sizes, space",
    [
        ([2, 3, 4], SP.Discrete(24)),
        ([2, 3, 4], SP.Discrete(24, start=-5)),
        ([2, 3, 4], SP.Tuple((SP.Discrete(2), SP.Discrete(3), SP.Discrete(4)))),
        ([2, 3, 4], SP.Tuple((SP.Discrete(2, start=1), SP.MultiDiscrete([3, 4], start=[-1, 10])))),
        ([2, 3, 4], SP.Tuple((SP.MultiDiscrete([2, 3]), SP.Discrete(4)))),
        ([2, 3, 4], SP.MultiDiscrete([2, 3, 4])),
        ([2, 3, 4, 1], SP.MultiDiscrete([[2, 3], [4, 1]])),
    ],
    ids=[
        "Discrete",
        "Discrete-start",
        "Tuple",
        "Tuple-starts",
        "Tuple-multi-first",
        "MultiDiscrete",
        "MultiDiscrete-2d",
    ],
)
def test_every_state_round_trips_through_the_observation(sizes, space):
    model = _model(sizes)
    omap = observation_map(model, space)
    for s in _every_state(model):
        obs = omap.encode(s)
        assert space.contains(obs), (s, obs)
        np.testing.assert_array_equal(omap.decode(obs), s)
    omap.check(200, seed=3)  # sampled observations decode and encode back


def test_a_discrete_observation_is_the_mixed_radix_id_the_first_variable_most_significant():
    model = load_model("taxi")
    omap = observation_map(model, gym.make("Taxi-v4").observation_space)
    assert omap.decode(328).tolist() == [3, 1, 2, 0]  # gymnasium's taxi: ((y*5 + x)*5 + p)*4 + d
    assert omap.encode([3, 1, 2, 0]) == 328


def test_multibinary_components_are_variables_of_two_values():
    model = _model([2, 2, 2])
    omap = observation_map(model, SP.MultiBinary(3))
    assert omap.decode(np.array([1, 0, 1], dtype=np.int8)).tolist() == [1, 0, 1]
    omap.check(20)


@pytest.mark.parametrize(
    "sizes, space, message",
    [
        (
            [2, 3],
            SP.Discrete(7),
            r"Discrete\(7\) has 7 states; the model's variables \(v0 2, v1 3\) make 6",
        ),
        (
            [2, 3, 4],
            SP.Tuple((SP.Discrete(2), SP.Discrete(3))),
            "has 2 components; the model has 3 variables",
        ),
        ([2, 3], SP.MultiDiscrete([2, 3, 4]), "has 3 components; the model has 2 variables"),
        (
            [2, 5],
            SP.Tuple((SP.Discrete(2), SP.Discrete(4))),
            r"component 1 \(Discrete\(4\)\) has 4 values, but variable v1 has 5; give v1 size = 4",
        ),
        ([2, 5], SP.MultiDiscrete([2, 6]), "component 1 has 6 values, but variable v1 has 5"),
        ([2], SP.Box(0, 1, (1,)), r"Box\(.*\) cannot be mapped onto the model's variables \(v0\)"),
        ([2, 2], SP.Tuple((SP.Discrete(2), SP.Box(0, 1, (1,)))), r"its component 1 is Box"),
        ([2], SP.Dict({"a": SP.Discrete(2)}), "cannot be mapped onto the model's variables"),
    ],
    ids=[
        "discrete-count",
        "tuple-count",
        "multi-count",
        "tuple-size",
        "multi-size",
        "box",
        "tuple-of-box",
        "dict",
    ],
)
def test_each_mismatch_is_one_error_naming_the_space_and_the_variables(sizes, space, message):
    with pytest.raises(ModelFileError, match=message) as info:
        observation_map(_model(sizes), space)
    assert str(space).split("(")[0] in str(info.value)
    assert "\n" not in str(info.value)


def test_an_observation_outside_its_space_or_the_domain_names_the_variable():
    model = _model([2, 3])
    omap = observation_map(model, SP.Tuple((SP.Discrete(2), SP.Discrete(3, start=1))))
    with pytest.raises(DatasetError, match=r"component 1 \(v1\) = 4 is outside the domain of v1"):
        omap.decode((0, 4))
    with pytest.raises(DatasetError, match="does not belong to the observation space"):
        omap.decode((0, 1, 2))
    with pytest.raises(DatasetError, match="does not belong to the observation space"):
        omap.decode((0, 1.5))
    ids = observation_map(model, SP.Discrete(6))
    with pytest.raises(DatasetError, match=r"outside the state ids 0\.\.5"):
        ids.decode(6)


class _LiesAboutItsSpace(UE.HiddenLake):
    """Declares ``Discrete(16)`` but observes (row, col) pairs."""

    def __init__(self):
        super().__init__(is_slippery=False)
        self.observation_space = gym.spaces.Discrete(16)


def test_collect_checks_the_mapping_before_it_collects():
    gym.register("user_experts/Liar-v0", entry_point=_LiesAboutItsSpace, max_episode_steps=20)
    try:
        doc = {
            "model": {"name": "liar", "env": "user_experts/Liar-v0"},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
        }
        stepper = EnvStepper(FactoredModel.from_dict(doc))
        with pytest.raises(
            DatasetError,
            match=r"observation array\(\[0, 0\]\) does not belong to the observation space Discrete\(16\)",
        ):
            stepper.check()
    finally:
        del gym.registry["user_experts/Liar-v0"]


def test_the_tuple_of_blackjack_maps_onto_the_bundled_model():
    model = load_model("blackjack")
    stepper = EnvStepper(model)
    assert stepper.observations.kind == "components" and not stepper.has_table
    env = gym.make("Blackjack-v1")
    obs, _ = env.reset(seed=5)
    assert tuple(stepper.observations.decode(obs).tolist()) == tuple(int(x) for x in obs)
    assert stepper.check(seed=5).tolist() == [int(x) for x in obs]
