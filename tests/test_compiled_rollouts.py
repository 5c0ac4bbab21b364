"""The compiled test rollouts (factored_reco.experiments._rollout_kernel) against the numpy loop.

Both paths of :func:`~factored_reco.experiments.rollouts.rollout_tables` give
the same returns, requests, steps, ends, end rewards and failures, bit for
bit, on gymnasium's deterministic and rainy taxi, a slippery FrozenLake and
the hazard grid's failures, for tables that mix deterministic and
stochastic rows and requests.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco.envs.tabular import TabularDynamics
from factored_reco.envs.taxi import taxi_dynamics
from factored_reco.experiments import tabular as TB
from factored_reco.experiments.rollouts import PolicyTable, episode_keys, rollout_tables

pytest.importorskip("numba")

FIELDS = ("returns", "requests", "steps", "terminated", "end_rewards", "failures")


def _lake():
    import gymnasium as gym

    return TabularDynamics.from_gymnasium(gym.make("FrozenLake-v1", is_slippery=True))


def _hazard():
    cfg = TB.TabularConfig(model="hazard_grid").validate()
    return TB._context(cfg.model)[1], TB.failure_outcomes(cfg)


def _tables(rng, S: int, A: int, n: int) -> list[PolicyTable]:
    tables = []
    for i in range(n):
        probs = rng.dirichlet(np.ones(A) * 0.4, size=S)
        det = rng.random(S) < (0.3 + 0.6 * (i % 2))
        probs[det] = np.eye(A)[rng.integers(0, A, size=S)][det]
        tables.append(PolicyTable(probs, rng.random(S) < 0.15))
    tables.append(PolicyTable.from_actions(rng.integers(0, A, size=S), A))
    return tables


def _both(monkeypatch, *args, **kwargs):
    out = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("FACTORED_RECO_NO_JIT", flag)
        out[flag] = rollout_tables(*args, **kwargs)
    return out["1"], out["0"]


@pytest.mark.parametrize("domain", ["taxi", "rainy", "lake", "hazard"])
def test_compiled_rollouts_equal_the_numpy_loop_bit_for_bit(monkeypatch, rng, domain):
    failure = None
    if domain == "hazard":
        dyn, failure = _hazard()
    else:
        dyn = {"taxi": taxi_dynamics, "rainy": lambda: taxi_dynamics(True), "lake": _lake}[domain]()
    S, A = dyn.n_states, dyn.n_actions
    tables = _tables(rng, S, A, 5)
    n = 600
    starts = rng.integers(0, S, size=n)
    tix = rng.integers(0, len(tables), size=n)
    numpy_loop, compiled = _both(
        monkeypatch,
        dyn,
        tables,
        starts,
        table_index=tix,
        keys=episode_keys(3, n),
        max_steps=60,
        failure=failure,
    )
    for f in FIELDS:
        a, b = getattr(numpy_loop, f), getattr(compiled, f)
        assert a.dtype == b.dtype, f
        np.testing.assert_array_equal(a, b, err_msg=f)
    assert numpy_loop.terminated.any()
    if domain != "lake":  # (its holes end every episode before the cap)
        assert not numpy_loop.terminated.all()  # the cap was reached too
    if failure is not None:
        assert numpy_loop.failures.any()


def test_compiled_rollouts_leave_the_logged_and_sequential_paths_to_numpy(monkeypatch, rng):
    """A request log or a Generator has no compiled path: the loop gives them, the same either way."""
    dyn = taxi_dynamics()
    tables = _tables(rng, 500, 6, 2)
    starts = rng.integers(0, 500, size=50)
    a, b = _both(
        monkeypatch, dyn, tables, starts, keys=episode_keys(0, 50), max_steps=30, log_requests=True
    )
    for k in a.request_log:
        np.testing.assert_array_equal(a.request_log[k], b.request_log[k])
    c, d = (
        rollout_tables(dyn, tables, starts, rng=np.random.default_rng(5), max_steps=30)
        for _ in range(2)
    )
    np.testing.assert_array_equal(c.returns, d.returns)
