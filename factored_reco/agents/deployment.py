"""Deployment with a supervisor: answer an agent's requests, record the answers, learn from them.

An agent deployed in its model's gymnasium environment acts by itself where
it can and *requests* elsewhere (:data:`~factored_reco.recovery.mdp.REQUEST`); a
supervisor answers with an action. :func:`deploy` runs that loop over a few
episodes, records every step as a transition of the data-set format (the
answered ones flagged ``supervised``), and, with ``learn="answer"`` or
``"episode"``, adds each answer to the agent's data (``agent.update``), so
that it asks less and less (answers enlarge ``S_D``).

Supervisors (:mod:`factored_reco.agents.supervisors`, one interface, :class:`~factored_reco.agents.supervisors.BaseSupervisor`):

- :class:`~factored_reco.agents.supervisors.Supervisor`: a scripted expert;
- :class:`TerminalSupervisor`: a person at the terminal, shown the state (the
  environment's ``ansi`` render where it has one, always the factored state
  with value names), why the agent asks (:meth:`RecoAgent.explain
  <factored_reco.agents.reco.RecoAgent.explain>`) and the actions by name;
- :class:`RecordedSupervisor`: replays the answers of a recorded deployment.

``factored-reco play MODEL --data D`` is :func:`deploy` with a terminal (or
recorded) supervisor.

Examples
--------
A scripted expert answers a Dynamic RECO agent, fitted on one expert
trajectory of the hazard grid, for five episodes; every answer is added to
the agent's data at once, and the requests fall:

>>> from factored_reco import RecoAgent, Supervisor, load_model
>>> from factored_reco.data.collection import collect
>>> from factored_reco.envs import dynamics_for, make_env
>>> from factored_reco.experts import OptimalExpert
>>> model = load_model("hazard_grid")
>>> agent = RecoAgent(model, collect(model, 1, seed=0), greedy=True)
>>> expert = OptimalExpert(dynamics_for(model)).bind(model)
>>> result = deploy(agent, make_env(model), Supervisor(expert), episodes=5, seed=3)
>>> [e["requests"] for e in result.episodes], result.transitions.n_supervised
([10, 0, 0, 0, 0], 10)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factored_reco.agents.imitation import ImitationPolicy
from factored_reco.agents.reco import RecoAgent
from factored_reco.agents.supervisors import BaseSupervisor, Request, SupervisorQuit
from factored_reco.base import REQUEST
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_judge
from factored_reco.envs.observations import observation_map
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["DeploymentResult", "deploy", "make_agent", "LEARN_MODES", "PLAY_AGENTS"]


#: When :func:`deploy` adds answers to the agent's data: after each answer, after
#: each episode, or never.
LEARN_MODES = ("answer", "episode", "none")


#: Agents ``play`` deploys besides ``reco_<abstraction>``.
PLAY_AGENTS = ("reco_safe", "reco_dynamic", "imitation")


@dataclass
class DeploymentResult:
    """What :func:`deploy` did.

    Attributes
    ----------
    transitions : Dataset
        Every step taken, in order, with ``rewards``, ``terminated``,
        ``episode`` and ``supervised`` (the answered steps).
    episodes : list of dict
        Per episode: ``episode``, ``steps``, ``reward``, ``requests``,
        ``terminated``, ``truncated`` (by the environment's limit or ``max_steps``),
        ``failures`` (failure steps, :func:`~factored_reco.data.failures.failure_judge`
        with the agent's data as the reference) and ``failed`` (at least one).
    stopped : str
        Why the supervisor stopped (``""`` when every episode ran).
    updates : list of dict
        ``agent.last_update_`` after each update (RECO agents).
    """

    transitions: Dataset
    episodes: list = field(default_factory=list)
    stopped: str = ""
    updates: list = field(default_factory=list)

    @property
    def answers(self) -> Dataset:
        """The supervised transitions alone."""
        return self.transitions.select(self.transitions.supervised)


def _observations(env, model: FactoredModel):
    """``obs -> value indices`` for the environment's observation space (see :mod:`factored_reco.envs.observations`)."""
    space = getattr(env, "observation_space", None)
    if space is None:
        raise ConfigError(
            f"{model.source}: the environment has no observation_space to map onto the model's "
            f"variables ({', '.join(model.variable_names)})"
        )
    return observation_map(model, space, where=f"{model.source}: the environment").decode


class _StepLog:
    """The steps of a deployment, column by column; any subset of them as a :class:`Dataset`."""

    _COLUMNS = ("s", "a", "s2", "r", "t", "e", "sup", "failed")

    def __init__(self, model: FactoredModel) -> None:
        self.model = model
        self.columns: dict[str, list] = {k: [] for k in self._COLUMNS}

    def __len__(self) -> int:
        return len(self.columns["s"])

    def append(self, *step) -> None:
        """Add one step: state, action, next state, reward, terminated, episode, supervised, failed."""

        for k, v in zip(self._COLUMNS, step):
            self.columns[k].append(v)

    def dataset(self, rows, *, source: str) -> Dataset:
        """The steps ``rows`` (``None``: all) as a data set."""

        c = self.columns
        pick = (lambda k: c[k]) if rows is None else (lambda k: [c[k][i] for i in rows])
        k = self.model.n_variables
        return Dataset(
            self.model,
            np.array(pick("s"), dtype=np.int64).reshape(-1, k),
            np.array(pick("a"), dtype=np.int64),
            np.array(pick("s2"), dtype=np.int64).reshape(-1, k),
            np.array(pick("r"), dtype=np.float64),
            np.array(pick("t"), dtype=bool),
            np.array(pick("e"), dtype=np.int64),
            np.array(pick("sup"), dtype=bool),
            failed=np.array(pick("failed"), dtype=bool),
            source=source,
        )


def deploy(
    agent,
    env,
    supervisor: BaseSupervisor,
    *,
    model: FactoredModel | str | None = None,
    episodes: int = 1,
    seed: int | None = None,
    learn: str = "answer",
    max_steps: int | None = None,
    takeover: bool | None = None,
    on_episode=None,
) -> DeploymentResult:
    """Run ``agent`` in ``env`` for a few episodes, the supervisor answering its requests.

    Parameters
    ----------
    agent : RecoAgent or ImitationPolicy
        A fitted tabular agent (``act``, ``explain``, ``update``).
    env : gymnasium.Env
        The model's environment (:func:`~factored_reco.envs.make_env`); its
        observations are mapped onto the variables (a ``Discrete`` state id,
        the mixed-radix code of the variables, or one component per variable:
        :mod:`factored_reco.envs.observations`).
    supervisor : BaseSupervisor
    model : FactoredModel or str, optional
        Default: the agent's.
    episodes : int
    seed : int, optional
        Seed of the first ``env.reset`` (later resets go on from it).
    learn : {"answer", "episode", "none"}
        Add each answer to the agent's data at once, at the end of its
        episode, or never.
    max_steps : int, optional
        Cap on an episode's steps (the environment's own limit applies too).
    takeover : bool, optional
        After a request, the supervisor keeps control (is asked at every
        step) until the agent is back in its data ``S_D`` (HG-DAgger's
        gating). Default: when learning (``learn != "none"``). Without it, an
        answer ``s -> s'`` whose ``s'`` lies outside the data makes ``s`` a
        recovery target from which the answer leads away again, and a RECO
        agent can steer back and forth between ``s`` and ``s'`` forever; the
        takeover labels a path that ends in the data instead.
    on_episode : callable, optional
        Called with each episode's summary dict when it ends.

    Returns
    -------
    DeploymentResult
    """
    if learn not in LEARN_MODES:
        raise ConfigError(f"learn must be one of {', '.join(LEARN_MODES)}; got {learn!r}")
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1; got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1; got {max_steps}")
    model = load_model(model) if model is not None else _agent_model(agent)
    if takeover is None:
        takeover = learn != "none"
    imitation = getattr(agent, "imitation_", agent)
    decode = _observations(env, model)
    ansi = getattr(env, "render_mode", None) == "ansi"
    log = _StepLog(model)
    judge = failure_judge(model, getattr(imitation, "data_", None))
    result_episodes, updates = [], []
    stopped = ""

    def update(rows) -> None:
        if learn == "none" or not rows:
            return
        agent.update(log.dataset(rows, source="<answers>"))
        if hasattr(agent, "last_update_"):
            updates.append(agent.last_update_)

    for e in range(episodes):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        state = decode(obs)
        total, requests, t, terminated, truncated, failures = 0.0, 0, 0, False, False, 0
        answered: list[int] = []
        holding = False  # the supervisor has control (takeover)
        while True:
            if holding and bool(imitation.covers(state)[0]):
                holding = False
            action = REQUEST if holding else int(agent.act(state))
            supervised = action == REQUEST
            if supervised:
                why = (
                    "the supervisor has control until the agent is back in its data"
                    if holding
                    else agent.explain(state)
                    if hasattr(agent, "explain")
                    else ""
                )
                req = Request(model, state, e, t, why, env.render() if ansi else None)
                try:
                    action = supervisor.answer(state, e, t, request=req)
                except SupervisorQuit as stop:
                    stopped = str(stop) or "stopped"
                    break
                requests += 1
                holding = takeover
            obs, r, terminated, truncated, _ = env.step(action)
            nxt = decode(obs)
            failed = bool(judge(np.array([float(r)]), np.array([bool(terminated)]))[0])
            log.append(state, action, nxt, float(r), bool(terminated), e, supervised, failed)
            failures += failed
            total += float(r)
            t += 1
            if supervised:
                answered.append(len(log) - 1)
                if learn == "answer":
                    update(answered[-1:])
            state = nxt
            if max_steps is not None and t >= max_steps and not terminated:
                truncated = True
            if terminated or truncated:
                break
        if learn == "episode":
            update(answered)
        if t or not stopped:
            summary = {
                "episode": e,
                "steps": t,
                "reward": total,
                "requests": requests,
                "terminated": bool(terminated),
                "truncated": bool(truncated and not terminated),
                "failures": int(failures),
                "failed": failures > 0,
            }
            result_episodes.append(summary)
            if on_episode is not None:
                on_episode(summary)
        if stopped:
            break
    data = log.dataset(None, source="<deployment>")
    return DeploymentResult(data, result_episodes, stopped, updates)


def _agent_model(agent) -> FactoredModel:
    if hasattr(agent, "model"):
        return agent.model
    return agent.data_.model


def make_agent(
    name: str,
    model: FactoredModel | str,
    data: Dataset,
    *,
    gamma: float = 0.95,
    greedy: bool = False,
    seed: int | None = None,
):
    """The agent ``play`` deploys: ``reco_safe``, ``reco_dynamic``, ``imitation`` or ``reco_<abstraction>``.

    Raises
    ------
    ConfigError
        An unknown agent name (the message lists the allowed ones).
    """

    model = load_model(model)
    if name == "imitation":
        return ImitationPolicy(greedy=greedy, seed=seed).fit(data)
    if name == "reco_dynamic":
        return RecoAgent(model, data, "declared", gamma=gamma, greedy=greedy, seed=seed)
    if name == "reco_safe":
        return RecoAgent(model, data, "safe", gamma=gamma, greedy=greedy, seed=seed)
    if name.startswith("reco_") and name[5:] in model.abstractions:
        return RecoAgent(model, data, [name[5:]], gamma=gamma, greedy=greedy, seed=seed)
    allowed = list(PLAY_AGENTS) + [f"reco_{a}" for a in model.abstractions]
    raise ConfigError(
        f"unknown agent {name!r} for model {model.name!r} (allowed: {', '.join(allowed)})"
    )
