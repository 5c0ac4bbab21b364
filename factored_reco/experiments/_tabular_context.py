"""What the tabular experiment knows of its task, once per process: model, environment, expert.

:func:`context` resolves a configuration's model, the environment's
transition table ``P`` (``None`` where it has none) and the expert: the
user's (``expert = "package.module:function"``, behind
:class:`~factored_reco.data.user_expert.CheckedExpert`) or, where ``P``
exists and none is given, the optimal policy of ``P``. Where ``P`` exists the
expert is asked once for every state an episode can be in (its ``actions_``:
what it demonstrates and what it answers to a request, looked up by the
vectorized rollouts); elsewhere it is asked as episodes run, and the episodes
step the environment itself (:func:`stepper`).

:func:`check_task` is what the experiment checks before any work: the
environment's spaces against the model, the start rule against ``P``, and
the expert asked once on a reset state.
"""

from __future__ import annotations

import functools

import numpy as np

from factored_reco.data.collection import require_table_or_expert
from factored_reco.data.user_expert import CheckedExpert
from factored_reco.envs.stepping import EnvStepper
from factored_reco.experiments._inputs import named_file_sha256
from factored_reco.model.factored_model import load_model
from factored_reco.model.space import FactoredSpace

__all__ = ["context", "stepper", "check_task", "episode_states"]


def stepper(model_name: str, allow_env_module: tuple[str, ...] = (), max_steps: int = 0):
    """The model's environment, checked (:class:`~factored_reco.envs.stepping.EnvStepper`; cached by content)."""
    return _stepper_of(
        model_name, tuple(allow_env_module), int(max_steps), named_file_sha256(model_name)
    )


@functools.lru_cache(maxsize=8)
def _stepper_of(model_name: str, allow_env_module: tuple, max_steps: int, _content: str | None):
    return EnvStepper(
        model_name, max_steps=max_steps or None, allow_env_module=allow_env_module or None
    )


def episode_states(dyn) -> np.ndarray:
    """Where an episode can be asked for an action (bool, ``(S,)``): reset states and what follows.

    :meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`, the
    reset support, and the absorbing states (an episode may step into one
    without ending).
    """
    return dyn.start_states() | (dyn.initial > 0) | dyn.absorbing_states()


def context(model_name: str, allow_env_module: tuple[str, ...] = (), expert: str = ""):
    """``(model, dynamics or None, expert, state ids, states)`` of a configuration (cached).

    Cached by the model file's content as well as its name.

    ``expert`` has ``act_batch`` on factored states and, where ``P`` exists,
    ``actions_``: its action in every state (0 where no episode can be).

    Raises
    ------
    ConfigError
        No ``P`` and no expert.
    ExpertError
        The expert cannot be loaded, raised, or answered badly.
    ModelFileError
        The environment's spaces or table do not match the model.
    """
    return _context_of(model_name, tuple(allow_env_module), expert, named_file_sha256(model_name))


@functools.lru_cache(maxsize=8)
def _context_of(model_name: str, allow_env_module: tuple, expert: str, _content: str | None):
    from factored_reco.experts import OptimalExpert

    model = load_model(model_name)
    dyn = stepper(model_name, allow_env_module).dynamics()
    space = FactoredSpace(model.sizes)
    ids = np.arange(space.n, dtype=np.int64)
    states = space.decode(ids, check_input=False)
    if not expert:
        if dyn is None:
            require_table_or_expert(model, False, "reset")
        return model, dyn, OptimalExpert(dyn).bind(model), ids, states
    checked = CheckedExpert(expert, model)
    if dyn is not None:
        where = episode_states(dyn)
        actions = np.zeros(space.n, dtype=np.int64)
        actions[where] = checked.act_batch(states[where])
        checked.actions_ = actions
    return model, dyn, checked, ids, states


def check_task(cfg) -> None:
    """The task of a tabular configuration, checked before any work.

    The start rule against the table (``uniform`` needs ``P``), the
    environment's spaces (sampled observations and a reset decode into the
    model's domain), and the expert (a reset state's answer, or every
    state's where ``P`` exists).
    """
    key = (cfg.model, tuple(cfg.allow_env_module), cfg.expert, cfg.start, cfg.max_steps, cfg.seed)
    if key in _CHECKED:  # once per process: every cell validates its configuration
        return
    model, dyn, expert = context(cfg.model, tuple(cfg.allow_env_module), cfg.expert)[:3]
    if dyn is None:
        require_table_or_expert(model, True, cfg.start)
        env = stepper(cfg.model, tuple(cfg.allow_env_module), cfg.max_steps)
        state = env.check(seed=cfg.seed)
        expert.act_batch(state[None, :])
    _CHECKED.add(key)


#: The tasks :func:`check_task` has passed in this process.
_CHECKED: set = set()
