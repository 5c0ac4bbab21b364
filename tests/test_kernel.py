"""The compiled recovery solvers against the numpy/scipy ones and dense brute-force references.

Every case runs both engines on the same problem: the compiled kernel
(numba; skipped where it is missing) and the numpy/scipy path, and a dense
reference that enumerates every (state, context) pair. Values agree within
1e-9 (both certify 1e-12 to the fixed point), distances, recoverable sets
and policies are identical.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from factored_reco.recovery import _jit
from factored_reco.recovery.solve import _deterministic_recovery, _stochastic_recovery
from factored_reco.solvers import shortest_path_lengths

ROOT = Path(__file__).resolve().parent.parent
GAMMA = 0.95
needs_numba = pytest.mark.skipif(not _jit.available(), reason="numba is not installed")


def random_recovery(rng, n, m, A, *, substochastic=False, self_loops=True, max_out=3):
    """A random abstract recovery MDP: sparse actions, some unseen rows, goals in a few pairs.

    With ``substochastic``, part of each row's mass goes nowhere (to the value-0 sink), as a
    failure outcome does.
    """
    mats = []
    for _ in range(A):
        k = rng.integers(1, max_out + 1, size=n)
        rows = np.repeat(np.arange(n), k)
        cols = rng.integers(0, n, size=len(rows))
        if not self_loops:
            cols = np.where(cols == rows, (cols + 1) % n, cols)
        w = rng.random(len(rows)) + 0.05
        M = sp.csr_matrix((w, (rows, cols)), shape=(n, n))
        M.sum_duplicates()
        tot = np.asarray(M.sum(axis=1)).ravel()
        keep = np.where(substochastic, rng.uniform(0.6, 1.0, size=n), 1.0)
        M = sp.csr_matrix(sp.diags(keep / tot) @ M)
        M = sp.csr_matrix(sp.diags((rng.random(n) > 0.15).astype(float)) @ M)  # unseen rows
        M.eliminate_zeros()
        mats.append(M)
    goal = rng.random((n, m)) < 0.08
    goal[:, -1] = False  # one context without a goal
    counts = rng.integers(0, 4, size=(n, A))
    priority = np.argsort(-counts, axis=1, kind="stable")
    return mats, goal, priority


def dense_reference(mats, goal, gamma):
    """Every pair by dense value iteration to machine precision, per context."""
    n, m = goal.shape
    P = np.stack([M.toarray() for M in mats])
    V = np.zeros((n, m))
    for c in range(m):
        v = goal[:, c].astype(float)
        for _ in range(20_000):
            new = np.where(goal[:, c], 1.0, gamma * np.einsum("aij,j->ai", P, v).max(axis=0))
            if np.max(np.abs(new - v)) < 1e-16:
                break
            v = new
        V[:, c] = new
    return V


ENGINES = [
    "numpy",
    pytest.param("compiled", marks=needs_numba),
]


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(
    "seed, substochastic",
    [(0, False), (1, False), (2, True), (3, True), (4, False), (5, True)],
    ids=[
        "stochastic-0",
        "stochastic-1",
        "substochastic-2",
        "substochastic-3",
        "stochastic-4",
        "substochastic-5",
    ],
)
def test_stochastic_solvers_equal_dense_value_iteration(engine, seed, substochastic):
    """Values within 1e-9 of dense value iteration; distances by BFS; recoverable set = V > 0."""
    rng = np.random.default_rng(seed)
    mats, goal, priority = random_recovery(rng, 40, 19, 3, substochastic=substochastic)
    V, d, pol, sweeps, residual = _stochastic_recovery(
        mats, goal, priority, GAMMA, 1e-12, 100_000, np.int8, engine=engine
    )
    ref = dense_reference(mats, goal, GAMMA)
    np.testing.assert_allclose(V, ref, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(d, shortest_path_lengths(mats, goal))
    np.testing.assert_array_equal(d >= 0, ref > 0)
    assert residual * GAMMA / (1 - GAMMA) <= 1e-12
    assert (pol[d <= 0] == -1).all() and (pol[d > 0] >= 0).all()


@needs_numba
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("substochastic", [False, True], ids=["stochastic", "substochastic"])
@pytest.mark.parametrize("relabel", [False, True], ids=["index-order", "relabelled"])
def test_compiled_stochastic_solver_equals_the_numpy_one(seed, substochastic, relabel, monkeypatch):
    """Same values (1e-9), distances, policy and recoverable set, over several blocks of lanes.

    Blocks of 8 lanes (fewer than 16 contexts) and of 16; rows in their own order and
    relabelled (reverse Cuthill-McKee, what large problems get).
    """
    if relabel:
        monkeypatch.setattr(_jit.kernel("recovery._kernel"), "RELABEL_MIN_ROWS", 0)
    rng = np.random.default_rng(100 + seed)
    n, m, A = int(rng.integers(5, 80)), int(rng.integers(1, 40)), int(rng.integers(1, 6))
    mats, goal, priority = random_recovery(rng, n, m, A, substochastic=substochastic)
    args = (mats, goal, priority, GAMMA, 1e-12, 100_000, np.int8)
    Vn, dn, pn, _, _ = _stochastic_recovery(*args, engine="numpy")
    Vc, dc, pc, _, rc = _stochastic_recovery(*args, engine="compiled")
    np.testing.assert_allclose(Vc, Vn, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(dc, dn)
    np.testing.assert_array_equal(pc, pn)
    np.testing.assert_array_equal(Vc > 0, Vn > 0)
    assert rc * GAMMA / (1 - GAMMA) <= 1e-12
    assert pc.dtype == pn.dtype == np.int8


@needs_numba
def test_compiled_solver_prefers_the_experts_action_among_ties():
    """Two actions with the same outcome: the expert's preferred one wins, in every context."""
    n, m = 3, 10
    step = sp.csr_matrix(([0.5, 0.5, 1.0], ([0, 0, 1], [1, 0, 2])), shape=(n, n))
    mats = [step, step.copy()]
    goal = np.zeros((n, m), dtype=bool)
    goal[2] = True
    for first in (0, 1):
        priority = np.tile([first, 1 - first], (n, 1))
        _, _, pol, _, _ = _stochastic_recovery(
            mats, goal, priority, GAMMA, 1e-12, 1000, np.int8, engine="compiled"
        )
        assert (pol[:2] == first).all()


@needs_numba
def test_compiled_solver_stops_at_max_iter_with_lower_bounds():
    """A sweep cap below what certification needs: fewer sweeps, values below the fixed point."""
    rng = np.random.default_rng(7)
    mats, goal, priority = random_recovery(rng, 60, 9, 3)
    full = _stochastic_recovery(
        mats, goal, priority, GAMMA, 1e-12, 100_000, np.int8, engine="compiled"
    )
    capped = _stochastic_recovery(mats, goal, priority, GAMMA, 1e-12, 2, np.int8, engine="compiled")
    assert capped[3] == 2 and full[3] > 2
    assert (capped[0] <= full[0] + 1e-12).all()


@pytest.mark.parametrize("engine", ENGINES)
def test_substochastic_deterministic_rows_are_removed_edges(engine):
    """A deterministic row whose only outcome failed is empty: the BFS and both solvers skip it."""
    n = 4
    # chain 0 -> 1 -> 2 -> 3 (goal); the edge 1 -> 2 failed (row 1 empty)
    P = sp.csr_matrix(([1.0, 1.0, 1.0], ([0, 2, 3], [1, 3, 3])), shape=(n, n))
    goal = np.zeros((n, 2), dtype=bool)
    goal[3] = True
    priority = np.zeros((n, 1), dtype=np.int64)
    d, pol = _deterministic_recovery([P], goal, priority, np.int8)
    assert d[:, 0].tolist() == [-1, -1, 1, 0] and pol[:, 0].tolist() == [-1, -1, 0, -1]
    V, d2, pol2, _, _ = _stochastic_recovery(
        [P], goal, priority, GAMMA, 1e-12, 100, np.int8, engine=engine
    )
    np.testing.assert_array_equal(d2, d)
    np.testing.assert_array_equal(pol2, pol)
    assert V[:, 0].tolist() == [0.0, 0.0, GAMMA, 1.0]


def test_unknown_engine_is_rejected():
    rng = np.random.default_rng(0)
    mats, goal, priority = random_recovery(rng, 5, 2, 1)
    with pytest.raises(ValueError, match="engine must be one of auto, numpy, compiled; got 'fast'"):
        _stochastic_recovery(mats, goal, priority, GAMMA, 1e-12, 10, np.int8, engine="fast")


def test_generated_lanes_module_is_what_the_generator_writes():
    """factored_reco/recovery/_lanes.py is generated: it must match scripts/gen_recovery_lanes.py."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import gen_recovery_lanes
    finally:
        sys.path.pop(0)
    assert (
        ROOT / "factored_reco" / "recovery" / "_lanes.py"
    ).read_text() == gen_recovery_lanes.source()


def test_no_jit_environment_variable_disables_the_kernels(monkeypatch):
    monkeypatch.setenv("FACTORED_RECO_NO_JIT", "1")
    assert not _jit.enabled()
    monkeypatch.setenv("FACTORED_RECO_NO_JIT", "0")
    assert _jit.enabled() == _jit.available()


def test_importing_the_package_does_not_import_numba():
    """``import factored_reco`` and a small solve stay light: numba is imported only by the kernels."""
    code = (
        "import sys, factored_reco\n"
        "from factored_reco import load_model, Dataset, RecoveryMDP\n"
        "m = load_model('taxi')\n"
        "d = Dataset(m, states=[[0, 0, 0, 1]], actions=[2], next_states=[[0, 1, 0, 1]])\n"
        "RecoveryMDP.build(m, d, 'xy').solve()\n"
        "print('numba' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert out.strip() == "False"


@needs_numba
def test_kernel_cache_directory_is_keyed_by_content(monkeypatch, tmp_path):
    """The cache directory is named by the kernels' source hash, under FACTORED_RECO_CACHE_DIR."""
    monkeypatch.setenv("FACTORED_RECO_CACHE_DIR", str(tmp_path))
    assert _jit.cache_bases()[0] == str(tmp_path)
    key = _jit.source_key()
    assert len(key) == 64 and key == _jit.source_key()
    assert _jit.first_writable(_jit.cache_bases(), key[:20]) == tmp_path / "kernels" / key[:20]


def test_unwritable_cache_directories_fall_back_to_the_next(tmp_path):
    """A first choice where nothing can be written is skipped; with none, no cache (None)."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert (
        _jit.first_writable([str(blocker), str(tmp_path / "ok")], "k")
        == tmp_path / "ok" / "kernels" / "k"
    )
    assert _jit.first_writable([str(blocker)], "k") is None


def random_deterministic(rng, n, m, A):
    """A random deterministic recovery MDP: one successor per seen (s_bar, a), some self-loops."""
    mats = []
    for _ in range(A):
        seen = np.flatnonzero(rng.random(n) < 0.7)
        mats.append(
            sp.csr_matrix(
                (np.ones(len(seen)), (seen, rng.integers(0, n, size=len(seen)))), shape=(n, n)
            )
        )
    goal = rng.random((n, m)) < 0.05
    goal[:, 0] = False
    priority = np.argsort(-rng.integers(0, 3, size=(n, A)), axis=1, kind="stable")
    return mats, goal, priority


@needs_numba
@pytest.mark.parametrize("seed", range(6))
def test_compiled_bfs_equals_the_numpy_bfs(seed):
    """Distances, dtype and recorded policy bit for bit, over several words of 64 contexts."""
    rng = np.random.default_rng(seed)
    n, m, A = int(rng.integers(2, 120)), int(rng.integers(1, 200)), int(rng.integers(1, 7))
    mats, goal, priority = random_deterministic(rng, n, m, A)
    dn, pn = _deterministic_recovery(mats, goal, priority, np.int8, engine="numpy")
    dc, pc = _deterministic_recovery(mats, goal, priority, np.int8, engine="compiled")
    assert dc.dtype == dn.dtype and pc.dtype == pn.dtype
    np.testing.assert_array_equal(dc, dn)
    np.testing.assert_array_equal(pc, pn)
    np.testing.assert_array_equal(dc, shortest_path_lengths(mats, goal))


@needs_numba
@pytest.mark.parametrize("m", [3, 100])
def test_compiled_bfs_equals_the_numpy_bfs_with_words_split_across_threads(m):
    """Large enough for one thread per core: the contexts split into words of fewer than 64
    (``per_word = ceil(m / threads)``), and over 32765 rows, so the distances start as int32."""
    rng = np.random.default_rng(m)
    n, A = 40_000, 4
    mats, goal, priority = random_deterministic(rng, n, m, A)
    goal = rng.random((n, m)) < 0.002
    dn, pn = _deterministic_recovery(mats, goal, priority, np.int8, engine="numpy")
    dc, pc = _deterministic_recovery(mats, goal, priority, np.int8, engine="compiled")
    assert dc.dtype == dn.dtype and pc.dtype == pn.dtype
    np.testing.assert_array_equal(dc, dn)
    np.testing.assert_array_equal(pc, pn)


@needs_numba
def test_compiled_bfs_records_the_most_preferred_closer_action():
    """Actions 0 and 1 both lead one step closer: the expert's preference decides, per row."""
    P = sp.csr_matrix(([1.0, 1.0], ([0, 1], [1, 1])), shape=(2, 2))
    goal = np.array([[False], [True]])
    for first in (0, 1):
        priority = np.tile([first, 1 - first], (2, 1))
        d, pol = _deterministic_recovery([P, P.copy()], goal, priority, np.int32, engine="compiled")
        assert d.ravel().tolist() == [1, 0] and pol.ravel().tolist() == [first, -1]
        assert pol.dtype == np.int32


@needs_numba
@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_compiled_solver_runs_in_a_process_forked_after_it_ran():
    """A child forked after a parallel kernel ran can run it too (GNU OpenMP would kill it)."""
    code = (
        "import os, numpy as np, scipy.sparse as sp\n"
        "from factored_reco.recovery.solve import _stochastic_recovery\n"
        "P = [sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))]\n"
        "g = np.tile(np.array([[False], [True]]), (1, 40))\n"
        "run = lambda: _stochastic_recovery(P, g, np.zeros((2, 1), int), 0.9, 1e-12, 100,"
        " np.int8, engine='compiled')[0][0, 0]\n"
        "run()\n"
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    os._exit(0 if abs(run() - 0.9 * 0.5 / (1 - 0.45)) < 1e-12 else 3)\n"
        "print(os.waitpid(pid, 0)[1])\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
        env=env,
    )
    assert out.stdout.strip() == "0", out.stderr


def test_without_numba_the_solvers_fall_back_to_numpy_silently():
    """numba unimportable: ``auto`` takes the numpy path without a word, ``compiled`` says how to fix it."""
    code = (
        "import sys, warnings\n"
        "sys.modules['numba'] = None\n"
        "warnings.simplefilter('error')\n"
        "import numpy as np, scipy.sparse as sp\n"
        "from factored_reco.recovery import solve, _jit\n"
        "solve.JIT_MIN_PAIRS = 0\n"
        "P = [sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))]\n"
        "g = np.array([[False], [True]])\n"
        "V = solve._stochastic_recovery(P, g, np.zeros((2, 1), int), 0.9, 1e-12, 100, np.int8)[0]\n"
        "D = [sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0]]))]\n"
        "d, p = solve._deterministic_recovery(D, g, np.zeros((2, 1), int), np.int8)\n"
        "print(_jit.available(), round(float(V[0, 0]), 9), d.ravel().tolist())\n"
        "try:\n"
        "    solve._stochastic_recovery(P, g, np.zeros((2, 1), int), 0.9, 1e-12, 100, np.int8,"
        " engine='compiled')\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    ).stdout.splitlines()
    assert out[0] == "False 0.818181818 [1, 0]"
    assert out[1] == "the compiled solver needs numba: pip install 'factored_reco[jit]'"


def test_make_recompiles_the_kernels_when_any_kernel_module_changes():
    """The Makefile's kernel stamp depends on exactly the modules whose content keys the cache."""
    import re

    text = (Path(__file__).resolve().parent.parent / "Makefile").read_text()
    block = re.search(r"^KERNELS := (.*?)\n(?!\t)", text, re.S | re.M).group(1)
    listed = set(block.replace("\\", " ").split())
    assert listed == {f"factored_reco/{m.replace('.', '/')}.py" for m in _jit.KERNEL_MODULES}


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped one
def test_a_signal_while_numba_loads_a_kernel_is_delivered_after_the_load():
    """SIGTERM (or Ctrl-C) during numba's load of a cached kernel was dropped: llvmlite calls back
    into Python through ctypes, which prints an exception raised there and goes on, so the
    terminated command ran to its end and exited 0. The load holds the signals and delivers
    them after it."""
    import ctypes
    import signal

    class Stop(Exception):
        pass

    def handler(signum, frame):
        raise Stop()

    callback = ctypes.CFUNCTYPE(None)(lambda: signal.raise_signal(signal.SIGTERM))
    old = signal.signal(signal.SIGTERM, handler)
    try:
        callback()  # the handler's exception is raised inside the callback, and dropped there
        with pytest.raises(Stop):
            with _jit.signals_deferred():
                callback()  # noted, not raised inside
            pytest.fail("the signal was not delivered after the block")  # pragma: no cover
    finally:
        signal.signal(signal.SIGTERM, old)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("name", _jit.KERNEL_MODULES[2:])
def test_every_kernel_call_holds_signals_until_it_returns(name, monkeypatch):
    """A kernel's first call with a new signature makes numba load (or compile) it through
    callbacks from C; Ctrl-C there became a ``SystemError`` traceback (seen as exit 1 instead of
    130 on an interrupted experiment). Every function reached through ``_jit.kernel`` runs with
    the signals held and gets them the moment it returns."""
    import ctypes
    import signal

    class Stop(Exception):
        pass

    def handler(signum, frame):
        raise Stop()

    kernels = _jit.kernel(name)
    module = sys.modules[f"factored_reco.{name}"]
    assert kernels.warm.__wrapped__ is module.warm
    callback = ctypes.CFUNCTYPE(None)(lambda: signal.raise_signal(signal.SIGTERM))
    trace = []

    def loads():  # stands for numba's load: a C callback that runs the signal's handler
        callback()
        trace.append("returned")

    monkeypatch.setattr(kernels, "_probe", loads, raising=False)
    assert module._probe is loads  # written through to the module
    old = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(Stop):
            kernels._probe()
        assert trace == ["returned"]  # the call ran to its end; the signal came after it
    finally:
        signal.signal(signal.SIGTERM, old)
