"""``check_policy``: the policy protocol's contract, run on any agent or a user's own expert.

In the spirit of scikit-learn's ``check_estimator`` and gymnasium's
``check_env``: :func:`check_policy` calls a policy on states of its model and
raises :class:`~factored_reco.exceptions.PolicyCheckError` (an
``AssertionError``) naming the first clause it breaks, the state and what
differed. The clauses (``POLICY_CHECKS``):

- ``actions``: ``act_batch(states)`` returns one integer action per row, each
  an action index of the model or :data:`~factored_reco.base.REQUEST`;
- ``empty_batch``: a ``(0, k)`` batch gives a ``(0,)`` array;
- ``act_agrees_with_act_batch``: ``act(s) == act_batch([s])[0]`` (a stochastic
  policy: both draw from the same distribution);
- ``probabilities``: ``action_probabilities(states)`` is ``(n, n_actions + 1)``,
  finite, non-negative, each row summing to one, ``REQUEST`` the last column;
- ``probabilities_match_actions``: what ``act_batch`` returns is what
  ``action_probabilities`` says (one-hot rows for a deterministic policy;
  frequencies within five standard deviations for a stochastic one);
- ``batch_order``: a deterministic policy's answer for a state does not
  depend on the other rows of the batch;
- ``input_unchanged``: the states passed in are not modified;
- ``out_of_domain_rejected``: a state outside the model's domain (a value
  past a variable's size, a negative or fractional value, NaN, a wrong
  length) raises a :class:`~factored_reco.exceptions.FactoredRecoError`
  instead of being answered (checked for the toolkit's own policies; a
  user's object, which the toolkit calls with validated states only, is
  skipped with the reason);
- ``deterministic_under_seed``: two copies of the policy give the same
  answers call after call, whatever numpy's global random state is (no
  global seeding, no hidden clock).

Examples
--------
>>> from factored_reco import Dataset, ImitationPolicy, load_model
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1]] * 3, actions=[2, 2, 0],
...                next_states=[[0, 1, 0, 1]] * 2 + [[1, 0, 0, 1]])
>>> results = check_policy(ImitationPolicy(seed=0).fit(data), model)
>>> [r.name for r in results if r.status == "passed"] == list(POLICY_CHECKS)
True

A user's expert as a plain function of the state:

>>> def expert(state):
...     return 0 if state[0] < 4 else 1
>>> [(r.name, r.status) for r in check_policy(expert, model)][-2:]
[('out_of_domain_rejected', 'skipped'), ('deterministic_under_seed', 'passed')]
>>> check_policy(lambda s: 9, model)
Traceback (most recent call last):
...
factored_reco.exceptions.PolicyCheckError: check_policy(<lambda>): actions: act_batch returned 9 for state [...], which is neither an action index (0..5: south, north, east, west, pickup, dropoff) nor REQUEST (-1)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from factored_reco._validation import FIELDS, Bound, as_rng
from factored_reco.base import REQUEST, BasePolicy, probabilities_of_actions
from factored_reco.exceptions import FactoredRecoError, ParameterError, PolicyCheckError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["check_policy", "PolicyCheck", "POLICY_CHECKS"]

#: The clauses of the contract, in the order :func:`check_policy` runs them.
POLICY_CHECKS = (
    "actions",
    "empty_batch",
    "act_agrees_with_act_batch",
    "probabilities",
    "probabilities_match_actions",
    "batch_order",
    "input_unchanged",
    "out_of_domain_rejected",
    "deterministic_under_seed",
)

#: Standard deviations a sampled frequency may be from its probability.
_SIGMAS = 5.0


@dataclass(frozen=True)
class PolicyCheck:
    """One clause of the contract: ``passed`` or ``skipped`` (with the reason)."""

    name: str
    status: str
    detail: str = ""


class _Wrapped:
    """The protocol around what a user hands over: an object with ``act``/``act_batch``, or a function."""

    def __init__(self, policy):
        self.policy = policy
        self.has_batch = callable(getattr(policy, "act_batch", None))
        self.has_act = callable(getattr(policy, "act", None))
        self.has_probabilities = callable(getattr(policy, "action_probabilities", None))
        if not (self.has_batch or self.has_act or callable(policy)):
            raise PolicyCheckError(
                f"check_policy: {type(policy).__name__} is not a policy: it has neither "
                f"act_batch(states) nor act(state) and is not a function state -> action"
            )

    def act(self, state):
        if self.has_act:
            return self.policy.act(state)
        if self.has_batch:
            return np.asarray(self.policy.act_batch(np.asarray(state)[None, :]))[0]
        return self.policy(state)

    def act_batch(self, states):
        if self.has_batch:
            return self.policy.act_batch(states)
        return np.array([self.act(s) for s in states])


def _name(policy) -> str:
    return getattr(policy, "__name__", None) or type(policy).__name__


def _sample_states(policy, model: FactoredModel, n: int, rng) -> np.ndarray:
    """States of the domain, half of them from the policy's data where it has some."""
    if model.is_discrete:
        states = np.stack([rng.integers(0, s, size=n) for s in model.sizes], axis=1)
    else:
        states = rng.uniform(model.lows, model.highs, size=(n, model.n_variables))
    data = getattr(policy, "data_", None)
    seen = getattr(data, "states", None)
    if isinstance(seen, np.ndarray) and len(seen) and seen.shape[1:] == (model.n_variables,):
        pick = rng.choice(len(seen), size=min(n // 2, len(seen)), replace=False)
        states[: len(pick)] = seen[pick]
    return states


class _Checker:
    def __init__(self, policy, model: FactoredModel, states: np.ndarray, draws: int, seed: int):
        self.raw = policy
        self.policy = _Wrapped(policy)
        self.model = model
        self.states = states
        self.draws = draws
        self.seed = seed
        self.label = f"check_policy({_name(policy)})"
        self.stochastic = bool(getattr(policy, "stochastic", False))
        self.own = isinstance(policy, BasePolicy)

    def fail(self, clause: str, message: str) -> PolicyCheckError:
        return PolicyCheckError(f"{self.label}: {clause}: {message}")

    def state_text(self, state) -> str:
        return "[" + ", ".join(f"{v:g}" for v in np.asarray(state, dtype=float)) + "]"

    def actions(self, out, states, clause: str = "actions") -> np.ndarray:
        """``out`` checked to be one valid action per state; as int64."""
        try:
            arr = np.asarray(out)
            if arr.dtype == object:
                arr = arr.astype(float)
        except (TypeError, ValueError):
            raise self.fail(
                clause, f"the policy returned {out!r:.80}; expected integer actions"
            ) from None
        if arr.dtype.kind == "b":
            raise self.fail(clause, "the policy returned booleans; expected integer actions")
        if arr.shape != (len(states),):
            raise self.fail(
                clause,
                f"act_batch returned shape {arr.shape} for {len(states)} states; expected ({len(states)},)",
            )
        if arr.dtype.kind == "f":
            bad = ~np.isfinite(arr) | (arr != np.round(arr))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise self.fail(
                    clause,
                    f"act_batch returned {float(arr[i]):g} for state {self.state_text(states[i])}"
                    f"{' (None or NaN)' if np.isnan(arr[i]) else ''}; expected an integer action",
                )
        elif arr.dtype.kind not in "iu":
            raise self.fail(
                clause, f"act_batch returned {arr.dtype} values; expected integer actions"
            )
        arr = arr.astype(np.int64)
        ok = (arr == REQUEST) | ((arr >= 0) & (arr < self.model.n_actions))
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise self.fail(
                clause,
                f"act_batch returned {arr[i]} for state {self.state_text(states[i])}, which is "
                f"neither an action index (0..{self.model.n_actions - 1}: "
                f"{', '.join(self.model.actions)}) nor REQUEST ({REQUEST})",
            )
        return arr

    def probabilities(self, states) -> np.ndarray | None:
        if not self.policy.has_probabilities:
            return None
        probs = np.asarray(self.raw.action_probabilities(states), dtype=float)
        shape = (len(states), self.model.n_actions + 1)
        if probs.shape != shape:
            raise self.fail(
                "probabilities", f"shape {probs.shape}; expected {shape} (REQUEST last)"
            )
        if not np.isfinite(probs).all() or (probs < 0).any():
            raise self.fail("probabilities", "entries must be finite and non-negative")
        sums = probs.sum(axis=1)
        if not np.allclose(sums, 1.0, atol=1e-9, rtol=0):
            i = int(np.argmax(np.abs(sums - 1)))
            raise self.fail(
                "probabilities",
                f"the row of state {self.state_text(states[i])} sums to {sums[i]:.12g}, not 1",
            )
        return probs

    def frequencies(self, states, draws: int) -> np.ndarray:
        reps = np.repeat(states, draws, axis=0)
        acts = self.actions(self.policy.act_batch(reps), reps, "probabilities_match_actions")
        cols = np.where(acts == REQUEST, self.model.n_actions, acts).reshape(len(states), draws)
        out = np.zeros((len(states), self.model.n_actions + 1))
        for j in range(out.shape[1]):
            out[:, j] = (cols == j).mean(axis=1)
        return out

    def within(self, freq: np.ndarray, probs: np.ndarray, draws: int) -> np.ndarray:
        sd = np.sqrt(np.clip(probs * (1 - probs), 0, None) / draws)
        return np.abs(freq - probs) <= np.maximum(_SIGMAS * sd, 1e-12)


def _run(c: _Checker) -> list[PolicyCheck]:
    results: list[PolicyCheck] = []

    def passed(name, detail=""):
        results.append(PolicyCheck(name, "passed", detail))

    def skipped(name, detail):
        results.append(PolicyCheck(name, "skipped", detail))

    states = c.states
    before = states.copy()
    acts = c.actions(c.policy.act_batch(states), states)
    passed("actions", f"{len(states)} states")

    empty = np.asarray(c.policy.act_batch(states[:0]))
    if empty.shape != (0,):
        raise c.fail("empty_batch", f"a batch of no states gave shape {empty.shape}; expected (0,)")
    passed("empty_batch")

    probs = c.probabilities(states)
    if probs is None:
        probs = probabilities_of_actions(acts, c.model.n_actions)
    # rows a stochastic policy answers surely (one-hot): every clause of a deterministic one holds there
    sure = np.ones(len(states), dtype=bool) if not c.stochastic else probs.max(axis=1) >= 1.0

    few = np.flatnonzero(sure)[:32]
    singles = [c.policy.act(s) for s in states[few]]
    singles = c.actions(
        np.array(singles, dtype=object) if singles else np.zeros(0, np.int64),
        states[few],
        "act_agrees_with_act_batch",
    )
    diff = np.flatnonzero(singles != acts[few])
    if len(diff):
        i = int(few[diff[0]])
        raise c.fail(
            "act_agrees_with_act_batch",
            f"act(state {c.state_text(states[i])}) = {singles[diff[0]]} but act_batch gives {acts[i]}",
        )
    passed("act_agrees_with_act_batch", f"{len(few)} states")

    if not c.policy.has_probabilities:
        skipped(
            "probabilities",
            "the policy has no action_probabilities (a deterministic one-hot is implied)",
        )
    else:
        passed("probabilities")

    if c.stochastic:
        few = states[: min(len(states), 16)]
        freq = c.frequencies(few, c.draws)
        ok = c.within(freq, probs[: len(few)], c.draws)
        if not ok.all():
            i, j = map(int, np.argwhere(~ok)[0])
            raise c.fail(
                "probabilities_match_actions",
                f"state {c.state_text(few[i])}: column {j} drawn {freq[i, j]:.4f} of {c.draws} times, "
                f"action_probabilities says {probs[i, j]:.4f}",
            )
        passed("probabilities_match_actions", f"{len(few)} states x {c.draws} draws")
    else:
        onehot = probabilities_of_actions(acts, c.model.n_actions)
        bad = np.flatnonzero(np.abs(onehot - probs).max(axis=1) > 1e-12)
        if len(bad):
            i = int(bad[0])
            raise c.fail(
                "probabilities_match_actions",
                f"state {c.state_text(states[i])}: act_batch gives {acts[i]} but action_probabilities "
                f"puts {probs[i].round(4).tolist()}",
            )
        passed("probabilities_match_actions")

    perm = np.random.default_rng(c.seed).permutation(len(states))
    again = c.actions(c.policy.act_batch(states[perm]), states[perm], "batch_order")
    bad = np.flatnonzero((again != acts[perm]) & sure[perm])
    if len(bad):
        i = int(perm[bad[0]])
        raise c.fail(
            "batch_order", f"state {c.state_text(states[i])} got another action in another batch"
        )
    passed("batch_order", f"{int(sure.sum())} states answered surely")

    if not np.array_equal(before, states, equal_nan=True):
        raise c.fail("input_unchanged", "the states passed to the policy were modified")
    passed("input_unchanged")

    _check_out_of_domain(c, passed, skipped)
    _check_determinism(c, passed, skipped)
    return results


def _bad_states(c: _Checker) -> list[tuple[str, np.ndarray]]:
    k = c.model.n_variables
    base = np.asarray(c.states[0], dtype=float)
    cases = [
        ("a wrong length", np.zeros(k + 1)),
        ("NaN", np.where(np.arange(k) == 0, np.nan, base)),
    ]
    if c.model.is_discrete:
        top = base.copy()
        top[0] = c.model.sizes[0]
        neg = base.copy()
        neg[0] = -1
        frac = base.copy()
        frac[0] = 0.5
        cases += [
            (f"{c.model.variable_names[0]} = its size", top),
            ("a negative value", neg),
            ("a fractional value", frac),
        ]
    return cases


def _check_out_of_domain(c: _Checker, passed, skipped) -> None:
    if not c.own:
        skipped(
            "out_of_domain_rejected",
            "not a factored_reco policy: the toolkit validates states before it calls a user's policy",
        )
        return
    for what, state in _bad_states(c):
        for call in ("act", "act_batch"):
            try:
                if call == "act":
                    c.raw.act(state)
                else:
                    c.raw.act_batch(state[None, :])
            except FactoredRecoError:
                continue
            except Exception as exc:  # noqa: BLE001 - the clause is about which error
                raise c.fail(
                    "out_of_domain_rejected",
                    f"{call} on a state with {what} raised {type(exc).__name__}: {exc}; expected a "
                    f"FactoredRecoError naming the state",
                ) from None
            raise c.fail(
                "out_of_domain_rejected", f"{call} answered a state with {what}: {state.tolist()}"
            )
    passed("out_of_domain_rejected")


def _check_determinism(c: _Checker, passed, skipped) -> None:
    try:
        twins = [copy.deepcopy(c.raw) for _ in range(2)]
    except Exception as exc:  # noqa: BLE001 - a user's object may not copy
        skipped(
            "deterministic_under_seed", f"the policy cannot be copied ({type(exc).__name__}: {exc})"
        )
        return
    runs = []
    for i, twin in enumerate(twins):
        # a policy that draws from numpy's global stream answers differently after this
        np.random.seed((c.seed + 1000 * (i + 1)) % 2**32)  # noqa: NPY002
        w = _Wrapped(twin)
        runs.append([np.asarray(w.act_batch(c.states)) for _ in range(3)])
    for r, (a, b) in enumerate(zip(*runs)):
        if not np.array_equal(a, b):
            i = int(np.flatnonzero(a != b)[0])
            raise c.fail(
                "deterministic_under_seed",
                f"two copies of the policy answered state {c.state_text(c.states[i])} differently on call "
                f"{r + 1} ({a[i]} and {b[i]}): it draws from numpy's global random state or a clock; "
                f"draw from a generator seeded by the policy's seed",
            )
    passed("deterministic_under_seed", "3 calls on two copies")


def check_policy(
    policy, model, *, states=None, n_states: int = 256, draws: int = 2000, seed: int = 0
) -> list[PolicyCheck]:
    """Run the policy protocol's contract on ``policy``; raise at the first clause it breaks.

    Parameters
    ----------
    policy : object
        An agent of the toolkit, a user's expert object (``act``/``act_batch``,
        optionally ``action_probabilities`` and a ``stochastic`` flag), or a
        function ``state -> action`` on the value-index vector.
    model : FactoredModel or str
        The model whose states the policy takes (a model or a bundled name/path).
    states : array-like (n, k), optional
        The states to call it on; default: ``n_states`` states of the domain,
        half of them from the policy's data where it has some (``data_``).
    n_states : int
        States drawn when ``states`` is not given.
    draws : int
        Draws per state when comparing a stochastic policy's frequencies with
        its ``action_probabilities``.
    seed : int
        Seed of the states drawn and of the batch permutation.

    Returns
    -------
    list of PolicyCheck
        One entry per clause of ``POLICY_CHECKS``: ``passed``, or ``skipped``
        with the reason.

    Raises
    ------
    PolicyCheckError
        The first clause the policy breaks, with the state and what differed.
    ParameterError
        Bad arguments (not a model, states of the wrong shape).
    """
    model = load_model(model)
    n_states = Bound("int", 1, 10**6).check("n_states", n_states)
    draws = Bound("int", 1, 10**7).check("draws", draws)
    seed = FIELDS["seed"].check("seed", seed)
    rng = as_rng(seed)
    if states is None:
        states = _sample_states(policy, model, int(n_states), rng)
    else:
        states = np.array(states, dtype=np.int64 if model.is_discrete else float)
        if states.ndim != 2 or states.shape[1] != model.n_variables or not len(states):
            raise ParameterError(
                f"states must be a non-empty (n, {model.n_variables}) array of {model.name} states; "
                f"got shape {states.shape}"
            )
    saved = np.random.get_state()  # noqa: NPY002 - restored below
    try:
        return _run(_Checker(policy, model, states, int(draws), int(seed)))
    finally:
        np.random.set_state(saved)  # noqa: NPY002
