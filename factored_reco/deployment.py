"""Deployment with a supervisor: answer an agent's requests, record the answers, learn from them.

An agent deployed in its model's gymnasium environment acts by itself where
it can and *requests* elsewhere (:data:`~factored_reco.recovery.REQUEST`); a
supervisor answers with an action. :func:`deploy` runs that loop over a few
episodes, records every step as a transition of the data-set format (the
answered ones flagged ``supervised``), and, with ``learn="answer"`` or
``"episode"``, adds each answer to the agent's data (``agent.update``), so
that it asks less and less (answers enlarge ``S_D``).

Supervisors (one interface, :class:`~factored_reco.policies.BaseSupervisor`):

- :class:`~factored_reco.policies.Supervisor`: a scripted expert;
- :class:`TerminalSupervisor`: a person at the terminal, shown the state (the
  environment's ``ansi`` render where it has one, always the factored state
  with value names), why the agent asks (:meth:`RecoAgent.explain
  <factored_reco.policies.RecoAgent.explain>`) and the actions by name;
- :class:`RecordedSupervisor`: replays the answers of a recorded deployment.

``factored-reco play MODEL --data D`` is :func:`deploy` with a terminal (or
recorded) supervisor.

Examples
--------
A scripted expert answers a Dynamic RECO agent, fitted on one expert
trajectory of the hazard grid, for five episodes; every answer is added to
the agent's data at once, and the requests fall:

>>> from factored_reco import RecoAgent, Supervisor, load_model
>>> from factored_reco.collection import collect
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

import sys
from dataclasses import dataclass, field

import numpy as np

from factored_reco.base import REQUEST
from factored_reco.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model import FactoredModel, load_model
from factored_reco.policies import BaseSupervisor, ImitationPolicy, RecoAgent, SupervisorQuit
from factored_reco.space import FactoredSpace

__all__ = [
    "Request",
    "TerminalSupervisor",
    "RecordedSupervisor",
    "DeploymentResult",
    "deploy",
    "make_agent",
    "LEARN_MODES",
    "PLAY_AGENTS",
]

#: When :func:`deploy` adds answers to the agent's data: after each answer, after
#: each episode, or never.
LEARN_MODES = ("answer", "episode", "none")

#: Agents ``play`` deploys besides ``reco_<abstraction>``.
PLAY_AGENTS = ("reco_safe", "reco_dynamic", "imitation")


@dataclass(frozen=True)
class Request:
    """What a supervisor is shown for one request.

    Attributes
    ----------
    model : FactoredModel
    state : ndarray of int64 (k,)
        The factored state the agent asked in.
    episode, step : int
        Where (0-based).
    explanation : str
        Why the agent asks (``agent.explain(state)``).
    render : str or None
        The environment's ``ansi`` render, where it has one.
    """

    model: FactoredModel
    state: np.ndarray
    episode: int
    step: int
    explanation: str = ""
    render: str | None = None

    def describe(self) -> str:
        """The text a person reads: render, state, reason, actions."""
        lines = []
        if self.render:
            lines.append(self.render.rstrip("\n"))
        lines.append(f"state:   {self.model.format_state(self.state)}")
        if self.explanation:
            lines.append(f"why:     {self.explanation}")
        lines.append("actions: " + "  ".join(f"{i} {a}" for i, a in enumerate(self.model.actions)))
        return "\n".join(lines)


_HELP = """\
Answer with the action the agent should take here:
  a number      the action's index (shown before its name)
  a name        the action's name, or an unambiguous start of it
  ?             this help
  q             stop: end the deployment now (what was answered is kept)
The agent takes your action, and (unless play runs with --learn none) adds the
step to its data, so it will not ask in this state again."""


class TerminalSupervisor(BaseSupervisor):
    """A person answers the requests at a terminal (or a script on standard input).

    For each request it prints the state, why the agent asks and the actions,
    then reads a line: an action number or name (an unambiguous start of a
    name is enough, case does not matter), ``?`` for help, ``q`` to stop.
    Anything else is asked again. The end of input (Ctrl-D, the end of a
    script) and Ctrl-C stop like ``q``: :class:`~factored_reco.policies.SupervisorQuit`.

    Parameters
    ----------
    model : FactoredModel or str
    input : text stream, optional
        Where answers are read (default: standard input, with line editing
        on a terminal).
    output : text stream, optional
        Where requests are shown (default: standard output).

    Examples
    --------
    >>> import io
    >>> out = io.StringIO()
    >>> sup = TerminalSupervisor("hazard_grid", input=io.StringIO("jump\\n?\\nle\\n"), output=out)
    >>> sup.answer([1, 0, 0])
    3
    >>> "'jump' is not an action" in out.getvalue(), "this help" in out.getvalue()
    (True, True)
    """

    def __init__(self, model: FactoredModel | str, input=None, output=None):
        self.model = load_model(model)
        self.input = input
        self.output = output
        super().__init__()

    def _out(self):
        return self.output if self.output is not None else sys.stdout

    def _readline(self, prompt: str) -> str | None:
        """One line without its end, or None at the end of input."""
        try:
            if self.input is None:
                return input(prompt)
            out = self._out()
            out.write(prompt)
            out.flush()
            line = self.input.readline()
            if not line:
                return None
            return line.rstrip("\r\n")
        except EOFError:
            return None

    def parse(self, text: str) -> int | str:
        """An action index for ``text``, or the message to show (raises SupervisorQuit on ``q``)."""
        t = text.strip()
        low = t.lower()
        if low in ("q", "quit", "exit"):
            raise SupervisorQuit("quit")
        if low in ("?", "h", "help"):
            return _HELP
        names = self.model.actions
        allowed = f"0..{len(names) - 1} or a name: {', '.join(names)}; ? for help, q to stop"
        if not t:
            return f"type an action ({allowed})"
        if t.lstrip("+-").isdigit():
            i = int(t)
            if 0 <= i < len(names):
                return i
            return f"{t} is not an action number ({allowed})"
        exact = [i for i, a in enumerate(names) if a.lower() == low]
        if exact:
            return exact[0]
        start = [i for i, a in enumerate(names) if a.lower().startswith(low)]
        if len(start) == 1:
            return start[0]
        if start:
            return f"{t!r} could be {', '.join(names[i] for i in start)}; type more of the name"
        return f"{t!r} is not an action ({allowed})"

    def _ask(self, state, request: Request | None) -> int:
        out = self._out()
        if request is None:
            request = Request(self.model, np.asarray(state), 0, -1)
        head = f"request {self.calls + 1}: episode {request.episode + 1}, step {request.step + 1}"
        out.write(f"\n--- {head} ---\n{request.describe()}\n")
        prompt = "action? (number or name; ? help, q stop) "
        while True:
            try:
                line = self._readline(prompt)
            except KeyboardInterrupt:
                out.write("\n")
                raise SupervisorQuit("interrupted") from None
            if line is None:
                out.write("\n")
                raise SupervisorQuit("end of input")
            got = self.parse(line)
            if isinstance(got, int):
                out.write(f"-> {got} {self.model.actions[got]}\n")
                out.flush()
                return got
            out.write(got + "\n")

    def _answers(self, states: np.ndarray, requests) -> np.ndarray:
        reqs = list(requests) if requests is not None else [None] * len(states)
        return np.array([self._ask(s, r) for s, r in zip(states, reqs)], dtype=np.int64)


class RecordedSupervisor(BaseSupervisor):
    """Replays the answers of a recorded deployment, in order.

    The answers are the ``supervised`` transitions of a data set (every
    transition, where it has no ``supervised`` flags). The ``i``-th request
    gets the ``i``-th answer; its state must be the recorded one, else the
    replay has diverged (another agent, data set, seed or model) and a
    :class:`~factored_reco.exceptions.DatasetError` says where. When the
    answers run out the supervisor stops (:class:`~factored_reco.policies.SupervisorQuit`),
    as the recorded person did.

    Parameters
    ----------
    answers : Dataset or path
        A recording (``factored-reco play --record``) or any data set of answers.
    model : FactoredModel or str, optional
        Needed when ``answers`` is a path.
    output : text stream, optional
        Where to echo each replayed answer (default: nowhere).

    Examples
    --------
    >>> from factored_reco import Dataset
    >>> rec = Dataset("hazard_grid", states=[[1, 0, 0], [1, 1, 0]], actions=[2, 0],
    ...               next_states=[[1, 1, 0], [2, 1, 0]], supervised=[True, False])
    >>> sup = RecordedSupervisor(rec)
    >>> sup.answer([1, 0, 0]), sup.remaining
    (2, 0)
    """

    def __init__(
        self, answers: Dataset | str, model: FactoredModel | str | None = None, output=None
    ):
        if not isinstance(answers, Dataset):
            if model is None:
                raise ConfigError("RecordedSupervisor needs the model to read a recording file")
            answers = Dataset.load(answers, model)
        self.model = answers.model
        sel = (
            np.ones(len(answers), dtype=bool) if answers.supervised is None else answers.supervised
        )
        self.source = answers.source
        self.states = answers.states[sel]
        self.actions = answers.actions[sel]
        self.position = 0
        self.output = output
        super().__init__()

    @property
    def remaining(self) -> int:
        """Answers not replayed yet."""
        return len(self.actions) - self.position

    def _answers(self, states: np.ndarray, requests=None) -> np.ndarray:
        out = []
        for s in states:
            i = self.position
            if i >= len(self.actions):
                raise SupervisorQuit(f"the recording has no more answers ({i} replayed)")
            if not np.array_equal(self.states[i], s):
                raise DatasetError(
                    f"{self.source}: answer {i + 1} was recorded in state "
                    f"({self.model.format_state(self.states[i])}), but the agent asks in "
                    f"({self.model.format_state(s)}); the replay diverged: replay with the "
                    "model, data, agent, seed and episodes of the recording"
                )
            a = int(self.actions[i])
            self.position += 1
            if self.output is not None:
                self.output.write(
                    f"request {self.calls + len(out) + 1} in ({self.model.format_state(s)}): "
                    f"replayed {a} {self.model.actions[a]}\n"
                )
            out.append(a)
        return np.array(out, dtype=np.int64)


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
        ``terminated``, ``truncated`` (by the environment's limit or ``max_steps``).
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


def _factored(obs, space: FactoredSpace, model: FactoredModel) -> np.ndarray:
    arr = np.asarray(obs)
    if arr.ndim == 0:
        return space.decode(arr.astype(np.int64)).astype(np.int64)
    if arr.shape == (model.n_variables,):
        return arr.astype(np.int64)
    raise ConfigError(
        f"{model.source}: the environment's observation has shape {arr.shape}; expected a state "
        f"id (Discrete) or the {model.n_variables} value indices of the model's variables"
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
        The model's environment (:func:`~factored_reco.envs.make_env`);
        observations are state ids (the mixed-radix code of the model's
        variables) or factored states.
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
    space = FactoredSpace(model.sizes)
    ansi = getattr(env, "render_mode", None) == "ansi"
    log = {k: [] for k in ("s", "a", "s2", "r", "t", "e", "sup")}
    result_episodes, updates = [], []
    stopped = ""

    def update(rows) -> None:
        if learn == "none" or not rows:
            return
        chunk = Dataset(
            model,
            np.array([log["s"][i] for i in rows]),
            np.array([log["a"][i] for i in rows]),
            np.array([log["s2"][i] for i in rows]),
            np.array([log["r"][i] for i in rows], dtype=np.float64),
            np.array([log["t"][i] for i in rows], dtype=bool),
            np.array([log["e"][i] for i in rows], dtype=np.int64),
            np.ones(len(rows), dtype=bool),
            source="<answers>",
        )
        agent.update(chunk)
        if hasattr(agent, "last_update_"):
            updates.append(agent.last_update_)

    for e in range(episodes):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        state = _factored(obs, space, model)
        total, requests, t, terminated, truncated = 0.0, 0, 0, False, False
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
            nxt = _factored(obs, space, model)
            for k, v in zip(log, (state, action, nxt, float(r), bool(terminated), e, supervised)):
                log[k].append(v)
            total += float(r)
            t += 1
            if supervised:
                answered.append(len(log["s"]) - 1)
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
            }
            result_episodes.append(summary)
            if on_episode is not None:
                on_episode(summary)
        if stopped:
            break
    k = model.n_variables
    data = Dataset(
        model,
        np.array(log["s"], dtype=np.int64).reshape(-1, k),
        np.array(log["a"], dtype=np.int64),
        np.array(log["s2"], dtype=np.int64).reshape(-1, k),
        np.array(log["r"], dtype=np.float64),
        np.array(log["t"], dtype=bool),
        np.array(log["e"], dtype=np.int64),
        np.array(log["sup"], dtype=bool),
        source="<deployment>",
    )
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
