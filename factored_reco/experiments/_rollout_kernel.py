"""The compiled test rollouts: every episode of :func:`~factored_reco.experiments.rollouts.rollout_tables`, one at a time.

What ``rollout_tables`` runs with counter-based randomness when numba is there
(:mod:`factored_reco.recovery._jit`): each episode steps on its own through
the stacked tables until it ends or reaches the cap, with the uniforms of
:func:`~factored_reco.experiments.rollouts.counter_uniforms` (splitmix64 of
the episode's key, the step and the stream, in the same uint64 arithmetic),
the same cumulative-distribution look-ups, and its reward added step by step
in the same order as the vectorized loop. So the results are those of the
numpy loop bit for bit; only the time differs (the numpy loop pays a fixed
cost per step for the whole batch, until its longest episode ends).
Imported only on that path.
"""

from __future__ import annotations

import numpy as np

from factored_reco.recovery._jit import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_SCALE = 1.0 / 9007199254740992.0  # 2 ** -53


@njit
def _mix64(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit
def _uniform(key, step, stream):
    """``counter_uniforms(key, step, stream)`` of one key and one integer step."""
    offset = np.uint64(2 * step + stream + 1) * _GOLDEN
    z = _mix64(_mix64(key + offset) ^ offset)
    return np.float64(z >> np.uint64(11)) * _SCALE


@njit
def _draw(u, cdf, row, top):
    """How many of ``cdf[row]`` are at most ``u``, capped at ``top`` (the numpy loop's choice)."""
    c = 0
    for k in range(cdf.shape[1]):
        if u >= cdf[row, k]:
            c += 1
    return min(c, top)


@njit
def rollout(
    code, request, cdf, starts, base, keys, nxt, rew, term, fail, outcome_cdf, n_actions, max_steps
):
    """Every episode stepped to its end; returns (returns, requests, failures, steps, terminated, end rewards).

    ``code``, ``request``, ``cdf``: the stacked tables (``_stack``); ``base``:
    each episode's first row; ``nxt``, ``rew``, ``term``, ``fail``: the
    dynamics' ``(S * A, K)`` outcomes (``fail`` of shape ``(0, K)``: no
    failure table); ``outcome_cdf``: their cumulative probabilities.
    """
    n = len(starts)
    K = nxt.shape[1]
    has_fail = fail.shape[0] > 0
    returns = np.zeros(n)
    requests = np.zeros(n, dtype=np.int64)
    failures = np.zeros(n, dtype=np.int64)
    steps = np.full(n, max_steps, dtype=np.int64)
    terminated = np.zeros(n, dtype=np.bool_)
    end_rewards = np.full(n, np.nan)
    for e in range(n):
        s = starts[e]
        key = keys[e]
        got = 0.0
        asked = 0
        failed = 0
        for t in range(max_steps):
            row = base[e] + s
            a = code[row]
            if a < 0:
                a = _draw(_uniform(key, t, 0), cdf, -1 - a, n_actions - 1)
            if request[row]:
                asked += 1
            sa = s * n_actions + a
            k = 0
            if K > 1:
                k = _draw(_uniform(key, t, 1), outcome_cdf, sa, K - 1)
            r = rew[sa, k]
            got += r
            if has_fail and fail[sa, k]:
                failed += 1
            if term[sa, k]:
                steps[e] = t + 1
                terminated[e] = True
                end_rewards[e] = r
                break
            s = nxt[sa, k]
        returns[e] = got
        requests[e] = asked
        failures[e] = failed
    return returns, requests, failures, steps, terminated, end_rewards


def warm() -> None:
    """Compile (or load) the rollout for the tables' types: one deterministic and one stochastic row."""
    code = np.array([0, -1], dtype=np.int64)
    request = np.array([False, True])
    cdf = np.array([[0.5, 1.0]])
    nxt = np.array([[1], [0], [1], [1]], dtype=np.int64)
    rew = np.array([[-1.0], [-1.0], [1.0], [1.0]])
    term = np.array([[False], [False], [True], [True]])
    for fail in (np.zeros((0, 1), dtype=bool), term.copy()):
        rollout(
            code,
            request,
            cdf,
            np.array([0, 1], dtype=np.int64),
            np.zeros(2, dtype=np.int64),
            np.array([1, 2], dtype=np.uint64),
            nxt,
            rew,
            term,
            fail,
            np.ones((4, 1)),
            2,
            5,
        )


__all__ = ["rollout", "warm"]
