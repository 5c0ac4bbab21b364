"""Recovery MDPs at scale: the batched abstract solver against ground-matrix solvers.

Run by ``make bench`` (``.venv/bin/python benchmarks/bench_recovery.py``); writes
``benchmarks/results.md``. For grid-taxi domains of 10^3 .. 10^7 ground states,
the abstractions ``{y, x}`` and ``{y, x, passenger}``, deterministic and slippery
(``slip = 0.2``) dynamics and expert data from sparse to covering, it measures

- ``RecoveryMDP.build`` and ``.solve`` (wall time, best of two runs up to 10^6
  states) and their peak traced memory (``tracemalloc``, a separate run);
- baseline 1: the ground recovery MDP built explicitly as one CSR matrix per
  action (``kron(abstract, identity)`` plus the sink), solved by the project's
  vectorized :func:`~factored_reco.solvers.value_iteration`;
- baseline 2: pymdptoolbox's ``ValueIteration`` on the same matrices, with the
  two setup steps that are quadratic in the state count replaced (see
  :func:`patched_mdptoolbox`); the unpatched constructor is timed at 10^3 and
  10^4 states.

Every baseline result is checked against the batched solution (max value
difference). A baseline is skipped where its estimated time exceeds 5 minutes
or its matrices would not fit in memory; the table says so.

Examples
--------
``python benchmarks/bench_recovery.py --quick`` (sizes up to 10^5, about a
minute) or ``--max-states 1000000``.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import resource
import sys
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from factored_reco import RecoAgent, RecoveryMDP  # noqa: E402
from factored_reco.data.collection import collect_grid_taxi  # noqa: E402
from factored_reco.envs.grid_taxi import GridTaxi  # noqa: E402
from factored_reco.recovery.solve import _eliminate_self_loops, _gauss_seidel_sweep, _row_blocks  # noqa: E402
from factored_reco.solvers import value_iteration  # noqa: E402

GAMMA = 0.95
TOL = 1e-12  # RecoveryMDP.solve's default; the baselines stop on the same rule
BASELINE_BUDGET_S = 300.0
#: (width, height, locations, destinations) per size
SIZES = {
    10**3: (10, 10, 4, 2),
    10**4: (25, 20, 4, 4),
    10**5: (50, 50, 7, 5),
    10**6: (100, 100, 19, 5),
    10**7: (100, 100, 39, 25),
    10**8: (100, 100, 124, 80),
}
#: the largest size runs the medium data set only (deterministic: both abstractions)
HUGE = 10**8


def data_levels(n_states: int) -> dict[str, int]:
    """Expert trajectories: sparse, medium, covering."""
    return {
        "sparse": 10,
        "medium": max(30, n_states // 10_000),
        "covering": max(100, n_states // 1_000),
    }


@dataclass
class Row:
    states: int
    dynamics: str
    abstraction: str
    data: str
    trajectories: int
    transitions: int
    in_data: float
    recoverable: float
    method: str = ""
    sweeps: int = 0
    build_s: float = float("nan")
    solve_s: float = float("nan")
    peak_mb: float = float("nan")
    ground_build_s: float | None = None
    ground_vi_s: float | None = None
    ground_sweeps: int | None = None
    mdpt_s: float | None = None
    baseline_note: str = ""
    max_diff: float | None = None
    plain_sweeps: int | None = None
    plain_s: float | None = None
    plain_diff: float | None = None
    sweep: dict | None = None
    notes: list = field(default_factory=list)

    @property
    def ours_s(self) -> float:
        return self.build_s + self.solve_s


# ----------------------------------------------------------------- baselines


def ground_matrices(mdp: RecoveryMDP) -> list[sp.csr_matrix]:
    """The ground recovery MDP as explicit ``(S + 1) x (S + 1)`` CSR matrices (last state: the sink).

    Ground states are ordered ``s_bar * n_context + context`` (a relabeling of
    the ground ids). Rows of ``S_D`` and of unseen ``(s_bar, a)`` move to the
    sink with probability 1; the sink loops; all rows are stochastic, as
    pymdptoolbox requires.
    """
    n, m = mdp.n_abstract, mdp.n_context
    S = n * m
    goal = mdp.goal.ravel()
    mats = []
    for T in mdp.transitions:
        K = sp.kron(sp.csr_matrix(T), sp.identity(m, format="csr"), format="csr")
        K = sp.csr_matrix(K.multiply(~goal[:, None]))  # S_D rows: no abstract move
        K.eliminate_zeros()
        to_sink = np.flatnonzero(np.diff(K.indptr) == 0)
        sink = sp.csr_matrix(
            (np.ones(len(to_sink) + 1), (np.r_[to_sink, S], np.full(len(to_sink) + 1, S))),
            shape=(S + 1, S + 1),
        )
        K.resize((S + 1, S + 1))
        mats.append(sp.csr_matrix(K + sink))
        del K, sink
    return mats


def ground_rewards(mdp: RecoveryMDP) -> np.ndarray:
    """Reward 1 for any action from a state of ``S_D`` (then the sink), else 0."""
    return np.r_[mdp.goal.ravel().astype(np.float64), 0.0]


def patched_mdptoolbox():
    """pymdptoolbox's ``ValueIteration`` with its two quadratic setup steps replaced.

    - ``mdptoolbox.util.check`` tests ``(P >= 0).all()`` on each sparse matrix,
      which materializes an ``S x S`` boolean matrix of True entries (74.5 GiB at
      10^5 states); the replacement checks shape, ``P.data >= 0`` and the row
      sums in ``O(nnz)``.
    - ``ValueIteration._boundIter`` (the a-priori bound on the number of sweeps)
      extracts every column of every matrix in a Python loop, ``O(S^2 A)``; it
      is skipped, and ``max_iter`` is the cap given (the solver still stops on
      its own epsilon rule).

    Nothing else changes: the iterations are pymdptoolbox's own ``run``.
    """
    import mdptoolbox.mdp
    import mdptoolbox.util

    def sparse_check(P, R):
        S = P[0].shape[0]
        for M in P:
            if M.shape != (S, S):
                raise ValueError("P must be square")
            if (M.data < 0).any():
                raise ValueError("P must be non-negative")
            if np.abs(np.asarray(M.sum(axis=1)).ravel() - 1).max() > 10 * np.spacing(1.0):
                raise ValueError("P must be row-stochastic")

    class ValueIterationLarge(mdptoolbox.mdp.ValueIteration):
        def _boundIter(self, epsilon):  # noqa: N802 - pymdptoolbox's name
            pass

    original = mdptoolbox.util.check
    mdptoolbox.util.check = sparse_check
    return ValueIterationLarge, lambda: setattr(mdptoolbox.util, "check", original)


def unpatched_constructor_seconds(S: int) -> float:
    """Seconds of pymdptoolbox's own ``ValueIteration(P, R, ...)`` constructor on a random S-state MDP."""
    import warnings

    import mdptoolbox.mdp

    rng = np.random.default_rng(0)
    P = [
        sp.csr_matrix((np.ones(S), (np.arange(S), rng.integers(0, S, size=S))), shape=(S, S))
        for _ in range(6)
    ]
    R = np.zeros(S)
    R[: max(S // 100, 1)] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        mdptoolbox.mdp.ValueIteration(P, R, GAMMA, epsilon=TOL)
        return time.perf_counter() - t0


def run_baselines(mdp: RecoveryMDP, sol, row: Row, est: dict) -> None:
    """Ground CSR value iteration and pymdptoolbox on the same matrices, checked against ``sol``."""
    t0 = time.perf_counter()
    mats = ground_matrices(mdp)
    R = ground_rewards(mdp)
    row.ground_build_s = time.perf_counter() - t0
    ours = sol.values.ravel()
    t0 = time.perf_counter()
    res = value_iteration(mats, R[None, :], GAMMA, tol=TOL, max_iter=100_000)
    row.ground_vi_s = time.perf_counter() - t0
    row.ground_sweeps = res.iterations
    diff = float(np.abs(res.values[:-1] - ours).max())
    del res
    gc.collect()
    if est.get("mdpt_skip"):
        row.baseline_note = est["mdpt_skip"]
    else:
        VI, restore = patched_mdptoolbox()
        try:
            t0 = time.perf_counter()
            vi = VI(mats, R, GAMMA, epsilon=TOL, max_iter=100_000)
            vi.run()
            row.mdpt_s = time.perf_counter() - t0
            diff = max(diff, float(np.abs(np.asarray(vi.V)[:-1] - ours).max()))
            del vi
        except MemoryError:
            row.baseline_note = "pymdptoolbox: MemoryError"
        finally:
            restore()
    row.max_diff = diff
    del mats
    gc.collect()


# ------------------------------------------------------------------ measure


def timed(fn, repeats: int):
    best, out = np.inf, None
    for _ in range(repeats):
        gc.collect()
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def peak_mb(fn) -> float:
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2**20


def measure(taxi: GridTaxi, data, abstraction: str, repeats: int, memory: bool):
    model = taxi.model()
    build_s, mdp = timed(lambda: RecoveryMDP.build(model, data, abstraction), repeats)
    solve_s, sol = timed(lambda: mdp.solve(GAMMA), repeats)
    mem = (
        peak_mb(lambda: RecoveryMDP.build(model, data, abstraction).solve(GAMMA))
        if memory
        else np.nan
    )
    return mdp, sol, build_s, solve_s, mem


def plain_value_iteration(mdp: RecoveryMDP, sol, row: Row) -> None:
    """Plain synchronous value iteration on the same batched problem, the same stopping rule.

    ``value_iteration(transitions, fixed=goal)`` on the rows that can reach
    ``S_D`` at all and the contexts holding a goal (the other values are 0 and
    never change, so the sweep count is that of the full problem).
    """
    d = sol.distance
    rows = np.flatnonzero((d >= 0).any(axis=1))
    cols = np.flatnonzero(mdp.goal.any(axis=0))
    mats = [sp.csr_matrix(T)[rows][:, rows] for T in mdp.transitions]
    goal = np.ascontiguousarray(mdp.goal[np.ix_(rows, cols)])
    gc.collect()
    t0 = time.perf_counter()
    res = value_iteration(mats, gamma=GAMMA, fixed=goal, tol=TOL, max_iter=100_000)
    row.plain_s = time.perf_counter() - t0
    row.plain_sweeps = res.iterations
    row.plain_diff = float(np.abs(res.values - sol.values[np.ix_(rows, cols)]).max())
    del res, mats, goal
    gc.collect()


def memory_bandwidth() -> float:
    """Bytes per second of a large in-memory copy (read + write), best of three."""
    a = np.ones(2**25)  # 256 MiB
    b = np.empty_like(a)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t0)
    return 2 * a.nbytes / best


def sweep_cost(mdp: RecoveryMDP, sol, bandwidth: float) -> dict:
    """One full-width settling sweep of the stochastic solver: bytes touched, floor, measured time.

    Bytes: every stored entry of the self-loop-free matrices reads its
    successor's row of values (``nnz x contexts x 8``), every action's block
    product is written and read back for the maximum (``2 x rows x contexts x 8``
    per action with an entry), and the values are read and written
    (``2 x rows x contexts x 8``). Floor = bytes / the measured copy bandwidth.
    """
    d = sol.distance
    rows = np.flatnonzero((d >= 0).any(axis=1))
    cols = np.flatnonzero(mdp.goal.any(axis=0))
    n, m = len(rows), len(cols)
    loop = [_eliminate_self_loops(sp.csr_matrix(T)[rows][:, rows], GAMMA) for T in mdp.transitions]
    loop = [M for M in loop if M.nnz]
    goal = np.ascontiguousarray(mdp.goal[np.ix_(rows, cols)])
    V = goal.astype(np.float64)
    blocks = _row_blocks(loop, max(16, min(4096, 2**16 // max(m, 1))))
    live, moved = np.zeros(m, dtype=bool), np.zeros(n, dtype=bool)
    nbytes = 8 * m * (sum(M.nnz for M in loop) + 2 * n * len(loop) + 2 * n)
    _gauss_seidel_sweep(blocks, V.copy(), goal, 0.0, live, moved)  # warm-up (page faults)
    best = np.inf
    for _ in range(2):
        W = V.copy()
        t0 = time.perf_counter()
        _gauss_seidel_sweep(blocks, W, goal, 0.0, live, moved)
        best = min(best, time.perf_counter() - t0)
    del W, V
    return {"pairs": n * m, "bytes": nbytes, "floor_s": nbytes / bandwidth, "sweep_s": best}


def ground_bytes(mdp: RecoveryMDP) -> int:
    """Bytes of the ground CSR matrices (data + indices + indptr), plus value-iteration arrays."""
    m = mdp.n_context
    nnz = sum(T.nnz for T in mdp.transitions) * m + len(mdp.transitions) * mdp.n_abstract * m
    S = mdp.n_abstract * m
    return nnz * 12 + len(mdp.transitions) * (S + 2) * 4 + 12 * S * 8


def available_bytes() -> int:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 * 2**30


# -------------------------------------------------------------------- report


def fmt_s(x) -> str:
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    return f"{x:.3f}" if x < 10 else f"{x:.1f}"


def fmt_ratio(base, ours) -> str:
    if base is None or not np.isfinite(ours) or ours <= 0:
        return "-"
    r = base / ours
    return f"{r:.1f}x" if r < 10 else f"{r:,.0f}x"


def table(rows: list[Row]) -> str:
    head = (
        "| states | dynamics | abstraction | data (traj.) | S_D | S_P | method (sweeps) | build s | solve s "
        "| peak MB | plain VI s (sweeps) | plain / ours | ground build s | ground VI s (sweeps) "
        "| pymdptoolbox s | VI / ours | mdpt / ours | max abs diff | note |"
    )
    sep = "|" + "---|" * (head.count("|") - 1)
    lines = [head, sep]
    for r in rows:
        ours = r.ours_s
        vi = None if r.ground_vi_s is None else r.ground_build_s + r.ground_vi_s
        mdpt = None if r.mdpt_s is None else r.ground_build_s + r.mdpt_s
        diffs = [x for x in (r.max_diff, r.plain_diff) if x is not None]
        lines.append(
            f"| {r.states:.0e} | {r.dynamics} | {r.abstraction} | {r.data} ({r.trajectories}) "
            f"| {r.in_data:.1%} | {r.recoverable:.1%} | {r.method} ({r.sweeps}) | {fmt_s(r.build_s)} "
            f"| {fmt_s(r.solve_s)} | {r.peak_mb:.0f} "
            f"| {fmt_s(r.plain_s)}{'' if r.plain_sweeps is None else f' ({r.plain_sweeps})'} "
            f"| {fmt_ratio(r.plain_s, r.solve_s)} | {fmt_s(r.ground_build_s)} "
            f"| {fmt_s(r.ground_vi_s)}{'' if r.ground_sweeps is None else f' ({r.ground_sweeps})'} "
            f"| {fmt_s(r.mdpt_s)} | {fmt_ratio(vi, ours)} | {fmt_ratio(mdpt, ours)} "
            f"| {'-' if not diffs else f'{max(diffs):.1e}'} | {r.baseline_note} |"
        )
    return "\n".join(lines).replace(" nan |", " - |")


def sweep_table(rows: list[Row]) -> list[str]:
    out = [
        "| states | abstraction | data | pairs swept | MB touched / sweep | floor ms | measured ms | measured / floor |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.sweep:
            w = r.sweep
            out.append(
                f"| {r.states:.0e} | {r.abstraction} | {r.data} | {w['pairs']:,} | {w['bytes'] / 2**20:,.0f} "
                f"| {w['floor_s'] * 1e3:.1f} | {w['sweep_s'] * 1e3:.1f} | {w['sweep_s'] / w['floor_s']:.1f}x |"
            )
    return out


def target_lines(rows: list[Row]) -> list[str]:
    out = []
    big = [r for r in rows if r.states == 10**7]
    if not big:
        return ["(no 10^7 run: targets not evaluated)"]
    det = [r for r in big if r.dynamics == "deterministic"]
    sto = [r for r in big if r.dynamics == "slip 0.2"]

    def line(name, worst, limit, unit="s"):
        ok = worst.ours_s <= limit
        return (
            f"- {name}, build + solve <= {limit} {unit}: {'met' if ok else 'missed'} "
            f"(worst {worst.ours_s:.3f} s: {worst.abstraction}, {worst.data}"
            f"{'' if ok else f'; over by {worst.ours_s - limit:.3f} s'})"
        )

    if det:
        out.append(line("deterministic 10^7", max(det, key=lambda r: r.ours_s), 0.35))
        ratios = [
            ((r.ground_build_s + r.ground_vi_s) / r.ours_s, (r.ground_vi_s / r.solve_s), r)
            for r in det
            if r.ground_vi_s is not None
        ]
        if ratios:
            lo = min(ratios, key=lambda t: t[0])
            out.append(
                f"- deterministic 10^7 vs ground-CSR value iteration: lowest {lo[0]:,.0f}x build+solve vs "
                f"ground build+VI, {lo[1]:,.0f}x solve vs VI alone ({lo[2].abstraction}, {lo[2].data})"
            )
    if sto:
        out.append(line("stochastic 10^7", max(sto, key=lambda r: r.ours_s), 4))
        for r in sto:
            if r.plain_sweeps:
                out.append(
                    f"  - {r.abstraction}, {r.data}: {r.sweeps} sweeps vs {r.plain_sweeps} of plain value "
                    f"iteration ({r.plain_sweeps / max(r.sweeps, 1):.1f}x fewer); values within "
                    f"{r.plain_diff:.1e} of it"
                )
    mems = [r.peak_mb for r in big if np.isfinite(r.peak_mb)]
    if mems:
        out.append(
            f"- peak memory at 10^7 <= 1.5 GB: {'met' if max(mems) <= 1536 else 'missed'} "
            f"(largest traced peak of build + solve {max(mems):.0f} MB)"
        )
    huge = [r for r in rows if r.states == HUGE]
    hdet = [r for r in huge if r.dynamics == "deterministic"]
    if hdet:
        worst = max(hdet, key=lambda r: r.ours_s)
        out.append(line("deterministic 10^8", worst, 6))
        hm = [r.peak_mb for r in hdet if np.isfinite(r.peak_mb)]
        if hm:
            out.append(
                f"- deterministic 10^8, peak memory <= 8 GB: {'met' if max(hm) <= 8192 else 'missed'} "
                f"(largest traced peak {max(hm):,.0f} MB)"
            )
    for r in huge:
        if r.dynamics != "deterministic":
            out.append(
                f"- stochastic 10^8 (reported, no target): {r.abstraction}, {r.data}: build + solve "
                f"{r.ours_s:.1f} s, {r.sweeps} sweeps"
                + (f", traced peak {r.peak_mb:,.0f} MB" if np.isfinite(r.peak_mb) else "")
            )
    return out


# ---------------------------------------------------------------------- main


def dynamic_reco(taxi: GridTaxi, data, n_queries: int, rng) -> str:
    """Dynamic RECO over {y, x} and {y, x, passenger}: fit time vs separate solves, act_batch time."""
    model = taxi.model()
    t0 = time.perf_counter()
    separate = [RecoveryMDP.build(model, data, a).solve(GAMMA) for a in ("xy", "xyp")]
    t_sep = time.perf_counter() - t0
    del separate
    t0 = time.perf_counter()
    agent = RecoAgent(model, data, abstractions=["xy", "xyp"], gamma=GAMMA, greedy=True)
    t_fit = time.perf_counter() - t0
    queries = taxi.space.decode(rng.integers(0, taxi.n_states, size=n_queries))
    agent.act_batch(queries[:1000])
    t_act, acts = timed(lambda: agent.act_batch(queries), 3)
    _, sources = agent.decide_batch(queries)
    share = {name: float(np.mean(sources == i)) for i, name in enumerate(agent.source_names)}
    share["request"] = float(np.mean(sources == -1))
    parts = ", ".join(f"{k} {v:.1%}" for k, v in share.items())
    return (
        f"| {taxi.n_states:.0e} | {len(data)} | {t_sep:.3f} | {t_fit:.3f} | {n_queries:,} | {t_act:.3f} "
        f"| {parts} |"
    )


#: Trajectories of the user-path data sets: about 2 * 10^5 and 10^7 transitions.
PIPELINE_TRAJECTORIES = (1000, 53000)


def pipeline(n_traj: int, rng_seed: int = 1) -> tuple[str, dict]:
    """The user path on one data set: Dataset.load + check + RecoAgent fit, against solve alone.

    Stochastic grid taxi with 10^7 states; ``solve`` = build + solve of the
    two declared abstractions on the same data (what ``factored-reco solve``
    does per abstraction). The data set is saved to ``.npz`` first and loaded
    back, as a user would. The agent is fitted with the check's solutions
    (``RecoAgent.fit(data, solutions=report)``: the check builds the recovery
    MDPs, the fit solves them). The check's traced peak memory is measured in
    a second, untimed run. Returns the table row and the figures.
    """
    import tempfile

    from factored_reco import Dataset, check_consistency

    W, H, P, G = SIZES[10**7]
    taxi = GridTaxi.random(W, H, P, G, slip=0.2, seed=0)
    model = taxi.model()
    data = collect_grid_taxi(taxi, n_traj, seed=rng_seed)
    del taxi
    with tempfile.TemporaryDirectory() as tmp:
        path = data.save(Path(tmp) / "data.npz")
        del data
        gc.collect()
        t0 = time.perf_counter()
        loaded = Dataset.load(path, model)
        t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    for ab in ("xy", "xyp"):
        RecoveryMDP.build(model, loaded, ab).solve(GAMMA)
    t_solve = time.perf_counter() - t0
    gc.collect()
    t0 = time.perf_counter()
    report = check_consistency(model, loaded, warn=False)
    t_check = time.perf_counter() - t0
    gc.collect()
    t0 = time.perf_counter()
    RecoAgent(model, abstractions=["xy", "xyp"], gamma=GAMMA).fit(loaded, solutions=report)
    t_fit = time.perf_counter() - t0
    del report
    peak = peak_mb(lambda: check_consistency(model, loaded, warn=False))
    total = t_load + t_check + t_fit
    fig = {
        "rows": len(loaded),
        "check_ratio": t_check / t_solve,
        "path_ratio": total / t_solve,
        "peak_mb": peak,
        "data_mb": sum(getattr(loaded, k).nbytes for k in ("states", "actions", "next_states"))
        / 2**20,
    }
    row = (
        f"| {len(loaded):,} | {t_load:.2f} | {t_check:.1f} | {t_fit:.2f} | {t_solve:.2f} "
        f"| {t_check / t_solve:.2f}x | {total / t_solve:.2f}x | {peak:,.0f} |"
    )
    return row, fig


def pipeline_targets(figs: list[dict]) -> list[str]:
    """The issue targets on the largest user-path data set, and memory against the rows."""
    if not figs:
        return []
    big = max(figs, key=lambda f: f["rows"])
    out = [
        f"- check <= 2x solve at {big['rows']:,} rows: "
        f"{'met' if big['check_ratio'] <= 2 else 'missed'} ({big['check_ratio']:.2f}x)",
        f"- load + check + fit <= 3x solve at {big['rows']:,} rows: "
        f"{'met' if big['path_ratio'] <= 3 else 'missed'} ({big['path_ratio']:.2f}x)",
    ]
    small = min(figs, key=lambda f: f["rows"])
    if big["rows"] > small["rows"]:
        # peak = a + b * rows: a is the state space's arrays (goal sets, distances), b the rows'
        per_row = (big["peak_mb"] - small["peak_mb"]) * 2**20 / (big["rows"] - small["rows"])
        data_row = big["data_mb"] * 2**20 / big["rows"]
        out.append(
            f"- check's traced peak: {small['peak_mb']:,.0f} MB at {small['rows']:,} rows, "
            f"{big['peak_mb']:,.0f} MB at {big['rows']:,} rows: {per_row:.0f} bytes per added row "
            f"({per_row / data_row:.1f}x the {data_row:.0f} bytes a row of the data set holds); "
            "the rest is the state space's (goal sets and distances of each abstraction)"
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--quick", action="store_true", help="sizes up to 10^5, one repeat, no unpatched 10^4"
    )
    p.add_argument(
        "--max-states", type=float, default=None, help="largest size to run (default 1e8)"
    )
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results.md"))
    p.add_argument(
        "--pipeline-trajectories",
        type=int,
        nargs="*",
        default=None,
        help="trajectories of the user-path data sets (default 1000 53000: about 2e5 and 1e7 "
        "transitions; none with --quick)",
    )
    args = p.parse_args(argv)
    max_states = args.max_states or (1e5 if args.quick else 1e8)
    sizes = [s for s in SIZES if s <= max_states]
    rng = np.random.default_rng(0)
    rows: list[Row] = []
    dyn_lines: list[str] = []
    est_cost: dict = {}  # (dynamics, abstraction) -> seconds per ground state of VI + mdpt
    load_before = os.getloadavg()
    bandwidth = memory_bandwidth()
    print(f"load {load_before}, copy bandwidth {bandwidth / 1e9:.1f} GB/s", flush=True)
    started = time.perf_counter()
    for n_states in sizes:
        W, H, P, G = SIZES[n_states]
        for slip in (0.0, 0.2):
            dyn = "deterministic" if slip == 0 else "slip 0.2"
            taxi = GridTaxi.random(W, H, P, G, slip=slip, seed=0)
            assert taxi.n_states == n_states
            for level, n_traj in data_levels(n_states).items():
                if n_states >= HUGE and level != "medium":
                    continue
                data = collect_grid_taxi(taxi, n_traj, seed=1)
                data.visited_ids  # noqa: B018 - cached on the data set (shared by every abstraction)
                for ab in ("xy", "xyp"):
                    # best of two (the first solve of a size pays page faults); one slow
                    # stochastic run at 10^7
                    repeats = (
                        1 if args.quick or (n_states >= 10**7 and slip) or n_states >= HUGE else 2
                    )
                    memory = (n_states < 10**7 or level == "medium" or slip == 0) and not (
                        n_states >= HUGE and slip
                    )
                    mdp, sol, b, s, mem = measure(taxi, data, ab, repeats, memory)
                    row = Row(
                        n_states,
                        dyn,
                        ab,
                        level,
                        n_traj,
                        len(data),
                        data.n_visited / n_states,
                        sol.n_recoverable / n_states,
                        sol.method,
                        sol.iterations,
                        b,
                        s,
                        mem,
                    )
                    # baselines: every configuration up to 10^5; the medium data set above
                    # (xy only at 10^7), when the estimate stays within budget and memory
                    want = n_states <= 10**5 or (
                        level == "medium" and (n_states < 10**7 or ab == "xy")
                    )
                    if slip and n_states < HUGE:
                        plain_value_iteration(mdp, sol, row)
                        if n_states >= 10**6 and level != "sparse":
                            row.sweep = sweep_cost(mdp, sol, bandwidth)
                    key = (dyn, ab)
                    if n_states >= HUGE:
                        row.baseline_note = "baselines skipped at 10^8"
                    elif want:
                        per_state = est_cost.get(key)
                        est = None if per_state is None else per_state * n_states
                        need = ground_bytes(mdp)
                        if need > 0.6 * available_bytes():
                            row.baseline_note = (
                                f"baselines skipped: ground matrices need {need / 2**30:.1f} GB"
                            )
                        elif est is not None and est > 2 * BASELINE_BUDGET_S:
                            row.baseline_note = (
                                f"baselines skipped: estimated {est:.0f} s > 2 x 300 s"
                            )
                        else:
                            skip = {}
                            if est is not None and est / 2 > BASELINE_BUDGET_S:
                                skip["mdpt_skip"] = (
                                    f"pymdptoolbox skipped: estimated {est / 2:.0f} s > 300 s"
                                )
                            run_baselines(mdp, sol, row, skip)
                            spent = (
                                row.ground_build_s
                                + row.ground_vi_s
                                + (row.mdpt_s or row.ground_vi_s)
                            )
                            # per ground state, with room for more sweeps on larger grids
                            est_cost[key] = spent / n_states * (1.5 if slip else 1.2)
                    else:
                        row.baseline_note = "baselines run on the medium data set only"
                    rows.append(row)
                    print(table([row]).splitlines()[-1], flush=True)
                    del mdp, sol
                    gc.collect()
                if slip == 0 and level == "medium" and n_states >= 10**6:
                    dyn_lines.append(dynamic_reco(taxi, data, 10**6, rng))
                    print(dyn_lines[-1], flush=True)
                del data
                gc.collect()
    pipe_lines = []
    if max_states >= 10**7:
        pipe_figs = []
        for n_traj in args.pipeline_trajectories or PIPELINE_TRAJECTORIES:
            line, fig = pipeline(n_traj)
            pipe_lines.append(line)
            pipe_figs.append(fig)
            print(line, flush=True)
            gc.collect()
        pipe_lines += ["", *pipeline_targets(pipe_figs)]
    unpatched = [(10**3, unpatched_constructor_seconds(10**3))]
    if not args.quick:
        unpatched.append((10**4, unpatched_constructor_seconds(10**4)))
    total = time.perf_counter() - started
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load_after = os.getloadavg()
    text = report(
        rows,
        dyn_lines,
        unpatched,
        total,
        maxrss,
        args,
        (load_before, load_after),
        bandwidth,
        pipe_lines,
    )
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)
    print(f"wrote {args.out}")
    return 0


def report(rows, dyn_lines, unpatched, total, maxrss, args, loads, bandwidth, pipe_lines) -> str:
    import mdptoolbox  # noqa: F401 - version probe

    targets = target_lines(rows)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(
                line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")
            )
    except (OSError, StopIteration):
        pass
    cmd = (
        "python benchmarks/bench_recovery.py"
        + (" --quick" if args.quick else "")
        + (f" --max-states {args.max_states:.0e}" if args.max_states else "")
    )
    lines = [
        "# Recovery MDP benchmark",
        "",
        f"`{cmd}` (what `make bench` runs), {time.strftime('%Y-%m-%d')}, {cpu}, {os.cpu_count()} cores "
        f"(shared), Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}. "
        f"Total {total:.0f} s; process peak RSS {maxrss:.0f} MB (including the baselines). "
        f"Load average (1, 5, 15 min) {', '.join(f'{x:.2f}' for x in loads[0])} at the start, "
        f"{', '.join(f'{x:.2f}' for x in loads[1])} at the end; copy bandwidth {bandwidth / 1e9:.1f} GB/s.",
        "",
        "Domains: grid taxi (`factored_reco.envs.grid_taxi`), sizes "
        + ", ".join(
            f"{n:.0e} = {w}x{h} grid, {p} locations, {g} destinations"
            for n, (w, h, p, g) in SIZES.items()
        )
        + "; expert data from the shortest-path expert (trajectories per level: sparse 10, medium "
        "max(30, S/10^4), covering max(100, S/10^3)). `S_D` and `S_P` are shares of all ground states. "
        "`build s` / `solve s`: `RecoveryMDP.build` / `.solve(0.95)` wall time (best of 2, one run for the "
        "stochastic 10^7 cases and at 10^8, where only the medium data set runs); "
        "`plain VI s (sweeps)`: the same batched problem solved by plain synchronous value iteration "
        "(`value_iteration(transitions, fixed=goal)`, same stopping rule) in the same run; "
        "`peak MB`: tracemalloc peak of build + solve. Ground baselines: the explicit ground CSR matrices "
        "(`ground build s`), then value iteration with the same stopping rule (tol 1e-12) by the project's "
        "vectorized `value_iteration` and by pymdptoolbox `ValueIteration` (patched, below); the ratios "
        "compare ground build + solve with our build + solve. `max abs diff`: largest value difference "
        "between the baselines and the batched solution.",
        "",
        table(rows),
        "",
        "## Targets",
        "",
        *targets,
        "",
        *(
            [
                "Why a missed target is missed (measured, [docs/scaling.md](../docs/scaling.md)): the "
                "stochastic solver's sweep count is set by the slowest mode of the optimal policy's "
                "transition matrix in each context (eigenvalues 0.80-0.88 of `gamma P_pi` on trap regions of "
                "30-70 abstract states), not by propagation, and each sweep is within a small factor of its "
                "bandwidth floor (table below); Gauss-Seidel orders, policy iteration, exact evaluation by "
                "SuperLU, macro actions, over-relaxation, Aitken, Anderson acceleration (per context, "
                "safeguarded, type II; periodic), float32 sweeps were each measured against it and none is "
                'faster on every cell (docs/scaling.md, "Why the sweep count stays in the hundreds"). The '
                "deterministic rows are one bit-parallel reverse BFS with one level per recovery step (hundreds "
                "at 10^7-10^8); their time is mostly that level loop (at 10^8, {y, x}, medium: 187 levels, "
                "5.3-5.6 s; decoding the bit planes into distances and policy about 1 s; docs/scaling.md, "
                '"Results on this machine kind").',
                "",
            ]
            if any("missed" in line for line in targets)
            else []
        ),
        "## The paper-scale taxi experiment",
        "",
        "`make bench` runs `benchmarks/bench_taxi.py` after this benchmark and keeps its output in "
        "[results_taxi.txt](results_taxi.txt): the full taxi grid (9 agents x 10 sizes x 200 trials "
        "x 100 episodes) against a plain `env.step` loop; target <= 8 s on 2 cores (it was <= 15 s before the compiled solvers).",
        "",
        "## Cost of one settling sweep (stochastic solver, full width)",
        "",
        "Bytes touched: each stored entry of the self-loop-free matrices reads its successor's row of "
        "values, each action's product is written and read back for the maximum, the values are read and "
        "written (`sweep_cost` in `bench_recovery.py`); floor = bytes / the copy bandwidth measured at the "
        "start of the run. Measured: one full-width `_gauss_seidel_sweep`, best of two.",
        "",
        *sweep_table(rows),
        "",
        "## Dynamic RECO (RecoAgent with xy and xyp, deterministic, medium data)",
        "",
        "| states | transitions | separate build+solve s | RecoAgent fit s | queries | act_batch s | decision sources |",
        "|---|---|---|---|---|---|---|",
        *dyn_lines,
        "",
        "## The user path: load, check, fit against solve (stochastic grid taxi, 10^7 states)",
        "",
        "`Dataset.load` of the saved `.npz`, `check_consistency` (declared abstractions, default "
        "settings), `RecoAgent` fit over `xy` and `xyp` with the check's solutions "
        "(`fit(data, solutions=report)`), against build + solve of the same two "
        "abstractions on the same data. Targets: check <= 2x solve, load + check + fit "
        "<= 3x solve, at 10^7 rows. Peak: the check's traced peak memory (tracemalloc, "
        "a second run), against the data set's states, actions and next states.",
        "",
        "| rows | load s | check s | fit s | solve s | check / solve | load+check+fit / solve | check peak MB |",
        "|---|---|---|---|---|---|---|---|",
        *pipe_lines,
        "",
        "## pymdptoolbox",
        "",
        "Unpatched, `mdptoolbox.mdp.ValueIteration(P, R, 0.95)` spends its constructor in two steps "
        "quadratic in the state count: `util.check` evaluates `(P >= 0).all()` on each sparse matrix, "
        "which builds an S x S boolean matrix (74.5 GiB at 10^5 states), and `_boundIter` extracts every "
        "column of every matrix in a Python loop. Measured constructor times (random 6-action MDP): "
        + ", ".join(f"{n:.0e} states {t:.1f} s" for n, t in unpatched)
        + " (x100 per x10 states; 10^5 would take hours and the memory above). The benchmark replaces "
        "`util.check` with an O(nnz) check and skips `_boundIter` (see `patched_mdptoolbox` in "
        "`bench_recovery.py`); the value iteration itself is pymdptoolbox's own `run()`.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
