"""The small-problem paths of the recovery solvers give what the general ones give, bit for bit.

A recovery MDP of a few hundred pairs (every cell of the taxi experiment
solves three) is dominated by the fixed cost of the general searches; the
solvers take dense shortcuts there. Each is checked against the general
path, the compiled kernel where numba is installed, and brute force.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from factored_reco import Dataset, RecoveryMDP, load_model
from factored_reco.data.collection import collect
from factored_reco.recovery import _jit
from factored_reco.recovery.solve import (
    DENSE_MAX_WORK,
    _dense_deterministic_recovery,
    _deterministic_recovery,
    _deterministic_successors,
)
from factored_reco.solvers import shortest_path_lengths
from tests.reference import bfs_distances, dense_recovery_mdp
from tests.test_kernel import random_deterministic


@pytest.mark.parametrize("seed", range(25))
def test_dense_bfs_equals_the_bit_parallel_bfs(seed):
    """Distances (and their dtype) and the recorded policy, on random problems with self-loops and unseen rows."""
    rng = np.random.default_rng(seed)
    n, m, A = int(rng.integers(1, 60)), int(rng.integers(1, 90)), int(rng.integers(1, 7))
    mats, goal, priority = random_deterministic(rng, n, m, A)
    dn, pn = _deterministic_recovery(mats, goal, priority, np.int8, engine="numpy")
    succ = _deterministic_successors(mats, n)
    dd, pd = _dense_deterministic_recovery(succ, goal, priority, np.int8)
    assert dd.dtype == dn.dtype and pd.dtype == pn.dtype
    np.testing.assert_array_equal(dd, dn)
    np.testing.assert_array_equal(pd, pn)
    np.testing.assert_array_equal(dd, shortest_path_lengths(mats, goal))
    if _jit.available():
        dc, pc = _deterministic_recovery(mats, goal, priority, np.int8, engine="compiled")
        np.testing.assert_array_equal(dd, dc)
        np.testing.assert_array_equal(pd, pc)


def test_dense_bfs_follows_the_experts_preference_among_closer_actions():
    """Actions 0 and 1 both lead one step closer: each row's priority decides."""
    P = sp.csr_matrix(([1.0, 1.0], ([0, 1], [1, 1])), shape=(2, 2))
    goal = np.array([[False], [True]])
    for first in (0, 1):
        priority = np.tile([first, 1 - first], (2, 1))
        succ = _deterministic_successors([P, P.copy()], 2)
        d, pol = _dense_deterministic_recovery(succ, goal, priority, np.int32)
        assert d.ravel().tolist() == [1, 0] and pol.ravel().tolist() == [first, -1]
        assert pol.dtype == np.int32 and d.dtype == np.int16


def test_dense_bfs_without_goals_reaches_nothing():
    succ = np.array([[1, 2, 3]], dtype=np.int32)
    d, pol = _dense_deterministic_recovery(
        succ, np.zeros((3, 2), bool), np.zeros((3, 1), int), np.int8
    )
    assert (d == -1).all() and (pol == -1).all()


def test_taxi_recovery_mdps_take_the_dense_path_and_match_brute_force():
    """Every ground state of taxi's three abstractions: distances by a plain BFS on the
    state-by-state ground MDP, the policy moving one step closer, as the general solver does."""
    model = load_model("taxi")
    data = collect(model, 8, seed=3)
    for name in model.abstractions:
        mdp = RecoveryMDP.build(model, data, name)
        succ = mdp._successors()
        assert mdp.n_abstract**2 * mdp.n_context * len(succ) <= DENSE_MAX_WORK
        sol = mdp.solve(0.95)
        general = _deterministic_recovery(
            mdp.transitions, mdp.goal, mdp.action_priority(), np.int8, engine="numpy"
        )
        np.testing.assert_array_equal(sol.distance, general[0])
        np.testing.assert_array_equal(sol.policy_table, general[1])
        P, _, goal = dense_recovery_mdp(
            model.sizes,
            model.n_actions,
            mdp.index.keep,
            data.states,
            data.actions,
            data.next_states,
        )
        np.testing.assert_array_equal(sol.by_ground_id("distance"), bfs_distances(P, goal))


def test_successors_of_a_built_mdp_equal_those_of_its_matrices():
    """The successor table read from the data's moves is the one read from the CSR matrices
    (a saved and loaded MDP has only the matrices)."""
    model = load_model("hazard_grid")
    data = collect(model, 6, seed=1)
    for name in model.abstractions:
        mdp = RecoveryMDP.build(model, data, name)
        np.testing.assert_array_equal(
            mdp._successors(), _deterministic_successors(mdp.transitions, mdp.n_abstract)
        )
    # one move down from (row 0, col 3): cell (0, 3) -> (1, 3); a self-loop is no successor
    one = Dataset(
        model, states=[[0, 3, 0], [0, 3, 0]], actions=[0, 1], next_states=[[1, 3, 0], [0, 3, 0]]
    )
    succ = RecoveryMDP.build(model, one, "cell")._successors()
    assert succ[0, 3] == 10 and succ[1, 3] == 35
    assert (np.delete(succ[0], 3) == 35).all() and (succ[2:] == 35).all()
