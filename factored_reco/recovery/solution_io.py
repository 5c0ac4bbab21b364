"""Recovery solutions in the one file format (:mod:`factored_reco.data.archive`): writer and checked reader.

The reader rebuilds the :class:`~factored_reco.recovery.mdp.RecoveryMDP` and its
solution and checks every invariant against the model; it is given the two
classes (``RecoverySolution.load`` passes them), so that this module needs no
import of :mod:`factored_reco.recovery.mdp`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from factored_reco.data.abstract import AbstractData
from factored_reco.data.archive import _Archive, _guarded, _header, _model, _write_archive
from factored_reco.exceptions import FactoredRecoError
from factored_reco.model.space import AbstractionIndex, FactoredSpace

__all__ = ["write_solution", "read_solution"]


def _solution_arrays(solution, prefix: str) -> tuple[dict, dict[str, np.ndarray]]:
    mdp = solution.mdp
    ab = mdp.abstract
    rows, cols, probs, acts = [], [], [], []
    for a, P in enumerate(mdp.transitions):
        coo = P.tocoo()
        rows.append(coo.row.astype(np.int64))
        cols.append(coo.col.astype(np.int64))
        probs.append(coo.data.astype(np.float64))
        acts.append(np.full(coo.nnz, a, dtype=np.int64))
    meta = {
        "variables": list(mdp.variables),
        "gamma": float(solution.gamma),
        "method": solution.method,
        "iterations": int(solution.iterations),
        "residual": float(solution.residual),
        "converged": bool(getattr(solution, "converged", True)),
        "deterministic": bool(mdp.deterministic),
    }
    arrays = {
        "values": np.asarray(solution.values, dtype=np.float64),
        "distance": np.asarray(solution.distance),  # int16 or int32, as the solver stored it
        "policy_table": np.asarray(solution.policy_table),
        "goal": np.asarray(mdp.goal, dtype=bool),
        "abstract_states": np.asarray(ab.states, dtype=np.int64),
        "abstract_actions": np.asarray(ab.actions, dtype=np.int64),
        "abstract_next_states": np.asarray(ab.next_states, dtype=np.int64),
        "abstract_contexts": np.asarray(ab.contexts, dtype=np.int64),
        "transition_action": np.concatenate(acts),
        "transition_row": np.concatenate(rows),
        "transition_col": np.concatenate(cols),
        "transition_prob": np.concatenate(probs),
    }
    if ab.failed is not None:  # failures of the data: absorbing in the recovery MDP
        arrays["abstract_failed"] = np.asarray(ab.failed, dtype=bool)
    return meta, {prefix + k: v for k, v in arrays.items()}


def _first(mask: np.ndarray) -> tuple[int, int]:
    r, c = np.argwhere(mask)[0]
    return int(r), int(c)


def _check_solution(ar: _Archive, prefix: str, mdp, values, distance, policy, gamma, method):
    """Every invariant of a recovery solution, against its own MDP (Definition 1 of the paper).

    Values in [0, 1], 1 exactly on the goal, 0 where S_D is out of reach and at
    most ``gamma ** d`` elsewhere (``= gamma ** d`` for BFS solutions); distances
    are exactly the reverse-BFS distances over the transitions of positive
    probability; the policy is REQUEST exactly outside S_P and, in S_P, an
    action that moves one step closer (BFS) or that reaches S_D (VI).
    """
    goal = mdp.goal
    n, m = goal.shape
    if (
        not np.all(np.isfinite(values))
        or values.min(initial=0.0) < 0
        or values.max(initial=0.0) > 1
    ):
        bad = ~np.isfinite(values) | (values < 0) | (values > 1)
        r, c = _first(bad)
        raise ar.fail(
            f"{prefix}values[{r}, {c}] = {float(values[r, c])!r} is not a value in [0, 1]"
        )
    D = distance.astype(np.int64)
    for mask, what in (
        ((D == 0) != goal, "distance is 0 exactly on S_D (the goal)"),
        (goal & (values != 1.0), "values are 1 on S_D"),
        ((D < 0) & (values != 0.0), "values are 0 where S_D is out of reach (distance -1)"),
        ((D > 0) != (policy >= 0), "the policy acts exactly on S_P (distance > 0)"),
    ):
        if mask.any():
            r, c = _first(mask)
            raise ar.fail(
                f"{prefix}: entry [{r}, {c}] breaks the invariant that {what} "
                f"(goal {bool(goal[r, c])}, distance {int(D[r, c])}, value {float(values[r, c])!r}, "
                f"policy {int(policy[r, c])}); the file is damaged"
            )
    bound = np.zeros((n, m))
    reach = D >= 0
    bound[reach] = np.power(gamma, D[reach].astype(np.float64))
    if method == "bfs":
        bad = reach & ~np.isclose(values, bound, rtol=1e-12, atol=0.0)
        what = "values are gamma ** distance (a BFS solution)"
    else:
        bad = reach & (values > bound * (1 + 1e-12))
        what = "values are at most gamma ** distance"
    if bad.any():
        r, c = _first(bad)
        raise ar.fail(
            f"{prefix}: entry [{r}, {c}] breaks the invariant that {what} "
            f"(value {float(values[r, c])!r}, distance {int(D[r, c])}, gamma {gamma}); the file is damaged"
        )
    del bound
    # distances: d(s) <= d(s') + 1 on every positive-probability move from a non-goal pair, and
    # some move reaches d(s) - 1 (together: exactly the reverse-BFS distances); the policy's
    # action moves one step closer (BFS) or reaches S_D with positive probability (VI)
    witness = goal | (D < 0)
    big = np.iinfo(np.int64).max // 4
    Dn = np.where(D >= 0, D, big)
    for a, P in enumerate(mdp.transitions):
        P = P.tocsr()
        degree = np.diff(P.indptr)
        rows = np.repeat(np.arange(n), degree)
        cols = P.indices.astype(np.int64)
        has = np.flatnonzero(degree)  # rows with at least one move, in order
        starts = P.indptr[has]
        step = max(1, (1 << 22) // max(len(rows), 1))
        for c0 in range(0, m, step):
            sl = slice(c0, min(m, c0 + step))
            okrow = np.zeros((n, sl.stop - sl.start), dtype=bool)
            if len(rows):
                dr, dc = Dn[rows, sl], Dn[cols, sl]
                bad = ~goal[rows, sl] & (dc < big) & (dr > dc + 1)
                if bad.any():
                    e, c = _first(bad)
                    raise ar.fail(
                        f"{prefix}distance[{int(rows[e])}, {c0 + c}] = {int(D[rows[e], c0 + c])}, "
                        f"but action {a} moves to abstract state {int(cols[e])} at distance "
                        f"{int(D[cols[e], c0 + c])}; the distances are not the BFS distances "
                        "(the file is damaged)"
                    )
                hit = (dr < big) & (dc == dr - 1)
                witness[has, sl] |= np.logical_or.reduceat(hit, starts, axis=0)
                ok = hit if method == "bfs" else dc < big
                okrow[has] = np.logical_or.reduceat(ok, starts, axis=0)
            badp = (policy[:, sl] == a) & ~okrow
            if badp.any():
                r, c = _first(badp)
                need = "one step closer to" if method == "bfs" else "towards"
                raise ar.fail(
                    f"{prefix}policy_table[{r}, {c0 + c}] = {a} does not move {need} S_D "
                    "(the file is damaged)"
                )
    if not witness.all():
        r, c = _first(~witness)
        raise ar.fail(
            f"{prefix}distance[{r}, {c}] = {int(D[r, c])}, but no move reaches distance "
            f"{int(D[r, c]) - 1}; the distances are not the BFS distances (the file is damaged)"
        )


def _bellman_check(ar: _Archive, prefix: str, mdp, values, distance, gamma, residual) -> None:
    """A converged value-iteration solution satisfies ``V = gamma max_a P_a V`` off the goal."""
    rec = distance > 0
    if not rec.any():
        return
    best = np.zeros_like(values)
    for P in mdp.transitions:
        np.maximum(best, gamma * (P.tocsr() @ values), out=best)
    err = np.abs(np.where(rec, best - values, 0.0))
    tol = max(10.0 * residual, 1e-9)
    if err.max() > tol:
        r, c = _first(err > tol)
        raise ar.fail(
            f"{prefix}values[{r}, {c}] = {float(values[r, c])!r} is not the value-iteration fixed point "
            f"(Bellman error {err[r, c]:.3g} > {tol:.3g}); the file is damaged"
        )


def _load_solution_part(
    ar: _Archive, model, meta: Any, prefix: str, where: str, data=None, *, classes
):
    """One solution of an archive (members under ``prefix``); ``classes``: ``(RecoveryMDP, RecoverySolution)``."""
    import scipy.sparse as sp

    RecoveryMDP, RecoverySolution = classes

    if not isinstance(meta, dict):
        raise ar.fail(f"metadata {where} must be a table; got {type(meta).__name__}")
    variables = ar.field(meta, "variables", list, where)
    try:
        names = model.abstraction(list(variables))
    except FactoredRecoError as exc:
        raise ar.fail(f"metadata {where}.variables: {exc}") from None
    if list(names) != list(variables):
        raise ar.fail(f"metadata {where}.variables {variables} are not in model order")
    gamma = ar.number(meta, "gamma", where, 0.0, 1.0)
    method = ar.field(meta, "method", str, where)
    if method not in ("bfs", "vi"):
        raise ar.fail(f"metadata {where}.method is {method!r}; expected 'bfs' or 'vi'")
    deterministic = bool(ar.field(meta, "deterministic", bool, where))
    iterations = ar.field(meta, "iterations", int, where)
    if iterations < 0:
        raise ar.fail(f"metadata {where}.iterations = {iterations} is negative")
    residual = ar.number(meta, "residual", where, 0.0, math.inf, open_=False)
    converged = meta.get("converged", True)
    if not isinstance(converged, bool):
        raise ar.fail(f"metadata {where}.converged must be true or false; got {converged!r}")
    index = AbstractionIndex(FactoredSpace(model.sizes), [model.variable_index(n) for n in names])
    n, m, A = index.n_abstract, index.n_context, model.n_actions
    shape = (n, m)
    values = ar.array(prefix + "values", "f", 2, shape).astype(np.float64)
    distance = ar.array(prefix + "distance", "iu", 2, shape)
    ar.ints_in(prefix + "distance", distance, -1, n * m)
    policy = ar.array(prefix + "policy_table", "iu", 2, shape)
    ar.ints_in(prefix + "policy_table", policy, -1, A - 1)
    goal = ar.array(prefix + "goal", "b", 2, shape)
    ab = {}
    for key, high in (
        ("states", n - 1),
        ("actions", A - 1),
        ("next_states", n - 1),
        ("contexts", m - 1),
    ):
        arr = ar.array(prefix + "abstract_" + key, "iu", 1)
        ab[key] = ar.ints_in(prefix + "abstract_" + key, arr, 0, high)
    if prefix + "abstract_failed" in ar.arrays:
        ab["failed"] = ar.array(prefix + "abstract_failed", "b", 1)
    if len({len(v) for v in ab.values()}) != 1:
        raise ar.fail(f"arrays {prefix}abstract_* have different lengths")
    t_act = ar.ints_in(
        prefix + "transition_action", ar.array(prefix + "transition_action", "iu", 1), 0, A - 1
    )
    t_row = ar.ints_in(
        prefix + "transition_row", ar.array(prefix + "transition_row", "iu", 1), 0, n - 1
    )
    t_col = ar.ints_in(
        prefix + "transition_col", ar.array(prefix + "transition_col", "iu", 1), 0, n - 1
    )
    t_prob = ar.array(prefix + "transition_prob", "f", 1)
    if not (len(t_act) == len(t_row) == len(t_col) == len(t_prob)):
        raise ar.fail(f"arrays {prefix}transition_* have different lengths")
    if not np.all((t_prob > 0) & (t_prob <= 1)):
        raise ar.fail(f"array {prefix}transition_prob holds values outside (0, 1]")
    if data is not None:
        # an agent's solutions belong to its data set: the same abstract data
        own = data.abstract(names)
        for key in ("states", "actions", "next_states", "contexts"):
            if not np.array_equal(ab[key], getattr(own, key)):
                raise ar.fail(
                    f"array {prefix}abstract_{key} does not match the saved data set "
                    f"abstracted to {', '.join(names)} (the file is damaged)"
                )
    abstract = AbstractData(variables=names, index=index, n_actions=A, **ab)
    # the transitions are the maximum-likelihood estimates of the abstract data (Definition 1)
    rebuilt = _abstract_transitions(abstract, n, A, _always_ending(model))
    order = np.lexsort((t_col, t_row, t_act))
    stored = (t_act[order], t_row[order], t_col[order])
    if (
        len(order) != len(rebuilt[0])
        or not all(np.array_equal(x, y) for x, y in zip(stored, rebuilt[:3]))
        or not np.allclose(t_prob[order], rebuilt[3], rtol=1e-12, atol=0)
    ):
        raise ar.fail(
            f"arrays {prefix}transition_* are not the maximum-likelihood transitions of "
            f"{prefix}abstract_* (the file is damaged)"
        )
    if deterministic != rebuilt[4]:
        raise ar.fail(
            f"metadata {where}.deterministic = {deterministic} does not match the transitions"
        )
    if method == "bfs" and not deterministic:
        raise ar.fail(f"metadata {where}.method is 'bfs' but the transitions are stochastic")
    expected_goal = np.zeros(shape, dtype=bool)
    expected_goal[ab["states"], ab["contexts"]] = True
    if not np.array_equal(goal, expected_goal):
        r, c = _first(goal != expected_goal)
        raise ar.fail(
            f"array {prefix}goal[{r}, {c}] = {bool(goal[r, c])} does not match the abstract data "
            "(S_D is where the data has transitions)"
        )
    transitions = [
        sp.csr_matrix((t_prob[t_act == a], (t_row[t_act == a], t_col[t_act == a])), shape=(n, n))
        for a in range(A)
    ]
    mdp = RecoveryMDP(model, abstract, goal.astype(bool), transitions, deterministic)
    _check_solution(ar, prefix, mdp, values, distance, policy, gamma, method)
    if method == "vi" and converged:
        _bellman_check(ar, prefix, mdp, values, distance, gamma, residual)
    sol = RecoverySolution(
        mdp=mdp,
        gamma=gamma,
        values=values,
        distance=distance if distance.dtype in (np.int16, np.int32) else distance.astype(np.int32),
        policy_table=policy,
        method=method,
        iterations=iterations,
        residual=residual,
        converged=converged,
    )
    return sol


def _always_ending(model) -> list[int]:
    """The actions the model declares to always end the episode (no transitions in a recovery MDP)."""
    if model.dbn is None:
        return []
    return [model.action_index(a) for a in model.dbn.always_ending()]


def _abstract_transitions(abstract, n: int, A: int, ends=()):
    """``(action, row, col, prob, deterministic)`` of the MLE transitions, sorted, as RecoveryMDP.build makes them."""
    s, a, s2, prob, deterministic = abstract.recovery_transitions(exclude=ends)
    order = np.lexsort((s2, s, a))
    return a[order], s[order], s2[order], prob[order], deterministic


def write_solution(solution, path):
    """Write a recovery solution (its MDP, values, distances, policy) to ``path``; returns the path."""
    meta = _header("recovery_solution", solution.mdp.model)
    meta["solution"], arrays = _solution_arrays(solution, "")
    return _write_archive(path, meta, arrays)


def read_solution(path, model, classes, loader: str = "load_solution"):
    """The solution a file of :func:`write_solution` holds, every invariant checked.

    ``classes`` is ``(RecoveryMDP, RecoverySolution)``; ``loader`` names the
    caller in the message for a file of another kind.
    """
    model = _model(model)

    def load():
        ar = _Archive(path)
        ar.require_kind(("recovery_solution",), loader)
        ar.check_model(model)
        sol = _load_solution_part(
            ar, model, ar.meta.get("solution"), "", "solution", classes=classes
        )
        ar.verify_checksum()
        return sol

    return _guarded(path, load)
