"""Vectorized test rollouts of many tabular agents, with a supervisor, at once.

A tabular agent is turned into a :class:`PolicyTable`: for every ground state,
the distribution of the action it takes and whether it *requests*. A request
is answered by the supervisor (the expert), so a requesting row holds the
expert's action and counts one call each time it is used. Any number of
tables (agents, trials, data sizes) are stacked, and all their test episodes
step together on the numpy tables of :class:`~factored_reco.envs.tabular.TabularDynamics`:
one gather per step for the whole batch, finished episodes dropped as they
end. Per episode the result holds the total reward, the number of requests and
the number of steps, whether it ended by itself and the reward of the step
that ended it; episodes are capped at ``max_steps`` (Taxi-v4's ``TimeLimit``
is 200).

Where numba is installed, the counter-based rollouts of a large batch (or of
any batch once numba is loaded) run compiled
(:mod:`factored_reco.experiments._rollout_kernel`): every episode steps alone
with the same uniforms, look-ups and sums, so the results are the numpy
loop's bit for bit (``FACTORED_RECO_NO_JIT=1`` forces the loop).

Randomness (sampling a stochastic agent's action, a stochastic environment's
outcome) comes from one of two sources:

- counter-based uniforms (the default, :func:`episode_keys`): each episode has
  a 64-bit key, and the uniform of step ``t`` is a hash (splitmix64) of the
  key, ``t`` and the stream (0: the agent, 1: the environment). An episode's
  outcome then depends only on its key and never on what else is in the batch,
  so results do not change with how work is batched or parallelized;
- a ``numpy.random.Generator``: uniforms drawn in order, the agent's first and
  the environment's second at every step, one per live episode in batch order.
  A single episode with a deterministic agent then consumes the generator
  exactly as gymnasium's toy-text ``step`` does (one ``random()`` per step),
  which the tests use to replay ``env.step`` rollouts of the rainy taxi.

Examples
--------
>>> from factored_reco.envs.taxi import taxi_dynamics
>>> from factored_reco.experts import OptimalExpert
>>> dyn = taxi_dynamics()
>>> expert = OptimalExpert(dyn)
>>> table = PolicyTable.from_actions(expert.actions_, dyn.n_actions)
>>> starts = np.array([0, 17, 123])
>>> out = rollout_tables(dyn, [table], starts, keys=episode_keys(0, 3))
>>> out.returns, out.requests, out.terminated
(array([19., 12., 10.]), array([0, 0, 0]), array([ True,  True,  True]))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from factored_reco.base import REQUEST
from factored_reco.envs.tabular import TabularDynamics
from factored_reco.exceptions import ConfigError
from factored_reco.recovery import _jit

__all__ = [
    "PolicyTable",
    "RolloutResult",
    "rollout_tables",
    "rollout_env_tables",
    "episode_keys",
    "episode_keys_of",
    "counter_uniforms",
]

_MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(k) for k in (30, 27, 31, 11))


def _mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on a uint64 array (wrapping arithmetic)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def episode_keys(seed, n: int) -> np.ndarray:
    """``n`` distinct-looking 64-bit episode keys from a seed (int or ``SeedSequence``).

    Examples
    --------
    >>> k = episode_keys(3, 4)
    >>> k.dtype, len(set(k.tolist())), bool((k == episode_keys(3, 4)).all())
    (dtype('uint64'), 4, True)
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    base = np.uint64(int(ss.generate_state(1, dtype=np.uint64)[0]))
    with np.errstate(over="ignore"):
        return _mix64(base + np.arange(n, dtype=np.uint64) * np.uint64(_GOLDEN))


def episode_keys_of(seeds, n: int) -> np.ndarray:
    """:func:`episode_keys` of several seeds at once: ``(len(seeds), n)``, row ``i`` that of ``seeds[i]``.

    Examples
    --------
    >>> ss = [np.random.SeedSequence(1), np.random.SeedSequence(2)]
    >>> bool((episode_keys_of(ss, 3)[1] == episode_keys(ss[1], 3)).all())
    True
    """
    base = np.array([int(s.generate_state(1, dtype=np.uint64)[0]) for s in seeds], dtype=np.uint64)
    return _mix64(base[:, None] + np.arange(n, dtype=np.uint64) * np.uint64(_GOLDEN))


def counter_uniforms(keys: np.ndarray, step, stream: int) -> np.ndarray:
    """Uniforms in ``[0, 1)``, one per key, for one step (or one step per key) and stream.

    53-bit precision. ``step`` is an int, or an array of one step per key
    (episodes that are at different steps); the uniform of a key and a step
    is the same either way.

    Examples
    --------
    >>> k = episode_keys(0, 3)
    >>> bool(np.all(counter_uniforms(k, np.array([4, 4, 4]), 0) == counter_uniforms(k, 4, 0)))
    True
    """
    if np.ndim(step) == 0:
        offset = np.uint64(((2 * int(step) + int(stream) + 1) * _GOLDEN) & _MASK64)
    else:
        count = 2 * np.asarray(step, dtype=np.int64) + int(stream) + 1
        with np.errstate(over="ignore"):
            offset = count.astype(np.uint64) * np.uint64(_GOLDEN)
    with np.errstate(over="ignore"):
        z = _mix64(_mix64(keys + offset) ^ offset)
    return (z >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


class PolicyTable:
    """A tabular agent under supervision: an action distribution and a request flag per state.

    Attributes
    ----------
    probs : float64 array (S, A)
        Action probabilities of every state; a requesting state holds the
        supervisor's (expert's) action.
    request : bool array (S,)
        Whether the agent asks the supervisor in that state.

    Examples
    --------
    >>> t = PolicyTable.from_actions([1, 0, 2], 3, request=[False, True, False])
    >>> t.probs
    array([[0., 1., 0.],
           [1., 0., 0.],
           [0., 0., 1.]])
    >>> code, sto = PolicyTable(np.array([[0.5, 0.5], [0.0, 1.0]]), [False, False]).codes()
    >>> code.tolist(), sto.tolist()               # row 0 draws, row 1 takes action 1
    ([-1, 1], [[0.5, 0.5]])
    """

    __slots__ = ("_probs", "request", "_codes", "_n_actions")

    def __init__(self, probs, request):
        self._probs = probs
        self.request = request
        self._codes = None

    @classmethod
    def _coded(cls, code, stochastic, request, n_actions: int) -> PolicyTable:
        """A table given by :meth:`codes` (``probs`` made on first access)."""
        table = cls.__new__(cls)
        table._probs = None
        table.request = request
        table._codes = (code, stochastic)
        table._n_actions = n_actions
        return table

    @property
    def probs(self) -> np.ndarray:
        if self._probs is None:
            code, sto = self._codes
            probs = np.zeros((len(code), self._n_actions))
            det = code >= 0
            probs[np.flatnonzero(det), code[det]] = 1.0
            probs[~det] = sto[-1 - code[~det]]
            self._probs = probs
        return self._probs

    def codes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(code, stochastic)``: the action of every state, or ``-1 - j`` where it draws from ``stochastic[j]``.

        A state whose largest probability is 1 takes that action (the first
        such); the others draw from their row of ``probs``, kept in
        ``stochastic`` in the order of the states.
        """
        if self._codes is None:
            probs = np.asarray(self._probs)
            code = np.argmax(probs, axis=1)
            sto = np.flatnonzero(probs[np.arange(len(code)), code] < 1.0)
            code[sto] = -1 - np.arange(len(sto))
            self._codes = (code, probs[sto])
        return self._codes

    @classmethod
    def from_actions(cls, actions, n_actions: int, request=None) -> PolicyTable:
        """A deterministic agent: one action per state (``request`` default: none)."""
        actions = np.array(actions, dtype=np.int64)
        if np.any(actions < 0) or np.any(actions >= n_actions):
            raise ConfigError(
                f"actions must lie in 0..{n_actions - 1}; replace REQUEST ({REQUEST}) rows with the "
                "supervisor's action and flag them in request"
            )
        req = (
            np.zeros(len(actions), dtype=bool)
            if request is None
            else np.asarray(request, dtype=bool)
        )
        return cls._coded(actions, np.zeros((0, n_actions)), req, n_actions)

    @classmethod
    def supervised(cls, probs, requested, supervisor_actions) -> PolicyTable:
        """An agent's probabilities where ``requested`` rows are answered by ``supervisor_actions``."""
        probs = np.array(probs, dtype=np.float64)
        requested = np.asarray(requested, dtype=bool)
        sup = np.asarray(supervisor_actions, dtype=np.int64)
        probs[requested] = 0.0
        probs[np.flatnonzero(requested), sup[requested]] = 1.0
        return cls(probs, requested)

    @property
    def n_states(self) -> int:
        return len(self.request) if self._probs is None else self._probs.shape[0]


@dataclass(frozen=True, eq=False)
class RolloutResult:
    """Per-episode outcomes of :func:`rollout_tables`, in the order of the inputs.

    Attributes
    ----------
    returns : float64 (n,)
        Total (undiscounted) reward.
    requests : int64 (n,)
        Supervisor calls.
    steps : int64 (n,)
        Steps taken (``max_steps`` for a truncated episode).
    terminated : bool (n,)
        Whether the episode ended by itself before the cap.
    end_rewards : float64 (n,)
        Reward of the transition that ended the episode by itself (``nan``
        for an episode cut by the cap).
    request_log : dict of arrays, or None
        With ``log_requests=True``: every requested step, as arrays
        ``episode`` (index into the inputs), ``state``, ``action`` (the
        supervisor's), ``next_state``, ``reward``, ``terminated``, ``failed``,
        in the order the steps were taken (by step, then by episode).
    failures : int64 (n,)
        Failure steps of each episode (by the ``failure`` table given; zeros
        without one).
    """

    returns: np.ndarray
    requests: np.ndarray
    steps: np.ndarray
    terminated: np.ndarray
    end_rewards: np.ndarray
    request_log: dict | None = None
    failures: np.ndarray | None = None


def _stack(tables: Sequence[PolicyTable], n_states: int, n_actions: int):
    """The stacked tables as ``(code, request, cdf)``, one row per (table, state).

    ``code[row]`` is the action of a deterministic row, or ``-1 - j`` for a
    stochastic one, whose normalized cumulative distribution is ``cdf[j]``
    (only the stochastic rows get one: most rows of most agents hold one
    action).
    """
    codes, requests, cdfs = [], [], []
    n_sto = 0
    for t in tables:
        if t._probs is not None and np.shape(t._probs) != (n_states, n_actions):
            raise ConfigError(
                f"policy tables must have shape ({n_states}, {n_actions}); got {np.shape(t._probs)}"
            )
        code, sto = t.codes()
        if t._probs is None and (len(code) != n_states or t._n_actions != n_actions):
            raise ConfigError(
                f"policy tables must have shape ({n_states}, {n_actions}); got "
                f"({len(code)}, {t._n_actions})"
            )
        # a deterministic row needs no uniform: its action; a stochastic one its cdf
        if len(sto):
            cdf = np.cumsum(sto, axis=1)
            cdf /= cdf[:, -1:]
            code = np.where(code < 0, code - n_sto, code)
            n_sto += len(sto)
            cdfs.append(cdf)
        if np.shape(t.request) != (n_states,):
            raise ConfigError(
                f"policy tables' request flags must have shape ({n_states},); got {np.shape(t.request)}"
            )
        codes.append(code)
        requests.append(t.request)
    if not tables:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool), np.zeros((0, n_actions))
    cdf = np.concatenate(cdfs) if cdfs else np.zeros((0, n_actions))
    return np.concatenate(codes).astype(np.int64, copy=False), np.concatenate(requests), cdf


def _checked_inputs(tables, starts, table_index, keys, rng, max_steps: int):
    """``(starts, table_index, keys)`` of :func:`rollout_tables` as arrays, each checked."""
    if (keys is None) == (rng is None):
        raise ConfigError(
            "rollout_tables needs exactly one source of randomness: keys=... or rng=..."
        )
    if max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1; got {max_steps}")
    starts = np.asarray(starts, dtype=np.int64)
    n = len(starts)
    tix = (
        np.zeros(n, dtype=np.int64)
        if table_index is None
        else np.asarray(table_index, dtype=np.int64)
    )
    if tix.shape != (n,) or (n and (tix.min() < 0 or tix.max() >= len(tables))):
        raise ConfigError(
            f"table_index must hold one index in 0..{len(tables) - 1} per start state"
        )
    if keys is not None:
        keys = np.asarray(keys, dtype=np.uint64)
        if keys.shape != (n,):
            raise ConfigError(f"keys must have shape ({n},); got {keys.shape}")
    return starts, tix, keys


def _failure_table(failure, S: int, A: int, K: int):
    """The ``(S * A, K)`` failure flags of the dynamics' outcomes, or None."""
    if failure is None:
        return None
    fail = np.asarray(failure, dtype=bool)
    if fail.shape != (S, A, K):
        raise ConfigError(f"failure must have shape ({S}, {A}, {K}); got {fail.shape}")
    return fail.reshape(S * A, K)


def _request_log(log: list) -> dict:
    """The requested steps of a rollout as arrays (:attr:`RolloutResult.request_log`)."""
    names = ("episode", "state", "action", "next_state", "reward", "terminated", "failed")
    dtypes = (np.int64, np.int64, np.int64, np.int64, np.float64, bool, bool)
    return {
        k: (np.concatenate([e[i] for e in log]) if log else np.zeros(0, dtype=dt)).astype(dt)
        for i, (k, dt) in enumerate(zip(names, dtypes))
    }


def rollout_tables(
    dynamics: TabularDynamics,
    tables: Sequence[PolicyTable],
    starts,
    *,
    table_index=None,
    keys=None,
    rng: np.random.Generator | None = None,
    max_steps: int = 200,
    log_requests: bool = False,
    takeover=None,
    covered=None,
    supervisor_actions=None,
    failure=None,
) -> RolloutResult:
    """Roll out episodes of many supervised tabular agents in one vectorized loop.

    Parameters
    ----------
    dynamics : TabularDynamics
        The true environment.
    tables : sequence of PolicyTable
        The agents.
    starts : int array (n,)
        Start state id of every episode.
    table_index : int array (n,), optional
        Which table each episode follows (default: all follow ``tables[0]``).
    keys : uint64 array (n,), optional
        Counter-based randomness, one key per episode (see :func:`episode_keys`).
    rng : numpy.random.Generator, optional
        Sequential randomness instead of ``keys`` (exactly one of the two).
    max_steps : int
        Episode cap.
    log_requests : bool
        Also return every requested step (:attr:`RolloutResult.request_log`):
        what a supervisor's answers add to an agent's data.
    takeover : bool array (n_tables,), optional
        Tables whose requests hand control to the supervisor until the
        episode is back in ``covered`` (HG-DAgger's gating: the supervisor
        takes over where the agent asks and gives control back on the
        agent's data); every step under the supervisor's control counts as
        a request. Needs ``covered`` and ``supervisor_actions``.
    covered : bool array (n_tables, S), optional
        Per table, the states where a takeover ends (the agent's ``S_D``).
    supervisor_actions : int array (S,), optional
        The supervisor's action in every state (during a takeover).
    failure : bool array (S, A, K), optional
        Which outcomes of the dynamics' tables are failure steps (the
        model's rule on ``dynamics.rewards`` and ``dynamics.terminated``,
        :func:`~factored_reco.data.failures.failure_judge`); counted per
        episode in :attr:`RolloutResult.failures`.

    Returns
    -------
    RolloutResult
    """
    S, A, K = dynamics.probs.shape
    starts, tix, keys = _checked_inputs(tables, starts, table_index, keys, rng, max_steps)
    n = len(starts)
    code, request, cdf = _stack(tables, S, A)
    if takeover is not None and supervisor_actions is None:
        raise ConfigError("takeover needs supervisor_actions (S,): the supervisor's action")
    gate = _gate(takeover, covered, len(tables), S, tix)
    sup = None if gate is None else np.asarray(supervisor_actions, dtype=np.int64)
    fail = _failure_table(failure, S, A, K)
    outcome_cdf = np.cumsum(dynamics.probs.reshape(S * A, K), axis=1) if K > 1 else None
    if keys is not None and gate is None and not log_requests and _worth_compiling(n, max_steps):
        return _compiled_rollout(
            code, request, cdf, starts, tix * S, keys, dynamics, fail, outcome_cdf, max_steps
        )
    # one outcome per (s, a): flat look-ups, no draw
    flat = (S * A,) if K == 1 else (S * A, K)
    nxt, rew, term = (
        x.reshape(flat) for x in (dynamics.next_states, dynamics.rewards, dynamics.terminated)
    )
    fail = None if fail is None else fail.reshape(flat)

    def uniforms(live_keys, count, t, stream):
        if rng is not None:
            return rng.random(count)
        return counter_uniforms(live_keys, t, stream)

    # per live episode, in step with `live`: its state, its table's first row, and what it
    # has collected (totals in the same order as adding them step by step into the outputs)
    returns = np.zeros(n)
    requests = np.zeros(n, dtype=np.int64)
    failures = np.zeros(n, dtype=np.int64)
    steps = np.full(n, max_steps, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    end_rewards = np.full(n, np.nan)
    live = np.arange(n)
    s = starts.copy()
    base = tix * S
    k_live = keys
    got = np.zeros(n)  # reward so far
    asked_n = np.zeros(n, dtype=np.int64)  # requests so far
    failed_n = np.zeros(n, dtype=np.int64)  # failure steps so far
    log: list[tuple] = []
    with np.errstate(over="ignore"):
        for t in range(max_steps):
            if len(live) == 0:
                break
            row = base + s
            a = code[row]
            sto = np.flatnonzero(a < 0)
            if len(sto):
                u = uniforms(None if k_live is None else k_live[sto], len(sto), t, 0)
                a[sto] = np.minimum((u[:, None] >= cdf[-1 - a[sto]]).sum(axis=1), A - 1)
            asked = request[row]
            if gate is not None:
                asked, hold = gate(asked, row, live)
                a[hold] = sup[s[hold]]
            asked_n += asked
            sa = s * A + a
            if K == 1:
                s2, r, done = nxt[sa], rew[sa], term[sa]
                f = fail[sa] if fail is not None else None
            else:
                u = uniforms(k_live, len(live), t, 1)
                k = np.minimum((u[:, None] >= outcome_cdf[sa]).sum(axis=1), K - 1)
                s2, r, done = nxt[sa, k], rew[sa, k], term[sa, k]
                f = fail[sa, k] if fail is not None else None
            got += r
            if f is not None:
                failed_n += f
            if log_requests and asked.any():
                if f is None:
                    f = np.zeros(len(sa), dtype=bool)
                log.append(
                    (live[asked], s[asked], a[asked], s2[asked], r[asked], done[asked], f[asked])
                )
            if done.any():
                ended = np.flatnonzero(done)
                out = live[ended]
                steps[out] = t + 1
                terminated[out] = True
                end_rewards[out] = r[ended]
                returns[out] = got[ended]
                requests[out] = asked_n[ended]
                failures[out] = failed_n[ended]
                keep = ~done
                live, s2, base = live[keep], s2[keep], base[keep]
                got, asked_n, failed_n = got[keep], asked_n[keep], failed_n[keep]
                if k_live is not None:
                    k_live = k_live[keep]
            s = s2
    # the episodes cut by the cap
    returns[live], requests[live], failures[live] = got, asked_n, failed_n
    request_log = _request_log(log) if log_requests else None
    return RolloutResult(returns, requests, steps, terminated, end_rewards, request_log, failures)


#: Episodes x cap from which the compiled rollout is worth loading numba for (about 0.1 s of numpy loop).
_JIT_MIN_STEPS = 2_000_000


def _worth_compiling(n_episodes: int, max_steps: int) -> bool:
    return _jit.worth(float(n_episodes) * max_steps, _JIT_MIN_STEPS)


def _compiled_rollout(
    code, request, cdf, starts, base, keys, dynamics, fail, outcome_cdf, max_steps
) -> RolloutResult:
    """:func:`rollout_tables` by the compiled kernel (:mod:`factored_reco.experiments._rollout_kernel`)."""
    S, A, K = dynamics.probs.shape
    kern = _jit.kernel("experiments._rollout_kernel")
    returns, requests, failures, steps, terminated, end_rewards = kern.rollout(
        code,
        np.ascontiguousarray(request, dtype=bool),
        np.ascontiguousarray(cdf, dtype=np.float64).reshape(-1, A),
        starts,
        base.astype(np.int64, copy=False),
        keys,
        np.ascontiguousarray(dynamics.next_states.reshape(S * A, K), dtype=np.int64),
        np.ascontiguousarray(dynamics.rewards.reshape(S * A, K), dtype=np.float64),
        np.ascontiguousarray(dynamics.terminated.reshape(S * A, K), dtype=bool),
        np.zeros((0, K), dtype=bool) if fail is None else fail.reshape(S * A, K),
        np.ones((0, K)) if outcome_cdf is None else outcome_cdf,
        A,
        int(max_steps),
    )
    return RolloutResult(returns, requests, steps, terminated, end_rewards, None, failures)


def rollout_env_tables(
    stepper,
    tables: Sequence[PolicyTable | None],
    seeds,
    *,
    table_index,
    keys,
    supervisor,
    judge=None,
    log_requests: bool = False,
    takeover=None,
    covered=None,
) -> RolloutResult:
    """:func:`rollout_tables` in an environment without a ``P`` table: it steps itself.

    Every episode resets with its seed (the same seeds for every agent: the
    same start states) and steps its environment
    (:meth:`~factored_reco.envs.stepping.EnvStepper.rollout`); an agent's
    action is drawn from its table with the episode's counter-based uniforms
    (stream 0, as :func:`rollout_tables`), and where it requests, the
    ``supervisor`` answers (``act_batch`` on the factored states), counted as
    a request. A table of ``None`` is the supervisor itself acting (the
    expert agent; nothing counted).

    Parameters
    ----------
    stepper : EnvStepper
    tables : sequence of PolicyTable or None
    seeds : int array (n,)
        The reset seed of every episode.
    table_index, keys : arrays (n,)
        Which table each episode follows, and its 64-bit key (:func:`episode_keys`).
    supervisor : object with ``act_batch``
    judge : callable, optional
        ``judge(rewards, terminated) -> bool array``: the failure steps
        (:func:`~factored_reco.data.failures.failure_judge`), counted per
        episode in :attr:`RolloutResult.failures` and flagged in the
        request log.
    log_requests : bool
        Also return every requested step (:attr:`RolloutResult.request_log`,
        states as ground state ids, by step then by episode as
        :func:`rollout_tables` logs them).
    takeover : bool array (n_tables,), optional
        Tables whose requests hand control to the supervisor until the
        episode is back in ``covered`` (HG-DAgger's gating, as in
        :func:`rollout_tables`); every step under the supervisor's control
        counts as a request and is answered by ``supervisor``.
    covered : bool array (n_tables, S), optional
        Per table, the states where a takeover ends (the agent's ``S_D``).

    Returns
    -------
    RolloutResult
    """
    from factored_reco.model.space import FactoredSpace

    model = stepper.model
    space = FactoredSpace(model.sizes)
    S, A = space.n, model.n_actions
    itself = np.array([t is None for t in tables], dtype=bool)
    filler = PolicyTable.from_actions(np.zeros(S, dtype=np.int64), A)
    code, request, cdf = _stack([filler if t is None else t for t in tables], S, A)
    tix = np.asarray(table_index, dtype=np.int64)
    keys = np.asarray(keys, dtype=np.uint64)
    if tix.shape != (len(seeds),) or keys.shape != (len(seeds),):
        raise ConfigError("table_index and keys must hold one entry per seed")
    gate = _gate(takeover, covered, len(tables), S, tix)

    def act(states, episodes, steps):
        t = tix[episodes]
        row = t * S + space.encode(states, check_input=False)
        a = code[row]
        sto = np.flatnonzero(a < 0)
        if len(sto):
            u = counter_uniforms(keys[episodes[sto]], steps[sto], 0)
            a[sto] = np.minimum((u[:, None] >= cdf[-1 - a[sto]]).sum(axis=1), A - 1)
        by_sup = itself[t]
        asked = request[row] & ~by_sup
        if gate is not None:
            asked = gate(asked, row, episodes)[0]
        ask = asked | by_sup
        if ask.any():
            a[ask] = supervisor.act_batch(states[ask])
        return a, asked

    out = stepper.rollout(act, seeds, transitions=log_requests, judge=judge)
    log = None
    if log_requests:
        asked = out["flags"] > 0
        order = np.flatnonzero(asked)[np.lexsort((out["episode"][asked], out["step"][asked]))]
        failed = (
            np.asarray(judge(out["rewards"][order], out["terminated"][order]), dtype=bool)
            if judge is not None
            else np.zeros(len(order), dtype=bool)
        )
        log = {
            "episode": out["episode"][order].astype(np.int64),
            "state": space.encode(out["states"][order], check_input=False).astype(np.int64),
            "action": out["actions"][order].astype(np.int64),
            "next_state": space.encode(out["next_states"][order], check_input=False).astype(
                np.int64
            ),
            "reward": out["rewards"][order].astype(np.float64),
            "terminated": out["terminated"][order].astype(bool),
            "failed": failed,
        }
    return RolloutResult(
        out["returns"],
        out["flag_counts"],
        out["lengths"],
        out["ended"],
        out["end_rewards"],
        request_log=log,
        failures=out["failure_counts"],
    )


def _gate(takeover, covered, n_tables: int, S: int, tix: np.ndarray):
    """HG-DAgger's gating, one step at a time: ``gate(asked, row, episodes) -> (asked, held)``.

    An episode of a ``takeover`` table that requests stays under the
    supervisor's control until it reaches a ``covered`` state of its table
    (the state it reaches is the agent's again). ``gate`` takes the live
    episodes' requests, their rows of the stacked tables and their indices
    into the inputs; it returns the steps the supervisor answers (the
    requests and the held steps) and the held steps alone. The same for
    :func:`rollout_tables` and :func:`rollout_env_tables`; None without
    ``takeover``.
    """
    if takeover is None:
        return None
    takeover = np.asarray(takeover, dtype=bool)
    if covered is None or takeover.shape != (n_tables,):
        raise ConfigError("takeover needs one flag per table, with covered (n_tables, S)")
    cov = np.asarray(covered, dtype=bool).reshape(-1)
    if cov.shape != (n_tables * S,):
        raise ConfigError(f"covered must have shape ({n_tables}, {S})")
    taking = np.zeros(len(tix), dtype=bool)  # per episode (each starts under the agent's control)
    tk = takeover[tix]

    def gate(asked, row, episodes):
        hold = taking[episodes] & ~cov[row]
        taking[episodes] = hold | (asked & tk[episodes])
        return asked | hold, hold

    return gate
