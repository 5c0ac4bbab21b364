"""The two ways ``collect`` steps a tabular model's episodes: the ``P`` table's numpy copy, or ``env.step``.

:func:`episode_source` picks them (the table where the environment has
one), :func:`table_policy` gives the expert's action per state id for the
vectorized table rollouts, :func:`collect_by_steps` runs the expert through
an :class:`~factored_reco.envs.stepping.EnvStepper`, and
:func:`require_table_or_expert` says what a task without a table cannot do.
"""

from __future__ import annotations

import numpy as np

from factored_reco.data.user_expert import checked_expert
from factored_reco.envs.stepping import EnvStepper
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.space import FactoredSpace

__all__ = ["episode_source", "table_policy", "collect_by_steps", "require_table_or_expert"]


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
