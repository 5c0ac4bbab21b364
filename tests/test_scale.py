"""Batched recovery solves against the explicitly built ground recovery MDP (grid taxi).

The reference here enumerates every ground state, builds one ground CSR matrix
per action from Definition 1 (SPEC.md), and solves it with plain value
iteration and scipy's own BFS; it shares no code with the abstract solvers.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from factored_reco import RecoveryMDP
from factored_reco.data.collection import collect_grid_taxi
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.recovery.mdp import REQUEST

GAMMA = 0.95


def ground_recovery(model, data, variables):
    """Ground recovery MDP: per-action CSR over the ground states, the goal mask, expert counts."""
    space_sizes = model.sizes
    S = int(np.prod(space_sizes))
    keep = [model.variable_index(v) for v in variables]
    mult = np.array([int(np.prod(space_sizes[i + 1 :])) for i in range(len(space_sizes))])
    ids = np.arange(S)
    vals = (ids[:, None] // mult) % space_sizes  # every ground state
    sizes_k = space_sizes[keep]
    amult = np.array([int(np.prod(sizes_k[i + 1 :])) for i in range(len(keep))])
    sbar = vals[:, keep] @ amult
    n_abs = int(np.prod(sizes_k))
    d_sbar = data.states[:, keep] @ amult
    d_next = data.next_states[:, keep] @ amult
    A = model.n_actions
    # maximum-likelihood abstract transitions, pooled over contexts
    key = (data.actions * n_abs + d_sbar) * n_abs + d_next
    uk, cnt = np.unique(key, return_counts=True)
    sa, nxt = np.divmod(uk, n_abs)
    tot = np.bincount(sa, weights=cnt, minlength=A * n_abs)
    prob = cnt / tot[sa]
    goal = np.zeros(S, dtype=bool)
    goal[data.states @ mult] = True
    mats = []
    for a in range(A):
        sel = sa // n_abs == a
        src_abs, dst_abs, p = sa[sel] % n_abs, nxt[sel], prob[sel]
        order = np.argsort(src_abs, kind="stable")
        src_abs, dst_abs, p = src_abs[order], dst_abs[order], p[order]
        start = np.searchsorted(src_abs, np.arange(n_abs))
        count = np.searchsorted(src_abs, np.arange(n_abs), side="right") - start
        c = count[sbar] * ~goal  # goal rows: no transitions (value held at 1)
        rows = np.repeat(ids, c)
        k = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        entry = start[sbar][rows] + k
        # the next ground state: the abstracted variables replaced, the others kept
        nv = vals[rows].copy()
        nv[:, keep] = (dst_abs[entry][:, None] // amult) % sizes_k
        mats.append(sp.csr_matrix((p[entry], (rows, nv @ mult)), shape=(S, S)))
    counts = np.zeros((n_abs, A), dtype=np.int64)
    np.add.at(counts, (d_sbar, data.actions), 1)
    return mats, goal, sbar, counts, vals


def reference_solution(mats, goal):
    S = len(goal)
    V = goal.astype(float)
    for _ in range(20_000):
        new = np.max([GAMMA * (M @ V) for M in mats], axis=0)
        new[goal] = 1.0
        done = np.max(np.abs(new - V)) < 1e-14
        V = new
        if done:
            break
    # exact distances: BFS from a super source over the reversed support graph
    sup = sum(M.astype(bool).astype(np.int8) for M in mats).tocoo()
    rev = sp.csr_matrix(
        (
            np.ones(sup.nnz + goal.sum()),
            (np.r_[sup.col, np.full(goal.sum(), S)], np.r_[sup.row, np.flatnonzero(goal)]),
        ),
        shape=(S + 1, S + 1),
    )
    d = shortest_path(rev, method="D", unweighted=True, indices=S)[:S] - 1
    dist = np.where(np.isfinite(d), d, -1).astype(np.int64)
    return V, dist


def check_against_ground(taxi, n_traj, seed, abstraction):
    data = collect_grid_taxi(taxi, n_traj, seed=seed)
    model = taxi.model()
    mdp = RecoveryMDP.build(model, data, abstraction)
    sol = mdp.solve(GAMMA)
    mats, goal, sbar, counts, vals = ground_recovery(model, data, model.abstraction(abstraction))
    V_ref, d_ref = reference_solution(mats, goal)
    V, d, pol = sol.value(vals), sol.steps_to_data(vals), sol.policy(vals)
    np.testing.assert_allclose(V, V_ref, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(sol.recoverable(vals), d_ref > 0)
    assert (pol[d_ref <= 0] == REQUEST).all()
    # the policy is greedy w.r.t. the reference values on S_P ...
    Q = np.stack([GAMMA * (M @ V_ref) for M in mats])
    sp_ = np.flatnonzero(d_ref > 0)
    np.testing.assert_allclose(Q[pol[sp_], sp_], V_ref[sp_], atol=1e-9)
    if mdp.deterministic:
        # ... and among the actions that bring S_D one step closer it is the one the
        # expert took most often from s_bar (then the lowest index)
        reach = np.where(d_ref >= 0, d_ref, 10**9)
        ok = np.zeros((len(mats), len(goal)), dtype=bool)
        for a, M in enumerate(mats):
            nxt = (
                M.indices[M.indptr[:-1].clip(max=M.nnz - 1)] if M.nnz else np.zeros(len(goal), int)
            )
            has = np.diff(M.indptr) > 0
            ok[a] = has & (reach[nxt] == d_ref - 1)
        pref = np.argsort(-counts[sbar], axis=1, kind="stable")  # (S, A)
        first = np.argmax(np.take_along_axis(ok.T, pref, axis=1), axis=1)
        want = pref[np.arange(len(goal)), first]
        np.testing.assert_array_equal(pol[sp_], want[sp_])
    return mdp, sol


CASES = [
    # (width, height, locations, destinations, trajectories): 1.2e4 .. 1.1e5 ground states;
    # {y, x} has more than 64 contexts in all but the first (several bit words per row)
    (10, 10, 5, 4, 30),
    (20, 20, 9, 8, 150),
    (40, 30, 12, 7, 400),
]


@pytest.mark.parametrize("abstraction", ["xy", "xyp"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}x{c[1]}-{c[2]}-{c[3]}")
def test_deterministic_batched_solve_equals_ground_reference(case, abstraction):
    W, H, P, G, n = case
    taxi = GridTaxi.random(W, H, P, G, wall_density=0.35, seed=W)
    mdp, sol = check_against_ground(taxi, n, seed=1, abstraction=abstraction)
    assert mdp.deterministic and sol.method == "bfs"
    assert 0 < sol.n_recoverable and 0 < sol.n_unrecoverable


@pytest.mark.parametrize("abstraction", ["xy", "xyp"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}x{c[1]}-{c[2]}-{c[3]}")
def test_stochastic_batched_solve_equals_ground_reference(case, abstraction):
    W, H, P, G, n = case
    taxi = GridTaxi.random(W, H, P, G, wall_density=0.35, slip=0.2, seed=W)
    mdp, sol = check_against_ground(taxi, n, seed=2, abstraction=abstraction)
    assert not mdp.deterministic and sol.method == "vi"
    assert sol.iterations > 0 and sol.residual * GAMMA / (1 - GAMMA) <= 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("slip", [0.0, 0.2], ids=["deterministic", "stochastic"])
def test_memory_of_a_million_state_solve(slip):
    """Build + solve at 10^6 ground states allocate at most 160 MB at peak (traced by numpy).

    One byte per ground state is 1 MB here; the float64 values alone take 8 MB, and
    value iteration holds a few value-sized arrays at once.
    """
    taxi = GridTaxi.random(100, 100, 19, 5, slip=slip, seed=0)
    assert taxi.n_states == 1_000_000
    data = collect_grid_taxi(taxi, 1000, seed=0)
    data.visited_ids  # noqa: B018 - cached on the data set, not part of the solve
    for abstraction in ("xy", "xyp"):
        tracemalloc.start()
        try:
            sol = RecoveryMDP.build(taxi.model(), data, abstraction).solve(GAMMA)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert sol.n_recoverable > 0
        assert peak <= 160 * 2**20, f"{abstraction}: peak {peak / 2**20:.0f} MB"


def test_scaling_doc_example_prints_what_it_shows():
    """docs/scaling.md: its example runs and prints the output shown."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "scaling.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, flags=re.S)[0]
    shown = re.search(r"which prints\n\n```text\n(.*?)```", text, flags=re.S).group(1)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert out == shown


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stochastic_solver_with_heavy_self_loops_and_many_row_blocks(seed):
    """Self-loop elimination and block Gauss-Seidel sweeps keep the plain fixed point.

    A random sparse MDP whose actions mostly stay put (self-loops up to 0.95), with
    700 goal columns so that the sweeps run over several row blocks, in a row order
    unrelated to the distances. Reference: plain synchronous value iteration.
    """
    from factored_reco.recovery.solve import _stochastic_recovery
    from factored_reco.solvers import shortest_path_lengths, value_iteration

    rng = np.random.default_rng(seed)
    n, m, A = 400, 700, 4
    mats = []
    for _ in range(A):
        succ = rng.integers(0, n, size=(n, 2))
        p_self = rng.uniform(0.0, 0.95, size=n) * (rng.random(n) < 0.7)
        w = rng.dirichlet([1.0, 1.0], size=n) * (1 - p_self)[:, None]
        rows = np.repeat(np.arange(n), 3)
        cols = np.column_stack([np.arange(n), succ]).ravel()
        vals = np.column_stack([p_self, w]).ravel()
        M = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
        M.eliminate_zeros()
        drop = rng.random(n) < 0.1  # unseen (s_bar, a): an empty row
        M = sp.csr_matrix(sp.diags((~drop).astype(float)) @ M)
        mats.append(M)
    goal = rng.random((n, m)) < 0.01
    priority = np.argsort(rng.random((n, A)), axis=1)
    V, d, pol, sweeps, residual = _stochastic_recovery(
        mats, goal, priority, GAMMA, 1e-12, 100_000, np.int8
    )
    ref = value_iteration(mats, gamma=GAMMA, fixed=goal, tol=1e-13)
    assert ref.converged and residual * GAMMA / (1 - GAMMA) <= 1e-12
    # the self-loop-free operator and block Gauss-Seidel settle in clearly fewer sweeps
    # than plain value iteration (about half here; without the rescaling, more than it)
    assert sweeps < 0.75 * ref.iterations
    np.testing.assert_allclose(V, ref.values, atol=1e-9, rtol=0)
    d_ref = shortest_path_lengths(mats, goal)
    np.testing.assert_array_equal(d, d_ref)
    assert ((V > 0) == (d_ref >= 0)).all()
    assert (pol[d_ref <= 0] == -1).all() and (pol[d_ref > 0] >= 0).all()
    # greedy: the chosen action backs the value up (where values rank the actions)
    Q = np.stack([GAMMA * (M @ ref.values) for M in mats])
    i, j = np.nonzero((d_ref > 0) & (ref.values > 1e-10))
    np.testing.assert_allclose(Q[pol[i, j], i, j], ref.values[i, j], atol=1e-9)
