"""Collecting expert data: one vectorized rollout loop, and the collectors built on it.

:func:`rollout_batch` is the one loop: it steps many episodes at once with
any batch step function (the tables of a
:class:`~factored_reco.envs.tabular.TabularDynamics`, :meth:`GridTaxi.step
<factored_reco.envs.grid_taxi.GridTaxi.step>`,
:func:`~factored_reco.envs.navigation.navigation_step`), drops episodes as
they end, caps them at ``max_steps`` and returns the transitions in
episode-major order. The collectors on top of it:

- :func:`collect`: expert trajectories of a tabular model's gymnasium
  environment (its ``P`` table), the Expert of :class:`OptimalExpert
  <factored_reco.experts.OptimalExpert>` by default, from the environment's
  reset distribution (``start="reset"``) or uniformly from the states an
  episode can be in (``start="uniform"``, see
  :meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`), each
  episode capped at the environment's registered ``max_episode_steps`` (200
  where it registers none) unless ``max_steps`` says otherwise, optionally
  epsilon-greedy. Only a real end of the task is flagged ``terminated``; an
  episode cut by the cap ends with ``terminated == False``. When every
  trajectory is the same (a deterministic environment with one reset state),
  it warns (:class:`CollectWarning`): such data covers one path, and uniform
  starts are what varies it;
- :func:`collect_grid_taxi`: the grid taxi at any size, without tables;
- :func:`rollout_navigation` and :func:`collect_navigation`: the continuous
  navigation task (and the continuous taxi), with per-episode outcomes.

Models whose environment steps one episode at a time through gymnasium
(``collect`` on continuous models) are collected by
:func:`factored_reco.continuous.collect.collect_continuous`; the test
rollouts of the experiments, which need counter-based randomness and
supervisor requests, by :func:`factored_reco.experiments.rollouts.rollout_tables`.

Examples
--------
>>> data = collect("taxi", n_trajectories=5, seed=0)
>>> data.n_episodes, bool(data.terminated[-1])
(5, True)
>>> from factored_reco.envs.grid_taxi import GridTaxi
>>> taxi = GridTaxi.random(width=8, height=6, n_locations=5, n_destinations=3, seed=1)
>>> bool(collect_grid_taxi(taxi, n_trajectories=20, seed=0).terminated.sum() == 20)
True
>>> from factored_reco.experts import NavigationExpert
>>> nav = collect_navigation(NavigationExpert(), n_trajectories=4, seed=0)
>>> nav.n_episodes, float(nav.rewards[nav.terminated].min())
(4, 100.0)
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from factored_reco._validation import as_rng
from factored_reco.data._arguments import TransitionBudget, check_collect_arguments
from factored_reco.data._stepping import (
    TrajectoryCache,
    collect_by_steps,
    episode_source,
    require_table_or_expert,
    table_actions,
    table_policy,
)
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import label_failures
from factored_reco.data.user_expert import checked_expert
from factored_reco.envs.grid_taxi import ACTIONS as TAXI_ACTIONS
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.navigation import (
    ACTIONS,
    OUTCOME_GOAL,
    OUTCOME_RUNNING,
    OUTCOME_TIMEOUT,
    NavigationParams,
    navigation_step,
    sample_starts,
)
from factored_reco.envs.stepping import EnvStepper
from factored_reco.envs.tabular import START_RULES, TabularDynamics
from factored_reco.exceptions import ConfigError
from factored_reco.experts import ShortestPathExpert
from factored_reco.model.factored_model import FactoredModel, load_model
from factored_reco.model.space import FactoredSpace

__all__ = [
    "check_collect_arguments",
    "CollectWarning",
    "rollout_batch",
    "rollout",
    "collect",
    "require_table_or_expert",
    "identical_trajectories",
    "collect_grid_taxi",
    "EpisodeBatch",
    "rollout_navigation",
    "collect_navigation",
]


class CollectWarning(UserWarning):
    """A collected data set is degenerate (every trajectory the same)."""


def rollout_batch(
    step: Callable,
    act: Callable,
    starts,
    max_steps: int,
    *,
    rng: np.random.Generator | None = None,
    epsilon: float = 0.0,
    n_actions: int | None = None,
    who: str = "rollout",
) -> dict[str, np.ndarray]:
    """Roll out one episode from every start state, all at once (the toolkit's one collect loop).

    Every step asks the policy for the actions of all live episodes, steps
    them together and drops the ones that ended; episodes still running
    after ``max_steps`` steps are cut there.

    Parameters
    ----------
    step : callable
        ``step(states, actions, t) -> (next_states, rewards, terminated)``
        for the live episodes at step ``t`` (0-based), optionally with a
        fourth per-episode array that is logged as ``info`` (such as an
        outcome code). A stochastic step draws from its own generator.
    act : callable
        ``act(states) -> actions``, or ``-> (actions, sources)``: the
        sources (who chose each action) are logged as ``sources``.
    starts : array (n,) or (n, k)
        Start states (state ids or rows of variable values); their dtype is
        that of the logged states.
    max_steps : int
        Episode cap.
    rng : numpy.random.Generator, optional
        Draws the exploration (needed with ``epsilon > 0``).
    epsilon : float
        Epsilon-greedy exploration: on each step, with probability ``epsilon``
        a uniformly drawn action replaces the policy's (it may draw the same
        one); needs ``n_actions``. With ``epsilon == 0`` nothing is drawn.
    n_actions : int, optional
        The actions are checked to lie in ``0 .. n_actions - 1``.
    who : str
        Names the caller in the error for an action out of range.

    Returns
    -------
    dict of arrays
        ``states, actions, next_states, rewards, terminated, episode, step``
        for every step taken, episode-major (episode by episode, each in step
        order); ``explored`` with ``epsilon > 0`` (the step's action came
        from the uniform draw), ``sources`` and ``info`` when ``act`` and
        ``step`` give them.

    Raises
    ------
    ConfigError
        An action outside ``0 .. n_actions - 1`` (such as ``REQUEST``, which
        needs a :class:`~factored_reco.agents.supervisors.Supervisor` to answer it).

    Examples
    --------
    A walk on a line of 5 cells that ends at cell 4, from cells 0 and 3:

    >>> def step(s, a, t):
    ...     s2 = np.clip(s + 2 * a - 1, 0, 4)
    ...     return s2, np.where(s2 == 4, 1.0, 0.0), s2 == 4
    >>> out = rollout_batch(step, lambda s: np.ones(len(s), dtype=int), np.array([0, 3]), 10)
    >>> out["episode"].tolist(), out["states"].tolist(), out["terminated"].tolist()
    ([0, 0, 0, 0, 1], [0, 1, 2, 3, 3], [False, False, False, True, True])
    """
    if epsilon > 0 and (rng is None or n_actions is None):
        raise ConfigError("epsilon-greedy exploration needs rng and n_actions")
    starts = np.asarray(starts)
    cur = starts.copy()
    live = np.arange(len(starts))
    names = ("states", "actions", "next_states", "rewards", "terminated", "episode", "step")
    log: dict[str, list] = {k: [] for k in (*names, "explored", "sources", "info")}
    budget = TransitionBudget(who)
    for t in range(int(max_steps)):
        if len(live) == 0:
            break
        budget.add(len(live), t)
        s = cur[live]
        res = act(s)
        src = None
        if isinstance(res, tuple):
            res, src = res
        a = np.array(res, dtype=np.int64)
        if n_actions is not None and len(a) and (a.min() < 0 or a.max() >= n_actions):
            raise ConfigError(
                f"{who}: the policy returned action {int(a.min() if a.min() < 0 else a.max())}; "
                f"expected 0..{n_actions - 1} (a REQUEST needs a Supervisor)"
            )
        if epsilon > 0:
            x = rng.random(len(live)) < epsilon
            a[x] = rng.integers(0, n_actions, int(np.count_nonzero(x)))
            log["explored"].append(x)
        s2, r, term, *info = step(s, a, t)
        term = np.asarray(term, dtype=bool)
        for k, v in zip(names, (s, a, s2, r, term, live, np.full(len(live), t))):
            log[k].append(v)
        if src is not None:
            log["sources"].append(np.asarray(src, dtype=np.int64))
        if info:
            log["info"].append(np.asarray(info[0]))
        cur[live] = s2
        live = live[~term]
    empty = {
        "states": starts[:0],
        "next_states": starts[:0],
        "rewards": np.zeros(0, dtype=np.float64),
        "terminated": np.zeros(0, dtype=bool),
    }
    cat = {
        k: np.concatenate(v) if v else empty.get(k, np.zeros(0, dtype=np.int64))
        for k, v in log.items()
    }
    order = np.lexsort((cat["step"], cat["episode"]))
    out = {k: cat[k][order] for k in names}
    out["rewards"] = out["rewards"].astype(np.float64)
    out["terminated"] = out["terminated"].astype(bool)
    if epsilon > 0:
        out["explored"] = cat["explored"][order].astype(bool)
    for k in ("sources", "info"):
        if log[k]:
            out[k] = cat[k][order]
    return out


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
    dynamics_step = dynamics.step
    out = rollout_batch(
        lambda s, a, t: dynamics_step(s, a, rng),
        act_ids,
        np.asarray(starts, dtype=np.int64),
        max_steps,
        rng=rng,
        epsilon=epsilon,
        n_actions=dynamics.n_actions,
        who="rollout",
    )
    del out["step"]
    return out


def collect(
    model: FactoredModel | str,
    n_trajectories: int,
    seed: int | np.random.Generator | None = 0,
    *,
    start: str = "reset",
    expert=None,
    max_steps: int | None = None,
    dynamics: TabularDynamics | EnvStepper | None = None,
    warn: bool = True,
    allow_env_module: str | Sequence[str] | None = None,
    epsilon: float = 0.0,
) -> Dataset:
    """Collect expert trajectories from random start states.

    A table ``P`` steps every episode at once; elsewhere ``env.step`` does
    (:class:`~factored_reco.envs.stepping.EnvStepper`, observations checked first).

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model whose ``[model] env`` names a gymnasium environment.
    n_trajectories : int
        Number of episodes.
    seed : int, Generator or None
    start : {"reset", "uniform"}
        The environment's reset distribution (Taxi: 300 states), or uniform
        over the states an episode can be in (needs ``P``:
        :meth:`~factored_reco.envs.tabular.TabularDynamics.start_states`;
        Taxi: 400 states).
    expert : optional
        The demonstrator in any form :class:`~factored_reco.data.user_expert.CheckedExpert`
        takes (a function ``state -> action`` on the value indices, ...), every
        answer checked; default: the optimal policy of ``P``, which an
        environment without ``P`` cannot give.
    max_steps : int, optional
        Episode cap; default: the registered ``max_episode_steps`` (Taxi-v4:
        200, FrozenLake-v1: 100), 200 where there is none.
    dynamics : TabularDynamics or EnvStepper, optional
        The ``P`` table's dynamics or the environment to step; default: read
        from the environment.
    warn : bool
        Warn (:class:`CollectWarning`) when every trajectory is the same.
    allow_env_module : str or sequence of str, optional
        Modules you allow to be imported to register the environment (see
        :func:`dynamics_for`).
    epsilon : float
        Epsilon-greedy exploration, in [0, 1]: a uniformly drawn action with
        probability ``epsilon``; the ``explored`` column marks those steps
        (they inform :func:`~factored_reco.learn.learner.learn_dbn` and the
        consistency tests, never ``S_D``: :meth:`Dataset.expert_steps`).

    Returns
    -------
    Dataset
        ``terminated`` is true only where the task itself ended; an episode
        cut by ``max_steps`` ends on a transition with ``terminated == False``.
        Where the model declares ``[failure]``, the ``failed`` column marks
        the failure steps by its rule
        (:func:`~factored_reco.data.failures.label_failures`).

    Raises
    ------
    ConfigError
        No ``P`` and no expert, or ``start="uniform"``; a bad count, cap or
        epsilon; :class:`~factored_reco.exceptions.ExpertError`: the expert
        raised or answered badly.
    ModelFileError
        The environment cannot be made, or its spaces do not match the model.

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

    Your own expert, on a task without ``P``:

    >>> hands = collect("blackjack", 100, seed=0, expert=lambda s: "hit" if s[0] < 17 else "stick")
    >>> bool(np.all((hands.states[:, 0] < 17) == (hands.actions == 1)))
    True
    """
    model = load_model(model)
    if not isinstance(start, str) or start not in START_RULES:
        raise ConfigError(f"start must be 'reset' or 'uniform'; got {start!r}")
    n_trajectories, max_steps, epsilon = check_collect_arguments(n_trajectories, max_steps, epsilon)
    dyn, stepper = episode_source(model, dynamics, max_steps, allow_env_module)
    if dyn is None:
        require_table_or_expert(model, expert is not None, start)
    rng = as_rng(seed)
    if dyn is not None:
        out = _table_episodes(model, dyn, expert, n_trajectories, rng, start, max_steps, epsilon)
    else:
        stepper.check(seed=int(rng.integers(2**31 - 1)))
        expert = checked_expert(expert, model)
        out = collect_by_steps(stepper, expert, n_trajectories, rng, epsilon)
    if warn and identical_trajectories(out["states"], out["actions"], out["episode"]):
        warnings.warn(
            f"all {n_trajectories} trajectories are identical, so the data covers one path "
            "(as when a deterministic environment's reset has one start state); "
            'start="uniform" (--start uniform) starts them in varied states',
            CollectWarning,
            stacklevel=2,
        )
    data = Dataset(
        model,
        out["states"],
        out["actions"],
        out["next_states"],
        out["rewards"],
        out["terminated"],
        out["episode"],
        explored=out.get("explored"),
        source=f"<collect {model.name} n={n_trajectories}"
        + (f" epsilon={float(epsilon):g}" if epsilon else "")
        + ">",
    )
    return label_failures(data)


def _table_episodes(model, dyn, expert, n: int, rng, start: str, max_steps, epsilon) -> dict:
    """:func:`collect`'s episodes stepped on the ``P`` table, states as value indices."""
    act_ids = table_policy(model, dyn, expert)
    starts = dyn.sample_starts(n, rng, start)
    limit = dyn.episode_limit(max_steps)
    table = table_actions(dyn, expert) if dyn.n_outcomes == 1 and not epsilon else None
    space = FactoredSpace(model.sizes)
    if table is not None:  # deterministic episodes: each start's rolled out once per process
        return TrajectoryCache.of(dyn, table, limit, space, rollout_batch).rollout(starts)
    out = rollout(dyn, act_ids, starts, rng, limit, float(epsilon))
    out["states"], out["next_states"] = (
        space.decode(out["states"], check_input=False),
        space.decode(out["next_states"], check_input=False),
    )
    return out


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
    states = states.reshape(len(states), -1) if states.size else states.reshape(len(states), 1)
    actions = np.asarray(actions).reshape(-1, 1)
    _, first, lengths = np.unique(np.asarray(episode), return_index=True, return_counts=True)
    if len(lengths) < 2 or np.any(lengths != lengths[0]):
        return False
    rows = np.hstack([states, actions])
    # episode-major order: episode i occupies rows first[i] .. first[i] + L - 1
    idx = np.sort(first)[:, None] + np.arange(lengths[0])
    seq = rows[idx]
    return bool(np.all(seq == seq[:1]))


def collect_grid_taxi(
    taxi: GridTaxi,
    n_trajectories: int,
    seed: int | np.random.Generator | None = 0,
    *,
    expert=None,
    max_steps: int | None = None,
    start: str = "reset",
):
    """Roll out the expert from random start states, all episodes at once.

    Parameters
    ----------
    taxi : GridTaxi
    n_trajectories : int
    seed : int, Generator or None
    expert : Policy, optional
        Default :class:`ShortestPathExpert`.
    max_steps : int, optional
        Episode cap (default :attr:`GridTaxi.default_max_steps`).
    start : {"reset", "uniform"}
        Taxi's reset distribution, or uniform over all states.

    Returns
    -------
    Dataset
        Of :meth:`GridTaxi.model`, episode-major, with rewards, ends and episode ids.
    """
    n_trajectories, max_steps, _ = check_collect_arguments(n_trajectories, max_steps)
    if not isinstance(start, str) or start not in ("reset", "uniform"):
        raise ConfigError(f"start must be 'reset' or 'uniform'; got {start!r}")
    rng = as_rng(seed)
    expert = expert if expert is not None else ShortestPathExpert(taxi)
    max_steps = taxi.default_max_steps if max_steps is None else max_steps
    if start == "reset":
        starts = taxi.sample_initial(n_trajectories, rng)
    else:
        starts = taxi.space.decode(
            rng.integers(0, taxi.n_states, size=n_trajectories), check_input=False
        )
    out = rollout_batch(
        lambda s, a, t: taxi.step(s, a, rng),
        expert.act_batch,
        starts,
        max_steps,
        n_actions=len(TAXI_ACTIONS),
        who="collect_grid_taxi",
    )
    data = Dataset(
        taxi.model(),
        out["states"],
        out["actions"],
        out["next_states"],
        out["rewards"],
        out["terminated"],
        out["episode"],
        source=f"<collect {taxi.name} n={n_trajectories}>",
    )
    return label_failures(data)


@dataclass
class EpisodeBatch:
    """Many episodes rolled out at once.

    Attributes
    ----------
    states, actions, next_states, rewards, episode : ndarray
        The transitions of all episodes, episode by episode.
    sources : ndarray of int
        Who chose each action (the agent's ``decide_batch`` sources, else 0).
    returns : ndarray (n_episodes,)
        Undiscounted episode rewards.
    outcomes : ndarray of int (n_episodes,)
        :data:`OUTCOME_GOAL`, :data:`OUTCOME_CRASH` or :data:`OUTCOME_TIMEOUT`.
    lengths : ndarray of int (n_episodes,)
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    episode: np.ndarray
    sources: np.ndarray
    returns: np.ndarray
    outcomes: np.ndarray
    lengths: np.ndarray

    @property
    def success_rate(self) -> float:
        """Share of episodes that reached their goal."""
        return float(np.mean(self.outcomes == OUTCOME_GOAL)) if len(self.outcomes) else float("nan")


def rollout_navigation(params: NavigationParams, policy, starts) -> EpisodeBatch:
    """Run one episode from every start state, all at once.

    ``policy`` answers ``act_batch(states)`` (or ``decide_batch(states) ->
    (actions, sources)``, whose sources are recorded). Episodes end at the
    goal, at a crash, or at ``params.max_steps`` (timeout, whose step gets
    the timeout reward).
    """
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 6)
    n = len(starts)
    last = int(params.max_steps) - 1

    def step(s, a, t):
        nxt, r, out = navigation_step(params, s, a)
        if t == last:
            r = np.where(out == OUTCOME_RUNNING, params.timeout_reward, r)
        return nxt, r, out != OUTCOME_RUNNING, out

    decide = getattr(policy, "decide_batch", None)
    if decide is not None:
        act = decide
    else:

        def act(s):
            return policy.act_batch(s), np.zeros(len(s), dtype=np.int64)

    out = rollout_batch(
        step, act, starts, params.max_steps, n_actions=len(ACTIONS), who="rollout_navigation"
    )
    ended = out["terminated"]
    outcomes = np.full(n, OUTCOME_TIMEOUT, dtype=np.int64)
    if ended.any():
        outcomes[out["episode"][ended]] = out["info"][ended]
    return EpisodeBatch(
        states=out["states"],
        actions=out["actions"],
        next_states=out["next_states"],
        rewards=out["rewards"],
        terminated=ended,
        episode=out["episode"],
        sources=out.get("sources", np.zeros(0, dtype=np.int64)),
        # summed in step order, as the episodes ran (bincount is int64 when empty)
        returns=np.bincount(out["episode"], weights=out["rewards"], minlength=n).astype(np.float64),
        outcomes=outcomes,
        lengths=np.bincount(out["episode"], minlength=n),
    )


def collect_navigation(
    expert, n_trajectories: int, seed=None, start: str = "goal_half", model="navigation"
):
    """Expert demonstrations as a :class:`~factored_reco.data.dataset.Dataset`.

    Parameters
    ----------
    expert : Policy
        Usually :class:`~factored_reco.experts.NavigationExpert`; its ``params`` are the dynamics.
    n_trajectories : int
    seed : int, Generator or None
    start : {"goal_half", "anywhere"}
        Start distribution (the paper's demonstrations: ``"goal_half"``).
    model : FactoredModel or str
        The model of the data set (default: the bundled ``navigation``).
    """
    params = getattr(expert, "params", NavigationParams())
    batch = rollout_navigation(
        params,
        expert,
        sample_starts(params, check_collect_arguments(n_trajectories)[0], seed, start),
    )
    data = Dataset(
        model,
        states=batch.states,
        actions=batch.actions,
        next_states=batch.next_states,
        rewards=batch.rewards,
        terminated=batch.terminated,
        episode=batch.episode,
        source=f"<navigation expert, {n_trajectories} trajectories>",
    )
    return label_failures(data)
