"""Policies' and solvers' inputs: states are checked against the model (never aliased
to another state) and solver parameters against their ranges, by every public entry."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import RecoAgent, RecoveryMDP
from factored_reco.exceptions import (
    ConvergenceWarning,
    ParameterError,
)


@pytest.fixture(scope="module")
def taxi_agent(taxi_model, taxi_data):
    return RecoAgent(taxi_model, taxi_data, abstractions=["y", "xy", "xyp"], seed=0)


@pytest.mark.parametrize(
    "state,message",
    [
        ([0, 5, 0, 0], r"state\[1\] \(x\) = 5 is outside the domain 0\.\.4"),
        ([0, -1, 0, 0], r"state\[1\] \(x\) = -1 is outside the domain 0\.\.4"),
        (
            [0, 1, 0, 0, 0],
            r"state must have 4 values \(y, x, passenger, destination\); got shape \(5,\)",
        ),
        ([0, 1, 0], r"state must have 4 values"),
        (None, r"state must be a sequence of 4 values"),
        ([0, 1.5, 0, 0], r"state\[1\] \(x\) = 1\.5 is not a value index"),
        ([0, float("nan"), 0, 0], r"state\[1\] \(x\) is nan; values must be finite"),
        ([True, False, True, False], r"state must hold numbers .*got dtype bool"),
        ("0,1,0,0", r"state must be a sequence of 4 values"),
        (np.array([0, 2**64 - 1, 0, 0], dtype=np.uint64), r"= 18446744073709551615 is outside"),
    ],
    ids=["alias", "negative", "extra", "short", "none", "float", "nan", "bool", "string", "uint64"],
)
def test_api_misuse_states_are_checked(taxi_agent, state, message):
    """``act([0, 5, 0, 0])`` on taxi silently aliased to another state; a
    negative value returned REQUEST; an extra value was ignored; short states, None, floats
    and unsigned dtypes gave raw numpy errors."""
    with pytest.raises(ParameterError, match=message):
        taxi_agent.act(state)
    with pytest.raises(ParameterError):
        taxi_agent.explain(state)
    sol = taxi_agent.solutions_[0]
    for method in (sol.value, sol.policy, sol.recoverable, taxi_agent.act_batch):
        with pytest.raises(ParameterError):
            method(state if state is None or isinstance(state, str) else [state])
    with pytest.raises(ParameterError):
        taxi_agent.model.format_state(state)


def test_api_misuse_states_are_checked_by_every_tabular_agent(taxi_model, taxi_data):
    """Every policy: the baselines encoded unchecked states too (an out-of-domain
    value aliased to another state's action)."""
    from factored_reco import FactoredBatchRL, ImitationPolicy, NearestNeighborPolicy, OptimalExpert
    from factored_reco.envs.taxi import taxi_dynamics

    agents = [
        ImitationPolicy(seed=0).fit(taxi_data),
        NearestNeighborPolicy(taxi_model, seed=0).fit(taxi_data),
        FactoredBatchRL(taxi_model).fit(taxi_data),
        OptimalExpert(taxi_dynamics()).bind(taxi_model),
    ]
    for agent in agents:
        name = type(agent).__name__
        assert agent.act([0, 1, 2, 1]) in range(-1, 6), name
        with pytest.raises(ParameterError, match=r"state\[1\] \(x\) = 5 is outside"):
            agent.act([0, 5, 0, 0])
        with pytest.raises(ParameterError, match=r"states\[1, 0\] \(y\) = -1 is outside"):
            agent.act_batch([[0, 1, 2, 1], [-1, 0, 0, 0]])
        with pytest.raises(ParameterError, match="must have shape"):
            agent.act_batch([[0, 1, 2]])


def test_api_misuse_integral_floats_and_unsigned_states_are_accepted(taxi_agent):
    """integral floats (``2.0``) and unsigned dtypes are value indices."""
    s = [0, 1, 2, 1]
    a = taxi_agent.act(s)
    assert taxi_agent.act([0.0, 1.0, 2.0, 1.0]) == a or taxi_agent.greedy is False
    assert taxi_agent.model.format_state(
        np.array(s, dtype=np.uint8)
    ) == taxi_agent.model.format_state(s)
    sol = taxi_agent.solutions_[-1]
    assert sol.value([[0.0, 1.0, 2.0, 1.0]]) == sol.value([s])


def test_api_misuse_solver_parameters(taxi_model, taxi_data, rainy_model, rainy_data):
    """``solve(max_iter=0)`` returned wrong values without a word, ``tol=nan``
    ran 100,000 sweeps, ``gamma="0.9"`` was a TypeError."""
    mdp = RecoveryMDP.build(taxi_model, taxi_data, "xy")
    for kwargs, message in (
        ({"max_iter": 0}, r"max_iter must be an integer in 1..1000000000; got int 0"),
        ({"max_iter": 2.5}, r"max_iter must be an integer in 1..1000000000; got float 2\.5"),
        ({"tol": float("nan")}, r"tol must be a finite number > 0; got float nan"),
        ({"tol": -1.0}, r"tol must be a finite number > 0"),
        ({"gamma": "0.9"}, r"gamma must be a number in \(0, 1\); got str '0\.9'"),
        ({"gamma": float("nan")}, r"gamma must be a number in \(0, 1\); got float nan"),
        ({"gamma": True}, r"gamma must be a number"),
    ):
        with pytest.raises(ParameterError, match=message):
            mdp.solve(**kwargs)
    assert isinstance(ParameterError("x"), TypeError) and isinstance(
        ParameterError("x"), ValueError
    )
    assert mdp.solve(max_iter=3.0).converged  # integral float accepted (BFS: no sweeps)
    stochastic = RecoveryMDP.build(rainy_model, rainy_data, "xy")
    with pytest.warns(ConvergenceWarning, match=r"stopped at max_iter=2 sweeps before converging"):
        sol = stochastic.solve(0.95, max_iter=2)
    assert not sol.converged
    with pytest.raises(ParameterError, match="data must be a Dataset"):
        RecoveryMDP.build(taxi_model, "expert.npz", "xy")
