"""Supervisors: who answers an agent's requests, and the policy that asks them.

Every supervisor answers :class:`BaseSupervisor`'s interface (the action for
a state the agent asked about) and counts the calls:

- :class:`Supervisor`: a scripted expert;
- :class:`TerminalSupervisor`: a person at the terminal, shown the state, why
  the agent asks and the actions by name;
- :class:`RecordedSupervisor`: replays the answers of a recorded deployment.

:class:`SupervisedPolicy` wraps an agent and a supervisor into a policy that
never requests.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass

import numpy as np

from factored_reco.base import REQUEST, BasePolicy, Policy, probabilities_of_actions
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = [
    "BaseSupervisor",
    "Supervisor",
    "SupervisorQuit",
    "SupervisedPolicy",
    "Request",
    "TerminalSupervisor",
    "RecordedSupervisor",
]


def _as_states(states) -> np.ndarray:
    s = np.asarray(states)
    return s[None, :] if s.ndim == 1 else s


class SupervisorQuit(Exception):
    """Raised by a supervisor that stops answering (a person typed ``q``, a recording ran out).

    Not an error: a deployment loop catches it and ends cleanly, keeping what
    was recorded so far.
    """


class BaseSupervisor:
    """What every supervisor answers: the action for a state the agent asked about.

    Subclasses write :meth:`_answers`; the counting is shared. Supervisors:
    :class:`Supervisor` (a scripted expert), and in :mod:`factored_reco.agents.deployment`
    ``TerminalSupervisor`` (a person at the terminal) and ``RecordedSupervisor``
    (answers replayed from a file).

    Attributes
    ----------
    calls : int
        Total number of requests answered.
    calls_per_episode : dict of int to int
        Requests per episode id.
    call_log : list of (episode, step)
        When each request came.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        """Forget all counts."""
        self.calls = 0
        self.calls_per_episode: dict[int, int] = {}
        self.call_log: list[tuple[int, int]] = []

    def _answers(self, states: np.ndarray, requests) -> np.ndarray:  # pragma: no cover - abstract
        """Actions for ``(n, k)`` requested states; ``requests`` holds their context or None."""
        raise NotImplementedError

    def answer_batch(self, states, episodes=None, steps=None, requests=None) -> np.ndarray:
        """Actions for requested states; counts one call per state.

        Parameters
        ----------
        states : array_like (n, k)
        episodes, steps : array_like of int (n,), optional
            Where the requests came from (for the counts and the log).
        requests : sequence of Request, optional
            What a person needs to answer (:class:`~factored_reco.agents.supervisors.Request`);
            a scripted supervisor ignores it.

        Raises
        ------
        SupervisorQuit
            The supervisor stops answering; nothing is counted for the states.
        """
        states = _as_states(states)
        n = len(states)
        episodes = (
            np.zeros(n, dtype=np.int64) if episodes is None else np.broadcast_to(episodes, (n,))
        )
        steps = np.full(n, -1, dtype=np.int64) if steps is None else np.broadcast_to(steps, (n,))
        actions = (
            np.asarray(self._answers(states, requests), dtype=np.int64)
            if n
            else np.zeros(0, dtype=np.int64)
        )
        self.calls += n
        for e, t in zip(episodes.tolist(), steps.tolist()):
            self.calls_per_episode[e] = self.calls_per_episode.get(e, 0) + 1
            self.call_log.append((e, t))
        return actions

    def answer(self, state, episode: int = 0, step: int = -1, request=None) -> int:
        """The action for one requested state (``request``: its context, for a person)."""
        return int(
            self.answer_batch(
                np.asarray(state)[None, :],
                [episode],
                [step],
                None if request is None else [request],
            )[0]
        )


class Supervisor(BaseSupervisor):
    """Answers requests with an expert's action (a scripted supervisor) and counts the calls.

    Parameters
    ----------
    expert : Policy or callable
        Supplies the action for a state (``expert.act_batch`` or
        ``expert(states)`` over an ``(n, k)`` array).

    Examples
    --------
    >>> sup = Supervisor(lambda states: np.full(len(states), 3))
    >>> sup.answer([0, 0, 0, 1], episode=2, step=5), sup.calls, sup.call_log
    (3, 1, [(2, 5)])
    """

    def __init__(self, expert):
        self.expert = expert
        super().__init__()

    def _answers(self, states: np.ndarray, requests=None) -> np.ndarray:
        if hasattr(self.expert, "act_batch"):
            return np.asarray(self.expert.act_batch(states), dtype=np.int64)
        return np.asarray(self.expert(states), dtype=np.int64)


class SupervisedPolicy(BasePolicy):
    """An agent whose requests are answered by a :class:`Supervisor`; never returns REQUEST."""

    def __init__(self, agent: Policy, supervisor: BaseSupervisor):
        self.agent = agent
        self.supervisor = supervisor

    @property
    def stochastic(self) -> bool:
        return bool(getattr(self.agent, "stochastic", True))

    def _state_model(self):
        return self.agent._state_model() if hasattr(self.agent, "_state_model") else None

    def action_probabilities(self, states) -> np.ndarray:
        """The agent's distribution with its REQUEST mass moved to the supervisor's answer.

        Needs a :class:`Supervisor` (a scripted expert; its answers are not
        counted here). The last column (REQUEST) is zero.

        Raises
        ------
        ConfigError
            The supervisor is not a scripted expert (a person, a recording).
        """
        if not isinstance(self.supervisor, Supervisor):
            raise ConfigError(
                f"SupervisedPolicy.action_probabilities needs a Supervisor (a scripted expert); "
                f"{type(self.supervisor).__name__}'s answers have no distribution"
            )
        states = _as_states(states)
        probs = np.array(self.agent.action_probabilities(states), dtype=np.float64)
        ask = np.flatnonzero(probs[:, REQUEST] > 0)
        if len(ask):
            expert = self.supervisor.expert
            if hasattr(expert, "action_probabilities"):
                answer = np.asarray(expert.action_probabilities(states[ask]), dtype=np.float64)
            else:
                answer = probabilities_of_actions(
                    self.supervisor._answers(states[ask]), probs.shape[1] - 1
                )
            probs[ask] += probs[ask, REQUEST][:, None] * answer
            probs[ask, REQUEST] = 0.0
        return probs

    def act_batch(self, states, episodes=None, steps=None) -> np.ndarray:
        states = _as_states(states)
        actions = np.asarray(self.agent.act_batch(states), dtype=np.int64).copy()
        ask = actions == REQUEST
        if ask.any():
            ep = None if episodes is None else np.broadcast_to(episodes, (len(states),))[ask]
            st = None if steps is None else np.broadcast_to(steps, (len(states),))[ask]
            actions[ask] = self.supervisor.answer_batch(states[ask], ep, st)
        return actions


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


#: The commands of a terminal answer, each with its spellings; the first that is not an
#: action name of the task is the one shown.
COMMANDS = {"help": (":help", ":h", ":?"), "quit": (":quit", ":q", ":exit")}
#: The bare spellings of earlier versions: commands only where no action name is or starts with them.
_BARE = {"help": ("help", "h", "?"), "quit": ("quit", "q", "exit")}

_HELP = """\
Answer with the action the agent should take here:
  a name      the action's name (any case), or an unambiguous start of it
  a number    the action's index, shown before its name (#N: always index N)
  {help:<11} this help
  {quit:<11} stop now (the answers are kept); so do Ctrl-D and Ctrl-C
Every action name is an answer, even one spelled like a command.
The agent takes your action and (unless --learn none) adds it to its data,
so it will not ask in this state again."""


#: An action typed as a number: ``#`` (always a number), an optional sign and ASCII digits
#: (not '²', '٣', '+-1' or '1_0').
_ACTION_NUMBER = re.compile(r"#?[+-]?[0-9]+", re.ASCII)


class TerminalSupervisor(BaseSupervisor):
    """A person answers the requests at a terminal (or a script on standard input).

    For each request it prints the state, why the agent asks and the actions,
    then reads a line (:meth:`parse`): an action's name (case does not
    matter; an unambiguous start is enough) or index (``#N`` always means
    index ``N``), ``:help`` for help, ``:quit`` to stop. Every action name is
    an answer, whatever it is (``h``, ``help``, ``quit``, ``?``, ``3``): a
    command is shown by the first of its spellings (:data:`COMMANDS`) that is
    not an action name. Anything else is asked again. The end of input
    (Ctrl-D, the end of a script) and Ctrl-C stop like ``:quit``:
    :class:`~factored_reco.agents.supervisors.SupervisorQuit`.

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
    >>> sup = TerminalSupervisor("hazard_grid", input=io.StringIO("jump\\n:help\\nle\\n"), output=out)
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
        """One line without its end, or None at the end of input.

        Bytes that are not text in the input's encoding are read as U+FFFD
        (and so are not an action), never an error.
        """
        try:
            if self.input is None:
                if hasattr(sys.stdin, "reconfigure") and sys.stdin.errors == "strict":
                    sys.stdin.reconfigure(errors="replace")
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
        except UnicodeDecodeError:
            return "\ufffd"

    def command(self, name: str) -> str:
        """How command ``name`` (``"help"``, ``"quit"``) is typed on this task: its first
        spelling that is not an action name."""
        taken = {a.lower() for a in self.model.actions}
        spellings = COMMANDS[name]
        return next((c for c in spellings if c not in taken), spellings[0])

    def _command_of(self, low: str) -> str | None:
        for name, spellings in COMMANDS.items():
            if low in spellings:
                return name
        return None

    def parse(self, text: str) -> int | str:
        """An action index for ``text``, or the message to show (raises SupervisorQuit on ``:quit``).

        In this order: an action's exact name (then the same name in any
        case); ``#N``, index ``N``; a command (``:help``, ``:quit``, see
        :data:`COMMANDS`); a number, the action of that index; an unambiguous
        start of a name. The bare words of earlier versions (``?``, ``h``,
        ``help``, ``q``, ``quit``, ``exit``) are commands too, unless an action
        name is or starts with them: then the answer asks which was meant.

        Examples
        --------
        >>> from factored_reco.model.factored_model import FactoredModel
        >>> m = FactoredModel.from_dict({"variables": {"v": {"size": 2}},
        ...                              "actions": {"names": ["h", "quit", "3", "help me"]}})
        >>> sup = TerminalSupervisor(m)
        >>> [sup.parse(t) for t in ("h", "QUIT", "3", "#3", "help m")]
        [0, 1, 2, 3, 3]
        >>> sup.parse("help")
        "'help' could be the action help me or the command :help; type more of the name, or :help"
        >>> sup.command("help"), sup.command("quit")
        (':help', ':quit')
        """
        t = text.strip()
        low = t.lower()
        names = self.model.actions
        helps, quits = self.command("help"), self.command("quit")
        allowed = (
            f"0..{len(names) - 1} or a name: {', '.join(names)}; {helps} for help, {quits} to stop"
        )
        if not t:
            return f"type an action ({allowed})"
        typed = repr(t) if len(t) <= 40 else f"{t[:30]!r}... ({len(t)} characters)"
        if t in names:
            return names.index(t)
        same = [i for i, a in enumerate(names) if a.lower() == low]
        if len(same) == 1:
            return same[0]
        if same:
            return f"{typed} could be {', '.join(names[i] for i in same)}; type it in its case"
        if _ACTION_NUMBER.fullmatch(t):
            digits = t.lstrip("#")
            i = int(digits) if len(digits.lstrip("+-").lstrip("0")) <= 20 else -1
            if 0 <= i < len(names):
                return i
            shown = t if len(t) <= 20 else f"{t[:12]}... ({len(t)} digits)"
            return f"{shown} is not an action number ({allowed})"
        command = self._command_of(low)
        if command == "quit":
            raise SupervisorQuit("quit")
        if command == "help":
            return _HELP.format(help=helps, quit=quits)
        start = [i for i, a in enumerate(names) if a.lower().startswith(low)]
        bare = next((c for c, words in _BARE.items() if low in words), None)
        if bare is not None:
            if not start:
                if bare == "quit":
                    raise SupervisorQuit("quit")
                return _HELP.format(help=helps, quit=quits)
            spelled = self.command(bare)
            return (
                f"{typed} could be the action {', '.join(names[i] for i in start)} or the "
                f"command {spelled}; type more of the name, or {spelled}"
            )
        if len(start) == 1:
            return start[0]
        if start:
            return f"{typed} could be {', '.join(names[i] for i in start)}; type more of the name"
        return f"{typed} is not an action ({allowed})"

    def _ask(self, state, request: Request | None) -> int:
        out = self._out()
        if request is None:
            request = Request(self.model, np.asarray(state), 0, -1)
        head = f"request {self.calls + 1}: episode {request.episode + 1}, step {request.step + 1}"
        out.write(f"\n--- {head} ---\n{request.describe()}\n")
        prompt = f"action? (name or number; {self.command('help')}, {self.command('quit')}) "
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
    answers run out the supervisor stops (:class:`~factored_reco.agents.supervisors.SupervisorQuit`),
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
