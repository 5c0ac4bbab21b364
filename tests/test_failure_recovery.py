"""Recovery never plans through a failure: failure steps are absorbing with value 0.

Brute force on tiny models (every ground state enumerated): a grid whose
hazards are cliffs (a penalty and a move back to the start, the episode going
on: the bundled hazard grid with ``hazard_ends=False``, and gymnasium's own
CliffWalking-v1), and gymnasium's slippery FrozenLake. Data sets come from a
noisy demonstrator whose random steps are part of ``D`` (not marked
``explored``), so the data holds failure transitions that recovery could use
as shortcuts; the references are the plain ground MDPs of tests/reference.py
with every failure transition sent to the sink.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, RecoveryMDP
from factored_reco.data.collection import rollout
from factored_reco.data.failures import failure_steps
from factored_reco.envs import dynamics_for
from factored_reco.experts import OptimalExpert
from factored_reco.model.space import FactoredSpace
from tests.reference import bfs_distances, dense_recovery_mdp, dense_value_iteration

CLIFF_GRID = {
    "model": {
        "name": "cliff_grid",
        "env": "factored_reco/HazardGrid-v0",
        "env_kwargs": {"layout": "S..../...../H.H.H/...../A...B", "hazard_ends": False},
    },
    "variables": {"row": {"size": 5}, "col": {"size": 5}, "goal": {"values": ["A", "B"]}},
    "actions": {"names": ["down", "up", "right", "left"]},
    "failure": {"reward_below": -10.0},
    "dbn": {
        "reward": ["row", "col", "goal"],
        "terminal": ["row", "col", "goal"],
        "failure": ["row", "col"],
        "default": {"row": ["row", "col"], "col": ["row", "col"], "goal": ["goal"]},
    },
    "abstractions": {"cell": ["row", "col"], "row": ["row"]},
}

GYM_CLIFF = {
    "model": {"name": "cliff", "env": "CliffWalking-v1"},
    "variables": {"row": {"size": 4}, "col": {"size": 12}},
    "actions": {"names": ["up", "right", "down", "left"]},
    "failure": {"reward_below": -50.0},
    "dbn": {"default": {"row": ["row", "col"], "col": ["row", "col"]}},
    "abstractions": {"col": ["col"], "cell": ["row", "col"]},
}


def _noisy_data(model, n, epsilon, seed, start="uniform"):
    """Trajectories of the optimal expert with random steps that stay in D (not marked explored)."""
    dyn = dynamics_for(model)
    expert = OptimalExpert(dyn)
    rng = np.random.default_rng(seed)
    starts = dyn.sample_starts(n, rng, start)
    out = rollout(dyn, expert.act_ids, starts, rng, 60, epsilon)
    space = FactoredSpace(model.sizes)
    return (
        Dataset(
            model,
            space.decode(out["states"]),
            out["actions"],
            space.decode(out["next_states"]),
            out["rewards"],
            out["terminated"],
            out["episode"],
        ),
        dyn,
    )


def _walk(sol, dyn, model, start_id, goal_ids, limit):
    """Follow pi_O in the true deterministic dynamics from a state; (steps to S_D, failures seen).

    Steps are -1 when S_D is not reached: the episode ended first (at the
    task's goal, or on a failure), or ``limit`` steps passed.
    """
    space = FactoredSpace(model.sizes)
    rule = model.failure
    s, fails = int(start_id), 0
    for t in range(limit):
        if s in goal_ids:
            return t, fails
        a = int(sol.policy(space.decode(np.array([s])))[0])
        assert a >= 0, "pi_O requested inside S_P"
        fails += int(rule.flags(dyn.rewards[s, a, :1], dyn.terminated[s, a, :1])[0])
        if dyn.terminated[s, a, 0]:
            return -1, fails
        s = int(dyn.next_states[s, a, 0])
    return -1, fails


def _ends_at_goal(sol, dyn, model, start_id, goal_ids) -> bool:
    """Whether pi_O's walk from a state ends the episode with the goal's reward (not a failure)."""
    space = FactoredSpace(model.sizes)
    s = int(start_id)
    for _ in range(500):
        a = int(sol.policy(space.decode(np.array([s])))[0])
        if dyn.terminated[s, a, 0]:
            return not bool(model.failure.flags(dyn.rewards[s, a, :1], dyn.terminated[s, a, :1])[0])
        s = int(dyn.next_states[s, a, 0])
    return False


def _cliff_walks(hide_failures: bool) -> tuple[int, int]:
    """Over ten noisy data sets: (states of S_P of ``cell``, cliff steps of pi_O from them)."""
    model = FactoredModel.from_dict(CLIFF_GRID)
    checked = stepped = 0
    for seed in range(10):
        data, dyn = _noisy_data(model, 10, 0.5, seed=seed)
        if hide_failures:
            data = Dataset(
                model,
                data.states,
                data.actions,
                data.next_states,
                data.rewards,
                data.terminated,
                data.episode,
                failed=np.zeros(len(data), dtype=bool),
            )
        sol = RecoveryMDP.build(model, data, "cell").solve(0.95)
        assert sol.method == "bfs"
        goal_ids = set(data.visited_ids.tolist())
        d = sol.by_ground_id("distance")
        for s in np.flatnonzero(d > 0).tolist():
            steps, fails = _walk(sol, dyn, model, s, goal_ids, 500)
            checked += 1
            stepped += fails
            if not hide_failures and fails == 0 and steps != d[s]:
                # the only other way out is the task's own goal on the way (a success)
                assert steps == -1 and _ends_at_goal(sol, dyn, model, s, goal_ids), (seed, s)
    return checked, stepped


def test_recovery_of_a_consistent_abstraction_never_steps_on_a_cliff():
    """Every state of S_P reaches S_D under pi_O in the true dynamics, and no step is a failure.

    ``cell = {row, col}`` drops only the goal, on which no cliff depends: the
    abstraction is consistent; the data (ten noisy demonstrations) holds cliff
    steps, whose teleport back to the start would be a shortcut to ``S_D``.
    """
    checked, stepped = _cliff_walks(hide_failures=False)
    assert checked > 50
    assert stepped == 0


def test_without_absorbing_failures_the_cliff_is_a_shortcut():
    """The same data with its failures hidden: pi_O uses the cliff's teleport (the bug guarded above)."""
    checked, stepped = _cliff_walks(hide_failures=True)
    assert checked > 50 and stepped > 0


@pytest.mark.parametrize(
    "domain, abstraction",
    [(CLIFF_GRID, "row"), (CLIFF_GRID, "cell"), (GYM_CLIFF, "col"), (GYM_CLIFF, "cell")],
    ids=["hazard-grid-cliff-row", "hazard-grid-cliff-cell", "gym-cliff-col", "gym-cliff-cell"],
)
def test_recovery_distances_and_values_equal_a_dense_reference_with_failures_absorbing(
    domain, abstraction
):
    """Every ground state: the solver's distances and values against the ground MDP built by hand."""
    model = FactoredModel.from_dict(domain)
    data, _ = _noisy_data(model, 40, 0.3, seed=2)
    flags = failure_steps(data)
    keep = [model.variable_index(v) for v in model.abstraction(abstraction)]
    P, R, goal = dense_recovery_mdp(
        model.sizes, model.n_actions, keep, data.states, data.actions, data.next_states, flags
    )
    gamma = 0.9
    V_ref = dense_value_iteration(P, R, gamma)[:-1]
    d_ref = bfs_distances(P, goal)
    mdp = RecoveryMDP.build(model, data, abstraction)
    sol = mdp.solve(gamma, method="vi")
    np.testing.assert_allclose(sol.by_ground_id("values"), V_ref, atol=1e-9)
    np.testing.assert_array_equal(sol.by_ground_id("distance"), d_ref)
    if mdp.deterministic:
        np.testing.assert_allclose(mdp.solve(gamma).by_ground_id("values"), V_ref, atol=1e-9)


def test_a_slippery_lake_values_equal_a_dense_reference_with_holes_absorbing():
    """Stochastic data: the failure probability enters the backup (FrozenLake, holes are failures)."""
    model = FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": True}},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "failure": {"end_reward_below": 1.0},
            "dbn": {"default": {"row": ["row", "col"], "col": ["row", "col"]}},
            "abstractions": {"cell": ["row", "col"], "row": ["row"]},
        }
    )
    data, _ = _noisy_data(model, 80, 0.5, seed=3)
    flags = failure_steps(data)
    assert flags.any()
    for abstraction in ("cell", "row"):
        keep = [model.variable_index(v) for v in model.abstraction(abstraction)]
        P, R, goal = dense_recovery_mdp(
            model.sizes, model.n_actions, keep, data.states, data.actions, data.next_states, flags
        )
        V_ref = dense_value_iteration(P, R, 0.95)[:-1]
        mdp = RecoveryMDP.build(model, data, abstraction)
        assert not mdp.deterministic
        sol = mdp.solve(0.95)
        np.testing.assert_allclose(sol.by_ground_id("values"), V_ref, atol=1e-9)
        np.testing.assert_array_equal(sol.by_ground_id("distance"), bfs_distances(P, goal))
        # a row of the abstract matrices sums to its share of non-failing transitions
        sums = np.concatenate([np.asarray(T.sum(axis=1)).ravel() for T in mdp.transitions])
        assert np.all(sums <= 1.0 + 1e-12) and np.any((sums > 0) & (sums < 1.0 - 1e-9))


def test_a_saved_solution_keeps_its_failures(tmp_path):
    """The archive stores the failure flags; the reader rebuilds the same substochastic matrices."""
    from factored_reco import RecoverySolution

    model = FactoredModel.from_dict(GYM_CLIFF)
    data, _ = _noisy_data(model, 30, 0.3, seed=4)
    sol = RecoveryMDP.build(model, data, "col").solve(0.95)
    back = RecoverySolution.load(sol.save(tmp_path / "col.npz"), model)
    np.testing.assert_array_equal(back.mdp.abstract.failed, sol.mdp.abstract.failed)
    for a, b in zip(back.mdp.transitions, sol.mdp.transitions):
        assert (a != b).nnz == 0
    np.testing.assert_array_equal(back.values, sol.values)
