"""The Expert baseline: the optimal policy of a tabular environment, and data collection.

:class:`OptimalExpert` solves the true MDP (gymnasium's ``P`` table, as
:class:`~factored_reco.envs.tabular.TabularDynamics`) by the project's sparse
value iteration and acts greedily (ties to the lowest action index).
:func:`collect` rolls the expert out from random start states, many episodes
at once, into a :class:`~factored_reco.dataset.Dataset`: from the
environment's reset distribution (``start="reset"``) or uniformly from the
states an episode can be in (``start="uniform"``, see
:meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`), each episode
capped at the environment's registered ``max_episode_steps`` (200 where it
registers none) unless ``max_steps`` says otherwise. Only a real end of the
task is flagged ``terminated``; an episode cut by the cap ends with
``terminated == False``. When every trajectory is the same (a deterministic
environment with one reset state), :func:`collect` warns
(:class:`CollectWarning`): such data covers one path, and uniform starts are
what varies it.

Examples
--------
>>> from factored_reco.envs.taxi import taxi_dynamics
>>> expert = OptimalExpert(taxi_dynamics())
>>> round(float(expert.values_[taxi_dynamics().initial > 0].mean()), 2)   # discounted, gamma 0.99
6.33
>>> data = collect("taxi", n_trajectories=5, seed=0)
>>> data.n_episodes, bool(data.terminated[-1])
(5, True)
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from factored_reco._utils import as_rng
from factored_reco._validation import as_states
from factored_reco.base import BasePolicy
from factored_reco.dataset import Dataset
from factored_reco.envs.tabular import START_RULES, TabularDynamics
from factored_reco.exceptions import ConfigError, ModelFileError
from factored_reco.model import FactoredModel, load_model
from factored_reco.solvers import greedy_actions, value_iteration
from factored_reco.space import FactoredSpace

__all__ = [
    "OptimalExpert",
    "CollectWarning",
    "collect",
    "dynamics_for",
    "make_env",
    "rollout",
    "identical_trajectories",
]


class CollectWarning(UserWarning):
    """A collected data set is degenerate (every trajectory the same)."""


class OptimalExpert(BasePolicy):
    """Greedy policy of the optimal values of a tabular MDP.

    An estimator (:class:`~factored_reco.base.BaseEstimator`): ``fit(dynamics)``
    solves the MDP and returns self; ``OptimalExpert(dynamics)`` is the
    documented shortcut that calls it. ``model`` (or :meth:`bind`) lets
    ``act_batch`` take the model's factored states; without it the expert
    acts on state ids (:meth:`act_ids`).

    Parameters
    ----------
    dynamics : TabularDynamics, optional
        The true environment; given here, the expert is fitted on construction.
    gamma : float
        Discount used to plan (0.99 makes the shortest successful route optimal
        in taxi).
    tol : float
        Value-iteration tolerance.
    model : FactoredModel or str, optional
        The model whose factored states ``act_batch`` takes (as :meth:`bind`).

    Attributes
    ----------
    values_ : ndarray (S,)
        Optimal values.
    actions_ : ndarray (S,)
        Greedy action of every state id.
    """

    def __init__(
        self,
        dynamics: TabularDynamics | None = None,
        gamma: float = 0.99,
        tol: float = 1e-10,
        model: FactoredModel | str | None = None,
    ):
        self.dynamics = dynamics
        self.gamma = gamma
        self.tol = tol
        self.model = model
        self._space = None
        if model is not None:
            self.bind(model)
        if (
            dynamics is not None
        ):  # the documented shortcut: OptimalExpert(dynamics) == .fit(dynamics)
            self.fit(dynamics)

    def fit(self, dynamics: TabularDynamics | None = None) -> OptimalExpert:
        """Solve the MDP of ``dynamics`` (default: the constructor's) by value iteration; returns self."""
        if dynamics is None:
            dynamics = self.dynamics
        if dynamics is None:
            raise ConfigError(
                "OptimalExpert.fit needs the environment's dynamics (a TabularDynamics)"
            )
        self.dynamics = dynamics
        P = dynamics.transition_matrices(absorbing_terminal=True)
        R = dynamics.expected_rewards().T  # (A, S)
        res = value_iteration(P, R, self.gamma, tol=self.tol)
        self.values_ = res.values
        self.actions_, _ = greedy_actions(P, res.values, self.gamma, R, tie_tol=1e-9)
        self.n_actions_ = dynamics.n_actions
        return self

    def act_ids(self, ids) -> np.ndarray:
        """Actions for state ids."""
        self._check_fitted("actions_")
        return self.actions_[np.asarray(ids, dtype=np.int64)]

    def bind(self, model: FactoredModel | str) -> OptimalExpert:
        """Let ``act_batch`` take the model's factored states (the ``model`` parameter); returns self."""
        self._model = load_model(model)
        self.model = self._model
        self._space = FactoredSpace(self._model.sizes)
        return self

    def _state_model(self):
        return getattr(self, "_model", None)

    def act_batch(self, states) -> np.ndarray:
        if self._space is None:
            raise ConfigError(
                "call bind(model) before act_batch on factored states, or use act_ids on state ids"
            )
        return self.act_ids(self._space.encode(as_states(self._model, states)))


def make_env(
    model: FactoredModel | str,
    render_mode: str | None = None,
    *,
    allow_env_module: str | Sequence[str] | None = None,
):
    """The gymnasium environment a model names (``[model] env`` and ``env_kwargs``).

    The environments of :mod:`factored_reco.envs` (``factored_reco/HazardGrid-v0``)
    are registered first, so a model file can name them; the id is resolved
    by :func:`factored_reco.envs.make_env`, which never imports a module the
    model file names unless ``allow_env_module`` allows it. ``render_mode`` is
    passed to ``gymnasium.make`` only when the environment lists it in its
    ``metadata["render_modes"]`` (ask for ``"ansi"`` and get text where the
    environment has it, no rendering elsewhere).

    Parameters
    ----------
    model : FactoredModel or str
    render_mode : str, optional
    allow_env_module : str or sequence of str, optional
        Modules you allow to be imported to register the environment (the
        ``--allow-env-module`` opt-in).

    Raises
    ------
    ModelFileError
        No ``[model] env``; an id with a module prefix (``module:Env``, which
        would make gymnasium import code a model file names) that is not
        factored_reco's own and not allowed; an id that is not registered; an
        environment that cannot be made.

    Examples
    --------
    >>> env = make_env("taxi", render_mode="ansi")
    >>> env.render_mode, make_env("hazard_grid", render_mode="ansi").render_mode
    ('ansi', None)
    """
    from factored_reco.envs import make_env as make

    model = load_model(model)
    env = make(model, allow_env_module=allow_env_module)
    if render_mode is not None and render_mode in env.metadata.get("render_modes", []):
        env.close()
        env = make(model, allow_env_module=allow_env_module, render_mode=render_mode)
    return env


def dynamics_for(
    model: FactoredModel | str, *, allow_env_module: str | Sequence[str] | None = None
) -> TabularDynamics:
    """The true tabular dynamics of the gymnasium environment a model names (``[model] env``).

    The environment is made by :func:`make_env`. The registered
    ``max_episode_steps`` is kept (:attr:`TabularDynamics.max_episode_steps`).

    Parameters
    ----------
    model : FactoredModel or str
    allow_env_module : str or sequence of str, optional
        See :func:`make_env`.

    Raises
    ------
    ModelFileError
        As :func:`make_env`; and an environment that has no ``P`` table, or
        whose state or action count differs from the model's.
    """
    model = load_model(model)
    model.require_discrete("collecting expert data")
    env = make_env(model, allow_env_module=allow_env_module)
    if not hasattr(env.unwrapped, "P"):
        raise ModelFileError(
            f"{model.source}: [model] env {model.env!r} has no P table (a tabular toy-text environment is needed)"
        )
    dyn = TabularDynamics.from_gymnasium(env)
    if dyn.n_states != model.n_states or dyn.n_actions != model.n_actions:
        raise ModelFileError(
            f"{model.source}: env {model.env!r} has {dyn.n_states} states and {dyn.n_actions} actions; "
            f"the model declares {model.n_states} and {model.n_actions}"
        )
    return dyn


def rollout(
    dynamics: TabularDynamics,
    act_ids,
    starts,
    rng: np.random.Generator,
    max_steps: int = 200,
    epsilon: float = 0.0,
):
    """Roll out a policy over state ids from many start states at once.

    Parameters
    ----------
    act_ids : callable
        Maps an array of state ids to actions.
    starts : int array (n,)
    max_steps : int
        Episode cap (Taxi-v4's time limit is 200).
    epsilon : float
        Epsilon-greedy exploration: on each step, with probability ``epsilon``
        a uniformly drawn action replaces the policy's (it may draw the same
        one). With ``epsilon == 0`` the random stream is that of the plain policy.

    Returns
    -------
    dict of arrays
        ``states, actions, next_states, rewards, terminated, episode`` for every
        step taken, in episode-major order; with ``epsilon > 0`` also
        ``explored`` (the step's action came from the uniform draw).
    """
    starts = np.asarray(starts, dtype=np.int64)
    n = len(starts)
    cur = starts.copy()
    alive = np.ones(n, dtype=bool)
    log = {k: [] for k in ("s", "a", "s2", "r", "t", "e", "step", "x")}
    for t in range(max_steps):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            break
        s = cur[idx]
        a = np.array(act_ids(s), dtype=np.int64)
        x = np.zeros(len(idx), dtype=bool)
        if epsilon > 0:
            x = rng.random(len(idx)) < epsilon
            a[x] = rng.integers(0, dynamics.n_actions, int(np.count_nonzero(x)))
        s2, r, term = dynamics.step(s, a, rng)
        for k, v in zip(log, (s, a, s2, r, term, idx, np.full(len(idx), t), x)):
            log[k].append(v)
        cur[idx] = s2
        alive[idx[term]] = False
    cat = {k: np.concatenate(v) if v else np.zeros(0, dtype=np.int64) for k, v in log.items()}
    order = np.lexsort((cat["step"], cat["e"]))
    out = {
        "states": cat["s"][order],
        "actions": cat["a"][order],
        "next_states": cat["s2"][order],
        "rewards": cat["r"][order].astype(np.float64),
        "terminated": cat["t"][order].astype(bool),
        "episode": cat["e"][order],
    }
    if epsilon > 0:
        out["explored"] = cat["x"][order].astype(bool)
    return out


def collect(
    model: FactoredModel | str,
    n_trajectories: int,
    seed: int | np.random.Generator | None = 0,
    *,
    start: str = "reset",
    expert: OptimalExpert | None = None,
    max_steps: int | None = None,
    dynamics: TabularDynamics | None = None,
    warn: bool = True,
    allow_env_module: str | Sequence[str] | None = None,
    epsilon: float = 0.0,
) -> Dataset:
    """Collect expert trajectories from random start states.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model whose ``[model] env`` names a toy-text environment.
    n_trajectories : int
        Number of episodes.
    seed : int, Generator or None
    start : {"reset", "uniform"}
        Start states from the environment's reset distribution (Taxi: 300
        states), or uniformly from the states an episode can be in
        (:meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`: no
        episode end, nothing unreachable from the reset; Taxi: 400 states).
    expert : OptimalExpert, optional
        Default: the optimal expert of the environment.
    max_steps : int, optional
        Episode cap; default: the environment's registered
        ``max_episode_steps`` (Taxi-v4: 200, FrozenLake-v1: 100), 200 where it
        registers none.
    dynamics : TabularDynamics, optional
        Default: read from the environment.
    warn : bool
        Warn (:class:`CollectWarning`) when every trajectory is the same.
    allow_env_module : str or sequence of str, optional
        Modules you allow to be imported to register the environment (see
        :func:`dynamics_for`).
    epsilon : float
        Epsilon-greedy exploration, in [0, 1]: each step takes the expert's
        action with probability ``1 - epsilon`` and a uniformly drawn one
        otherwise; the data set's ``explored`` column marks the drawn steps
        (they inform :func:`~factored_reco.learn.learn_dbn` and the consistency
        tests, never ``S_D``: :meth:`Dataset.expert_steps`).

    Returns
    -------
    Dataset
        ``terminated`` is true only where the task itself ended; an episode
        cut by ``max_steps`` ends on a transition with ``terminated == False``.

    Warns
    -----
    CollectWarning
        Two or more trajectories, all identical.

    Examples
    --------
    FrozenLake without slipping: one reset state and a deterministic expert.

    >>> import warnings
    >>> from factored_reco import FactoredModel
    >>> lake = FactoredModel.from_dict({
    ...     "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}},
    ...     "variables": {"row": {"size": 4}, "col": {"size": 4}},
    ...     "actions": {"names": ["left", "down", "right", "up"]},
    ...     "dbn": {"default": {"row": ["row"], "col": ["col"]}},
    ... })
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     data = collect(lake, 3, seed=0)
    >>> print(caught[0].message)
    all 3 trajectories are identical, so the data covers one path (as when a deterministic environment's reset has one start state); start="uniform" (--start uniform) starts them in varied states
    >>> data.n_visited, collect(lake, 10, seed=0, start="uniform").n_visited
    (6, 11)

    Epsilon-greedy exploration marks the steps that drew a random action:

    >>> e = collect("taxi", 20, seed=0, epsilon=0.3)
    >>> round(e.n_explored / len(e), 1), len(e.expert_steps()) == len(e) - e.n_explored
    (0.3, True)
    """
    model = load_model(model)
    if start not in START_RULES:
        raise ConfigError(f"start must be 'reset' or 'uniform'; got {start!r}")
    if n_trajectories < 0:
        raise ConfigError(f"n_trajectories must be >= 0; got {n_trajectories}")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1; got {max_steps}")
    if isinstance(epsilon, bool) or not (
        isinstance(epsilon, (int, float)) and 0.0 <= float(epsilon) <= 1.0
    ):
        raise ConfigError(f"epsilon must be a number in [0, 1]; got {epsilon!r}")
    dyn = (
        dynamics if dynamics is not None else dynamics_for(model, allow_env_module=allow_env_module)
    )
    expert = expert if expert is not None else OptimalExpert(dyn)
    rng = as_rng(seed)
    starts = dyn.sample_starts(n_trajectories, rng, start)
    out = rollout(dyn, expert.act_ids, starts, rng, dyn.episode_limit(max_steps), float(epsilon))
    if warn and identical_trajectories(out["states"], out["actions"], out["episode"]):
        warnings.warn(
            f"all {n_trajectories} trajectories are identical, so the data covers one path "
            "(as when a deterministic environment's reset has one start state); "
            'start="uniform" (--start uniform) starts them in varied states',
            CollectWarning,
            stacklevel=2,
        )
    space = FactoredSpace(model.sizes)
    return Dataset(
        model,
        space.decode(out["states"]),
        out["actions"],
        space.decode(out["next_states"]),
        out["rewards"],
        out["terminated"],
        out["episode"],
        explored=out.get("explored"),
        source=f"<collect {model.name} n={n_trajectories}"
        + (f" epsilon={float(epsilon):g}" if epsilon else "")
        + ">",
    )


def identical_trajectories(states, actions, episode) -> bool:
    """Whether there are two or more episodes and all are the same sequence of (state, action).

    ``states`` are state ids or ``(T, k)`` rows, in episode-major order.

    Examples
    --------
    >>> identical_trajectories([0, 1, 0, 1], [2, 2, 2, 2], [0, 0, 1, 1])
    True
    >>> identical_trajectories([0, 1, 0, 2], [2, 2, 2, 2], [0, 0, 1, 1])
    False
    """
    states = np.asarray(states)
    states = states.reshape(len(states), -1)
    actions = np.asarray(actions).reshape(-1, 1)
    _, first, lengths = np.unique(np.asarray(episode), return_index=True, return_counts=True)
    if len(lengths) < 2 or np.any(lengths != lengths[0]):
        return False
    rows = np.hstack([states, actions])
    # episode-major order: episode i occupies rows first[i] .. first[i] + L - 1
    idx = np.sort(first)[:, None] + np.arange(lengths[0])
    seq = rows[idx]
    return bool(np.all(seq == seq[:1]))
