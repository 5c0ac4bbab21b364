"""Re-solving a recovery MDP after data was added, reusing the old solution where it can.

The ground recovery MDP is one copy of the abstract MDP per *context* (the
non-abstracted variables), the copies differing only in their goal columns
``G[:, c]``. When added transitions leave the abstract transition matrices
unchanged (every added ``(s_bar, a, s_bar')`` was already seen, from a
``(s_bar, a)`` with one outcome), only the contexts that gained a goal state
change: those columns are solved again and the others kept. Where the
expert's action counts changed the tie-break order of an abstract state, its
policy row is recomputed in every context (deterministic data), or the MDP is
solved again (stochastic data, whose greedy policy ranks values). Any other
change (a new abstract transition, a new outcome) solves the whole MDP again.

Every path gives what a from-scratch :meth:`RecoveryMDP.solve` on the enlarged
data gives: the same distances and policy, the same values (deterministic
data: exactly ``gamma ** d``; stochastic data: within the solver's tolerance).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from factored_reco.recovery.mdp import RecoveryMDP, RecoverySolution
from factored_reco.recovery.solve import (
    _closer_actions,
    _deterministic_recovery,
    _stochastic_recovery,
)

__all__ = ["update_solution", "UPDATE_KINDS"]

#: How :func:`update_solution` produced a solution: nothing changed, some contexts
#: (columns) re-solved, or the whole MDP solved again.
UPDATE_KINDS = ("unchanged", "columns", "full")


def _same_transitions(a: list, b: list) -> bool:
    if len(a) != len(b):
        return False
    for P, Q in zip(a, b):
        if P.shape != Q.shape or P.nnz != Q.nnz:
            return False
        if P.nnz and (P != Q).nnz:
            return False
    return True


def _policy_rows(mdp: RecoveryMDP, distance: np.ndarray, rows: np.ndarray, dtype) -> np.ndarray:
    """Deterministic recovery policy of the abstract ``rows`` in every context.

    The most preferred action (the MDP's tie-break order) whose successor is
    one step closer to ``S_D``; :data:`REQUEST` where the pair is in ``S_D`` or
    cannot reach it.
    """
    order = mdp.action_priority()[rows]  # (r, A): the actions, most preferred first
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(order.shape[1])[None, :], axis=1)
    mats = [P[rows] for P in mdp.transitions]
    closer, _ = _closer_actions(mats, distance, distance[rows], rank, dtype)
    return closer


def update_solution(
    old: RecoverySolution,
    mdp: RecoveryMDP,
    *,
    method: str = "auto",
    tol: float = 1e-12,
    max_iter: int = 100_000,
) -> tuple[RecoverySolution, dict]:
    """Solve ``mdp`` (the same abstraction on enlarged data) reusing ``old``.

    Parameters
    ----------
    old : RecoverySolution
        The solution on the data before the update.
    mdp : RecoveryMDP
        The recovery MDP of the same abstraction on the enlarged data.
    method, tol, max_iter
        As :meth:`RecoveryMDP.solve`.

    Returns
    -------
    solution : RecoverySolution
    info : dict
        ``kind`` (one of :data:`UPDATE_KINDS`), ``columns`` (contexts solved
        again), ``rows`` (abstract states whose policy row was recomputed) and
        ``seconds``.
    """
    t0 = time.perf_counter()
    gamma = old.gamma
    old_mdp = old.mdp

    def full(reason: str):
        sol = mdp.solve(gamma, method=method, tol=tol, max_iter=max_iter)
        return sol, {
            "kind": "full",
            "reason": reason,
            "columns": mdp.n_context,
            "rows": 0,
            "seconds": time.perf_counter() - t0,
        }

    if old_mdp.variables != mdp.variables or old.distance.shape != mdp.goal.shape:
        return full("another abstraction")
    use_bfs = method == "bfs" or (method == "auto" and mdp.deterministic)
    if ("bfs" if use_bfs else "vi") != old.method:
        return full("the solver changed (the data became stochastic)")
    if not _same_transitions(old_mdp.transitions, mdp.transitions):
        return full("new abstract transitions")
    cols = np.flatnonzero((mdp.goal != old_mdp.goal).any(axis=0))
    prio_old, prio_new = old_mdp.action_priority(), mdp.action_priority()
    rows = np.flatnonzero((prio_old != prio_new).any(axis=1))
    if len(rows) and not use_bfs:
        return full("the expert's action order changed (stochastic data)")
    # a BFS solution's values are gamma ** distance, computed on first access: keep None
    values = None if use_bfs else old.values
    distance, policy = old.distance, old.policy_table
    iterations, residual = old.iterations, old.residual
    if len(cols):
        goal = np.ascontiguousarray(mdp.goal[:, cols])
        dtype = old.policy_table.dtype
        if use_bfs:
            d, p = _deterministic_recovery(mdp.transitions, goal, prio_new, dtype)
        else:
            v, d, p, iterations, residual = _stochastic_recovery(
                mdp.transitions, goal, prio_new, gamma, tol, max_iter, dtype
            )[:5]
            if iterations >= max_iter:  # let the full solve warn and report it
                return full("value iteration did not converge on the new columns")
            values = values.copy()
            values[:, cols] = v
        distance = distance.astype(np.result_type(distance.dtype, d.dtype), copy=True)
        distance[:, cols] = d
        policy = policy.copy()
        policy[:, cols] = p
    if len(rows):
        if policy is old.policy_table:
            policy = policy.copy()
        policy[rows] = _policy_rows(mdp, distance, rows, policy.dtype)
    kind = "columns" if len(cols) or len(rows) else "unchanged"
    sol = dataclasses.replace(
        old,
        mdp=mdp,
        values=values,
        distance=distance,
        policy_table=policy,
        iterations=iterations,
        residual=residual,
        _flat_cache={},
    )
    return sol, {
        "kind": kind,
        "reason": "",
        "columns": int(len(cols)),
        "rows": int(len(rows)),
        "seconds": time.perf_counter() - t0,
    }
