"""The compiled recovery solvers against the numpy/scipy ones, in one run.

Run by ``make bench`` first (``.venv/bin/python benchmarks/bench_kernel.py``);
writes ``benchmarks/results_kernel.md`` and prints it. For grid-taxi domains
of 10^6, 10^7 and 10^8 ground states (the sizes of ``bench_recovery.py``),
abstractions ``{y, x}`` and ``{y, x, passenger}``, deterministic and slippery
(``slip = 0.2``) dynamics, medium and covering data (medium only at 10^8),
it times ``RecoveryMDP.build`` + ``.solve(0.95)`` with the numpy/scipy
solvers (``FACTORED_RECO_NO_JIT=1``, the solvers before the compiled ones)
and with the compiled ones, in the same process, alternating, and checks that
both give the same values (max difference), distances and policies. It
reports the ratio stochastic / deterministic per domain, the kernels' compile
time (cold: an empty cache; cached: a second process) and the threads used.

Subsets: ``BENCH_SIZES=1e6,1e7`` (default ``1e6,1e7,1e8``), ``BENCH_LEVELS=medium``
(default ``medium,covering``), ``BENCH_NUMPY_MAX=1e7`` (largest size also timed
with the numpy solvers, default 1e8). The whole takes about 15 minutes on 2
cores (most of it the numpy solvers at 10^8); ``BENCH_SIZES=1e6,1e7`` about 4.
"""

from __future__ import annotations

import gc
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from factored_reco import RecoveryMDP  # noqa: E402
from factored_reco.data.collection import collect_grid_taxi  # noqa: E402
from factored_reco.envs.grid_taxi import GridTaxi  # noqa: E402
from factored_reco.recovery import _jit  # noqa: E402

GAMMA = 0.95
SIZES = {10**6: (100, 100, 19, 5), 10**7: (100, 100, 39, 25), 10**8: (100, 100, 124, 80)}
TRAJECTORIES = {
    "medium": lambda n: max(30, n // 10_000),
    "covering": lambda n: max(100, n // 1_000),
}


def compile_times() -> dict:
    """Seconds to import numba and compile (cold) / load (cached) every kernel, in fresh processes."""
    code = "from factored_reco.recovery import _jit; import json; print(json.dumps(_jit.warm(verbose=False)))"
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "FACTORED_RECO_CACHE_DIR": tmp}
        for what in ("cold", "cached"):
            t0 = time.perf_counter()
            res = subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
            )
            wall = time.perf_counter() - t0
            import json

            out[what] = {**json.loads(res.stdout.strip().splitlines()[-1]), "process": wall}
    return out


def timed_solve(model, data, abstraction, engine: str):
    """(build + solve seconds, solution) with the numpy or the compiled solvers."""
    if engine == "numpy":
        os.environ[_jit.ENV_DISABLE] = "1"
    else:
        os.environ.pop(_jit.ENV_DISABLE, None)
    try:
        gc.collect()
        t0 = time.perf_counter()
        mdp = RecoveryMDP.build(model, data, abstraction)
        sol = mdp.solve(GAMMA)
        elapsed = time.perf_counter() - t0
    finally:
        os.environ.pop(_jit.ENV_DISABLE, None)
    return elapsed, sol


def compare(a, b) -> tuple[float, int]:
    """Max value difference and number of differing policy entries of two solutions."""
    dv = float(np.abs(a.values - b.values).max())
    assert (a.distance == b.distance).all()
    return dv, int(np.count_nonzero(a.policy_table != b.policy_table))


def main() -> int:
    sizes = [int(float(s)) for s in os.environ.get("BENCH_SIZES", "1e6,1e7,1e8").split(",")]
    levels = os.environ.get("BENCH_LEVELS", "medium,covering").split(",")
    numpy_max = float(os.environ.get("BENCH_NUMPY_MAX", "1e8"))
    if not _jit.enabled():
        print("numba missing or FACTORED_RECO_NO_JIT set: nothing to compare")
        return 0
    import numba

    started = time.perf_counter()
    load0 = os.getloadavg()
    comp = compile_times()
    _jit.warm(verbose=False)  # this process: load the cached kernels before timing
    rows = []
    for n_states in sizes:
        W, H, P, G = SIZES[n_states]
        for level in levels:
            if n_states >= 10**8 and level != "medium":
                continue
            per = {}
            for slip in (0.0, 0.2):
                taxi = GridTaxi.random(W, H, P, G, slip=slip, seed=0)
                model = taxi.model()
                data = collect_grid_taxi(taxi, TRAJECTORIES[level](n_states), seed=1)
                data.visited_ids  # noqa: B018 - cached on the data set, shared by both engines
                for ab in ("xy", "xyp"):
                    engines = (
                        ["compiled", "numpy", "compiled"] if n_states <= numpy_max else ["compiled"]
                    )
                    times: dict = {}
                    sols = {}
                    for eng in engines:
                        t, sol = timed_solve(model, data, ab, eng)
                        times.setdefault(eng, []).append(t)
                        sols[eng] = sol
                    diff = compare(sols["compiled"], sols["numpy"]) if "numpy" in sols else None
                    row = {
                        "states": n_states,
                        "level": level,
                        "dynamics": "deterministic" if slip == 0 else "slip 0.2",
                        "abstraction": ab,
                        "method": sols["compiled"].method,
                        "sweeps": (
                            sols["numpy"].iterations if "numpy" in sols else None,
                            sols["compiled"].iterations,
                        ),
                        "numpy": min(times["numpy"]) if "numpy" in times else None,
                        "compiled": min(times["compiled"]),
                        "diff": diff,
                        "load": os.getloadavg()[0],
                    }
                    per[(slip, ab)] = row
                    rows.append(row)
                    print(line(row), flush=True)
                    del sols
                del data, taxi, model
                gc.collect()
            for ab in ("xy", "xyp"):
                if (0.0, ab) in per and (0.2, ab) in per:
                    per[(0.2, ab)]["ratio"] = (
                        per[(0.2, ab)]["compiled"] / per[(0.0, ab)]["compiled"]
                    )
                    if per[(0.0, ab)]["numpy"] and per[(0.2, ab)]["numpy"]:
                        per[(0.2, ab)]["ratio_numpy"] = (
                            per[(0.2, ab)]["numpy"] / per[(0.0, ab)]["numpy"]
                        )
    text = report(rows, comp, numba, load0, time.perf_counter() - started)
    out = ROOT / "benchmarks" / "results_kernel.md"
    out.write_text(text, encoding="utf-8")
    print(text)
    print(f"wrote {out}")
    return 0


def fmt(x, unit="s") -> str:
    return "-" if x is None else f"{x:.3f} {unit}" if x < 10 else f"{x:.1f} {unit}"


def line(r) -> str:
    sw = r["sweeps"]
    diff = "-" if r["diff"] is None else f"{r['diff'][0]:.1e} / {r['diff'][1]}"
    speed = "-" if r["numpy"] is None else f"{r['numpy'] / r['compiled']:.1f}x"
    return (
        f"| {r['states']:.0e} | {r['dynamics']} | {r['abstraction']} | {r['level']} | {r['method']} "
        f"| {fmt(r['numpy'])} | {fmt(r['compiled'])} | {speed} | {sw[0] if sw[0] is not None else '-'} / {sw[1]} "
        f"| {diff} | {r['load']:.1f} |"
    )


def report(rows, comp, numba, load0, total) -> str:
    cold, cached = comp["cold"], comp["cached"]
    lines = [
        "# Compiled recovery solvers: benchmark",
        "",
        f"`python benchmarks/bench_kernel.py` (run by `make bench`), {time.strftime('%Y-%m-%d %H:%M')}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}; "
        f"threads: numba {numba.config.NUMBA_NUM_THREADS} ({numba.threading_layer()} layer), one per block "
        f"of 8 or 16 contexts (stochastic) or word of up to 64 (BFS), at most the core count. Load average "
        f"{load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end (above 2 on these 2 cores: "
        f"other jobs shared them, and every time is inflated); total {total:.0f} s.",
        "",
        "Kernels, each in a fresh process: `import numba` "
        f"{cold['import numba']:.2f} s; compile with an empty cache (cold) {cold['total']:.1f} s "
        f"(process {cold['process']:.1f} s); load from the cache {cached['total']:.2f} s "
        f"(process {cached['process']:.1f} s, of which `import numba` {cached['import numba']:.2f} s). "
        "`make venv` compiles them once (`python -m factored_reco.recovery._jit`).",
        "",
        "`RecoveryMDP.build` + `.solve(0.95)`, best of two for the compiled solvers (around one run of "
        "the numpy/scipy ones, `FACTORED_RECO_NO_JIT=1`, same process). `sweeps`: numpy / compiled "
        "(the compiled count is the slowest block of contexts). `max dV / policy diffs`: compiled "
        "against numpy (distances are checked equal).",
        "",
        "| states | dynamics | abstraction | data | method | numpy/scipy | compiled | speed-up | sweeps | max dV / policy diffs | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *[line(r) for r in rows],
        "",
        "Stochastic / deterministic per domain (same size, abstraction and data level; target <= 8x at 10^7):",
        "",
        "| states | abstraction | data | compiled stochastic / deterministic | numpy stochastic / deterministic |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        if "ratio" in r:
            rn = r.get("ratio_numpy")
            lines.append(
                f"| {r['states']:.0e} | {r['abstraction']} | {r['level']} | {r['ratio']:.1f}x "
                f"| {'-' if rn is None else f'{rn:.1f}x'} |"
            )
    big = [r for r in rows if r["states"] == 10**7]
    if big:
        det = max(
            (r for r in big if r["method"] == "bfs"), key=lambda r: r["compiled"], default=None
        )
        sto = max(
            (r for r in big if r["method"] == "vi"), key=lambda r: r["compiled"], default=None
        )
        ratios = [r["ratio"] for r in big if "ratio" in r]
        lines += ["", "Targets (10^7):"]
        if det:
            lines.append(
                f"- deterministic build + solve <= 0.35 s: worst {det['compiled']:.3f} s "
                f"({det['abstraction']}, {det['level']}): {'met' if det['compiled'] <= 0.35 else 'missed'}"
            )
        if sto:
            lines.append(
                f"- stochastic build + solve <= 4 s: worst {sto['compiled']:.3f} s "
                f"({sto['abstraction']}, {sto['level']}): {'met' if sto['compiled'] <= 4 else 'missed'}"
            )
        if ratios:
            lines.append(
                f"- stochastic <= 8x deterministic: worst {max(ratios):.1f}x: "
                f"{'met' if max(ratios) <= 8 else 'missed'}"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
