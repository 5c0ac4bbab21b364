"""A tabular model's environment stepped through ``env.step``: no transition table needed.

Where an environment exposes its transition table ``P`` (gymnasium's
toy-text grids), the toolkit steps its numpy copy
(:class:`~factored_reco.envs.tabular.TabularDynamics`), many episodes at
once. Most environments are black boxes: :class:`EnvStepper` runs them as
gymnasium does, ``reset`` then ``step``, observations mapped onto the
model's variables (:mod:`factored_reco.envs.observations`), the action space
checked against the model's actions, episodes capped by gymnasium's
``TimeLimit`` (the registered ``max_episode_steps``, or ``max_steps``; 200
where neither is set).

:meth:`EnvStepper.rollout` runs many episodes over a small pool of
environments: every live episode's state goes to one batched decision, each
environment steps, an ended episode's environment resets for the next one.
Each episode resets with its own seed, so its course depends only on that
seed and the actions taken, never on the pool or the order of the episodes;
the pool's environments are made once and reused by every rollout.

Examples
--------
>>> from factored_reco import FactoredModel
>>> cards = FactoredModel.from_dict({
...     "model": {"name": "cards", "env": "Blackjack-v1"},
...     "variables": {"total": {"size": 32}, "shown": {"size": 11}, "ace": {"size": 2}},
...     "actions": {"names": ["stick", "hit"]},
... })
>>> stepper = EnvStepper(cards)
>>> stepper.has_table, stepper.limit
(False, 200)
>>> out = stepper.rollout(lambda s, e, t: np.where(s[:, 0] < 17, 1, 0), seeds=[0, 1, 2])
>>> out["lengths"].tolist(), out["returns"].tolist()     # hit below 17, then stick
([4, 1, 4], [-1.0, 1.0, 1.0])
>>> out["states"][out["episode"] == 0, 0].tolist()        # episode 0's totals
[11, 12, 13, 16]
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from factored_reco.envs._make import make_env
from factored_reco.envs.observations import ObservationMap, observation_map
from factored_reco.envs.tabular import DEFAULT_MAX_STEPS, TabularDynamics
from factored_reco.exceptions import ConfigError, DatasetError, ModelFileError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["EnvStepper", "DEFAULT_POOL"]

#: Environments stepped side by side by :meth:`EnvStepper.rollout`.
DEFAULT_POOL = 64


class EnvStepper:
    """The gymnasium environment of a tabular model, checked and ready to step.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model with ``[model] env``.
    max_steps : int, optional
        Episode cap; default: the environment's registered
        ``max_episode_steps``, 200 where it registers none.
    allow_env_module : str or iterable of str, optional
        Modules allowed to be imported to register the environment
        (:func:`~factored_reco.envs.make_env`).

    Attributes
    ----------
    model : FactoredModel
    observations : ObservationMap
    limit : int
        The episode cap every environment of :meth:`make` has (its ``TimeLimit``).
    registered_limit : int or None
        The environment's own ``max_episode_steps``.
    has_table : bool
        Whether the environment exposes a transition table ``P``.

    Raises
    ------
    ModelFileError
        The environment cannot be made, its action space is not
        ``Discrete(n_actions)``, or its observations do not map onto the
        model's variables.
    """

    def __init__(
        self,
        model: FactoredModel | str,
        *,
        max_steps: int | None = None,
        allow_env_module: str | Iterable[str] | None = None,
    ):
        self.model = model = load_model(model)
        model.require_discrete("stepping the environment")
        self.allow_env_module = allow_env_module
        probe = make_env(model, allow_env_module=allow_env_module)
        spec = getattr(probe, "spec", None)
        self.registered_limit = getattr(spec, "max_episode_steps", None) or None
        self.limit = int(max_steps) if max_steps else self.registered_limit or DEFAULT_MAX_STEPS
        where = f"{model.source}: [model] env {model.env!r}"
        space = probe.action_space
        import gymnasium as gym

        if not isinstance(space, gym.spaces.Discrete) or int(space.n) != model.n_actions:
            raise ModelFileError(
                f"{where} has the action space {space}; the model declares {model.n_actions} "
                f"actions ({', '.join(model.actions)}): expected Discrete({model.n_actions})"
            )
        self.action_start = int(space.start)
        self.observations: ObservationMap = observation_map(
            model, probe.observation_space, where=where
        )
        self.has_table = hasattr(probe.unwrapped, "P")
        self._probe = probe

    def make(self):
        """A new environment, capped at :attr:`limit` steps (gymnasium's ``TimeLimit``)."""
        return make_env(
            self.model, allow_env_module=self.allow_env_module, max_episode_steps=self.limit
        )

    def _pool(self, n: int) -> list:
        """``n`` environments, made once per thread and reused (every episode resets with its own seed)."""
        local = self.__dict__.setdefault("_local", threading.local())
        pool = getattr(local, "envs", None)
        if pool is None:
            pool = local.envs = []
            self.__dict__.setdefault("_all", []).append(pool)
        while len(pool) < n:
            pool.append(self.make())
        return pool[:n]

    def close(self) -> None:
        """Close the environments made so far (in every thread)."""
        for pool in self.__dict__.pop("_all", []):
            for env in pool:
                env.close()
        self.__dict__.pop("_local", None)
        self._probe.close()

    def dynamics(self) -> TabularDynamics | None:
        """The environment's ``P`` table as :class:`TabularDynamics` (``None`` without one).

        Raises
        ------
        ModelFileError
            A table whose state or action count differs from the model's.
        """
        if not self.has_table:
            return None
        from factored_reco.envs._make import dynamics_for

        return dynamics_for(self.model, allow_env_module=self.allow_env_module)

    def check(self, seed: int = 0, samples: int = 64) -> np.ndarray:
        """``check_env``-style: sampled observations and one reset decode into the model's domain.

        Returns the value indices of the reset state (seed ``seed``).

        Raises
        ------
        DatasetError
            An observation outside the model's domain.
        """
        self.observations.check(samples, seed)
        env = self.make()  # its own environment: a check may run beside rollouts (threads)
        try:
            obs, _ = self._reset(env, seed, "the check")
            return self.observations.decode(obs)
        finally:
            env.close()

    def _reset(self, env, seed: int, what: str):
        try:
            return env.reset(seed=int(seed))
        except Exception as exc:  # the environment's own code: any error it raises
            raise ModelFileError(
                f"{self.model.source}: [model] env {self.model.env!r} raised "
                f"{type(exc).__name__}: {exc} on reset (seed {int(seed)}, {what})"
            ) from exc

    def _step(self, env, action: int, episode: int, t: int):
        try:
            return env.step(action + self.action_start)
        except Exception as exc:  # the environment's own code: any error it raises
            raise ModelFileError(
                f"{self.model.source}: [model] env {self.model.env!r} raised "
                f"{type(exc).__name__}: {exc} on step {t} of episode {episode} (action "
                f"{self.model.actions[action]})"
            ) from exc

    def rollout(
        self,
        act: Callable,
        seeds: Sequence[int],
        *,
        pool: int = DEFAULT_POOL,
        transitions: bool = True,
        judge: Callable | None = None,
    ) -> dict[str, np.ndarray]:
        """Run one episode per seed; ``act`` decides for every live episode at once.

        Parameters
        ----------
        act : callable
            ``act(states, episodes, steps) -> actions`` or ``-> (actions,
            flags)``: for the ``(m, k)`` value indices of the live episodes,
            their indices into ``seeds`` and their step numbers, one action
            index each (checked to lie in range), optionally with an integer
            flag per step (a request, an explored step) that is logged and
            counted per episode.
        seeds : sequence of int
            The ``env.reset`` seed of each episode.
        pool : int
            Environments stepped side by side.
        transitions : bool
            Also return the transitions (else the per-episode outcomes only).
        judge : callable, optional
            ``judge(rewards, terminated) -> bool array``: which steps are
            failures (the caller's definition), counted per episode as
            ``failure_counts`` (zeros without it).

        Returns
        -------
        dict of arrays
            Per episode: ``returns``, ``lengths``, ``ended`` (terminated,
            not cut), ``end_rewards`` (the reward of the step that ended it,
            ``nan`` when cut), ``flag_counts``, ``failure_counts``. With ``transitions``, every
            step episode-major: ``states``, ``actions``, ``next_states``,
            ``rewards``, ``terminated``, ``episode``, ``step``, ``flags``.
        """
        seeds = [int(s) for s in seeds]
        n, k, A = len(seeds), self.model.n_variables, self.model.n_actions
        envs = self._pool(min(max(int(pool), 1), n))
        decode = self.observations.decode
        slot_ep = np.full(len(envs), -1, dtype=np.int64)
        slot_t = np.zeros(len(envs), dtype=np.int64)
        slot_s = np.zeros((len(envs), k), dtype=np.int64)
        returns, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
        ended, end_rewards = np.zeros(n, dtype=bool), np.full(n, np.nan)
        counts = np.zeros(n, dtype=np.int64)
        failures = np.zeros(n, dtype=np.int64)
        log: dict[str, list] = {
            key: []
            for key in ("states", "actions", "next_states", "rewards", "terminated", "episode")
        }
        log["step"], log["flags"] = [], []
        pending = iter(range(n))

        def start(slot: int) -> None:
            e = next(pending, None)
            slot_ep[slot] = -1 if e is None else e
            if e is None:
                return
            obs, _ = self._reset(envs[slot], seeds[e], f"episode {e}")
            slot_s[slot] = self._decode(decode, obs, e, None)
            slot_t[slot] = 0

        for slot in range(len(envs)):
            start(slot)
        while True:
            live = np.flatnonzero(slot_ep >= 0)
            if len(live) == 0:
                break
            eps, ts, states = slot_ep[live], slot_t[live].copy(), slot_s[live].copy()
            res = act(states, eps, ts)
            flags = np.zeros(len(live), dtype=np.int64)
            if isinstance(res, tuple):
                res, flags = res[0], np.asarray(res[1], dtype=np.int64)
            actions = np.asarray(res, dtype=np.int64)
            if actions.shape != (len(live),) or np.any((actions < 0) | (actions >= A)):
                raise ConfigError(
                    f"the policy returned actions {actions.tolist()[:5]} for {len(live)} states; "
                    f"expected one action 0..{A - 1} per state (a REQUEST needs a supervisor)"
                )
            counts[eps] += flags
            nexts = np.zeros_like(states)
            rewards = np.zeros(len(live))
            terms = np.zeros(len(live), dtype=bool)
            for j, slot in enumerate(live.tolist()):
                e, t = int(eps[j]), int(ts[j])
                obs, r, term, trunc, _ = self._step(envs[slot], int(actions[j]), e, t)
                nexts[j] = self._decode(decode, obs, e, t)
                rewards[j], terms[j] = float(r), bool(term)
                returns[e] += float(r)
                lengths[e] = t + 1
                slot_t[slot] = t + 1
                if term:
                    ended[e], end_rewards[e] = True, float(r)
                if term or trunc or t + 1 >= self.limit:
                    start(slot)
                else:
                    slot_s[slot] = nexts[j]
            if judge is not None:
                np.add.at(failures, eps, np.asarray(judge(rewards, terms), dtype=np.int64))
            if transitions:
                for key, v in zip(log, (states, actions, nexts, rewards, terms, eps, ts, flags)):
                    log[key].append(v)
        out = {
            "returns": returns,
            "lengths": lengths,
            "ended": ended,
            "end_rewards": end_rewards,
            "flag_counts": counts,
            "failure_counts": failures,
        }
        if transitions:
            empty = {"states": np.zeros((0, k), dtype=np.int64)}
            empty["next_states"] = empty["states"]
            cat = {
                key: np.concatenate(v) if v else empty.get(key, np.zeros(0, dtype=np.int64))
                for key, v in log.items()
            }
            order = np.lexsort((cat["step"], cat["episode"]))
            for key, v in cat.items():
                out[key] = v[order]
            out["rewards"] = out["rewards"].astype(np.float64)
            out["terminated"] = out["terminated"].astype(bool)
        return out

    def _decode(self, decode, obs, episode: int, t: int | None) -> np.ndarray:
        try:
            return decode(obs)
        except DatasetError as exc:
            where, msg = self.observations.where, str(exc)
            rest = msg[len(where) :] if msg.startswith(where) else msg
            when = "after reset" if t is None else f"after step {t}"
            raise DatasetError(f"{where}episode {episode}, {when}: {rest}") from None
