"""The two ways ``collect`` steps a tabular model's episodes: the ``P`` table's numpy copy, or ``env.step``.

:func:`episode_source` picks them (the table where the environment has
one), :func:`table_policy` gives the expert's action per state id for the
vectorized table rollouts, :func:`collect_by_steps` runs the expert through
an :class:`~factored_reco.envs.stepping.EnvStepper`, and
:func:`require_table_or_expert` says what a task without a table cannot do.
"""

from __future__ import annotations

import hashlib
import weakref

import numpy as np

from factored_reco.data.user_expert import checked_expert
from factored_reco.envs.stepping import EnvStepper
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.space import FactoredSpace

__all__ = [
    "episode_source",
    "table_policy",
    "table_actions",
    "TrajectoryCache",
    "collect_by_steps",
    "require_table_or_expert",
]


def episode_source(model: FactoredModel, dynamics, max_steps, allow_env_module):
    """``(TabularDynamics or None, EnvStepper or None)``: what steps the episodes.

    ``dynamics`` given as a ``TabularDynamics`` or an ``EnvStepper`` is used
    as it is; otherwise the environment is made and its table read where it
    has one.
    """
    if isinstance(dynamics, EnvStepper):
        return None, dynamics
    if dynamics is not None:
        return dynamics, None
    stepper = EnvStepper(model, max_steps=max_steps, allow_env_module=allow_env_module)
    return stepper.dynamics(), stepper


def table_policy(model: FactoredModel, dyn, expert):
    """The expert as a function of state ids, for the table rollouts.

    The optimal policy of ``P`` when there is no expert; an expert with
    ``act_ids`` (the bundled ones) or an ``actions_`` table (tabulated on every
    state) is looked up; any other is asked on the decoded states, checked.
    """
    if expert is None:
        from factored_reco.experts import OptimalExpert

        return OptimalExpert(dyn).act_ids
    if hasattr(expert, "act_ids"):
        return expert.act_ids
    if getattr(expert, "actions_", None) is not None:
        return expert.actions_.__getitem__
    checked, space = checked_expert(expert, model), FactoredSpace(model.sizes)
    return lambda ids: checked.act_batch(space.decode(ids))


def table_actions(dyn, expert) -> np.ndarray | None:
    """The expert's action in every state when :func:`table_policy` looks it up in a table, else None.

    The optimal expert's ``actions_`` (its ``act_ids`` is that look-up), or
    the ``actions_`` table of an expert without ``act_ids``; None for any
    other expert (asked as the episodes run).
    """
    from factored_reco.experts import OptimalExpert

    if type(expert) is OptimalExpert or not hasattr(expert, "act_ids"):
        actions = getattr(expert, "actions_", None)
        if isinstance(actions, np.ndarray) and actions.shape == (dyn.n_states,):
            return actions
    return None


class TrajectoryCache:
    """Every start state's episode under a deterministic table policy in deterministic dynamics, rolled out once.

    With one outcome per ``(s, a)`` and one action per state, the episode
    from a start state is always the same; :meth:`rollout` steps the start
    states it has not seen (through the one collect loop,
    :func:`~factored_reco.data.collection.rollout_batch`) and copies the
    others, so its result is :func:`~factored_reco.data.collection.rollout`'s
    (which draws nothing from its generator there). At most
    :data:`MAX_ROWS` transitions are kept per policy; beyond, episodes are
    stepped and not kept.
    """

    #: Transitions kept per (dynamics, policy, cap).
    MAX_ROWS = 2_000_000

    def __init__(self, dyn, actions: np.ndarray, max_steps: int, space, roll):
        self.dyn, self.actions, self.max_steps = dyn, np.array(actions, dtype=np.int64), max_steps
        self.space, self.roll = space, roll
        self.first = np.full(dyn.n_states, -1, dtype=np.int64)
        self.length = np.zeros(dyn.n_states, dtype=np.int64)
        self.rows = {}

    @classmethod
    def of(cls, dyn, actions: np.ndarray, max_steps: int, space, roll) -> TrajectoryCache:
        """The cache of ``dyn``, ``actions`` (by content), ``max_steps`` and ``space``.

        With a :class:`~factored_reco.model.space.FactoredSpace`, the states
        come back as its value indices (``space.decode`` of the ids), else as
        ids. ``roll`` is the collect loop that steps new start states
        (:func:`~factored_reco.data.collection.rollout_batch`).
        """
        per_dyn = _CACHES.setdefault(dyn, {})
        key = (
            hashlib.blake2b(np.ascontiguousarray(actions).tobytes(), digest_size=16).digest(),
            max_steps,
            None if space is None else tuple(space.sizes.tolist()),
        )
        cache = per_dyn.get(key)
        if cache is None:
            if len(per_dyn) >= 8:  # a few policies per environment (an experiment has one)
                per_dyn.pop(next(iter(per_dyn)))
            cache = per_dyn[key] = cls(dyn, actions, max_steps, space, roll)
        return cache

    def _step(self, starts: np.ndarray, who: str) -> dict:
        step = self.dyn.step
        return self.roll(
            lambda s, a, t: step(s, a),
            self.actions.__getitem__,
            starts,
            self.max_steps,
            n_actions=self.dyn.n_actions,
            who=who,
        )

    def rollout(self, starts, who: str = "rollout") -> dict:
        """``rollout``'s arrays (``states, actions, next_states, rewards, terminated, episode``) for ``starts``.

        The states are ids, or value indices with the cache's ``space``.
        """
        from factored_reco.data._arguments import TransitionBudget

        starts = np.asarray(starts, dtype=np.int64)
        new = np.unique(starts[self.first[starts] < 0])
        if len(new):
            out = self._step(new, who)
            lengths = np.bincount(out["episode"], minlength=len(new))
            held = len(self.rows.get("actions", ()))
            if held + len(out["actions"]) > self.MAX_ROWS:  # full: step these episodes anew
                out = _renumbered(self._step(starts, who))
                if self.space is not None:
                    for k in ("states", "next_states"):
                        out[k] = self.space.decode(out[k], check_input=False)
                return out
            self.first[new] = held + np.cumsum(lengths) - lengths
            self.length[new] = lengths
            if self.space is not None:  # kept as value indices: gathered rows, never decoded again
                for k in ("states", "next_states"):
                    out[k] = self.space.decode(out[k], check_input=False)
            for k in ("states", "actions", "next_states", "rewards", "terminated"):
                self.rows[k] = np.concatenate([self.rows[k], out[k]]) if k in self.rows else out[k]
        lengths = self.length[starts]
        total = int(lengths.sum())
        TransitionBudget(who).add(total, int(lengths.max(initial=0)) - 1)
        ends = np.cumsum(lengths)
        idx = np.repeat(self.first[starts] - (ends - lengths), lengths) + np.arange(total)
        out = {k: v[idx] for k, v in self.rows.items()}
        out["episode"] = np.repeat(np.arange(len(starts), dtype=np.int64), lengths)
        return out


def _renumbered(out: dict) -> dict:
    out.pop("step", None)
    return out


#: Per dynamics (weakly held), its trajectory caches by policy and cap.
_CACHES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def require_table_or_expert(model: FactoredModel, has_expert: bool, start: str) -> None:
    """What an environment without a ``P`` table cannot do: refused before any work.

    Without ``P`` there is no optimal expert to compute (the user's expert is
    needed) and no list of the states an episode can be in (``start="uniform"``
    cannot start there).

    Raises
    ------
    ConfigError
    """
    if not has_expert:
        raise ConfigError(
            f"{model.source}: [model] env {model.env!r} has no transition table P, so there is "
            "no optimal expert to compute; pass your own: --expert package.module:function "
            "(Python: expert=...), a function state -> action on the value indices"
        )
    if start == "uniform":
        raise ConfigError(
            f"{model.source}: start 'uniform' needs the environment's transition table P (to "
            f"know the states an episode can be in and to start there); [model] env "
            f"{model.env!r} has none: use start 'reset' (--start reset)"
        )


def collect_by_steps(stepper, expert, n: int, rng: np.random.Generator, epsilon: float) -> dict:
    """Expert episodes stepped by ``env.step``, each reset with its own seed drawn from ``rng``."""
    seeds = rng.integers(0, 2**31 - 1, size=int(n))
    n_actions = stepper.model.n_actions
    explore = [np.random.default_rng([int(s), 1]) for s in seeds] if epsilon > 0 else None

    def act(states, episodes, steps):
        a = expert.act_batch(states)
        if explore is None:
            return a
        gens = [explore[e] for e in episodes.tolist()]
        drawn = np.array([g.random() < epsilon for g in gens], dtype=bool)
        for j in np.flatnonzero(drawn):
            a[j] = gens[j].integers(n_actions)
        return a, drawn

    out = stepper.rollout(act, seeds)
    if epsilon > 0:
        out["explored"] = out["flags"].astype(bool)
    return out
