"""Agents: the policy protocol, imitation, RECO and Dynamic RECO, and the supervisor.

Every agent answers ``act(state) -> action`` and ``act_batch(states) ->
actions``; an agent that cannot act returns :data:`REQUEST` (``-1``), and a
:class:`Supervisor` supplies the action and counts the call.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1], [0, 1, 2, 1]], actions=[2, 0],
...                next_states=[[0, 1, 0, 1], [1, 1, 2, 1]])
>>> agent = RecoAgent(model, data, abstractions=["y", "xy"], greedy=True)
>>> agent.act([0, 1, 2, 1])               # in S_D: the expert's action (south)
0
>>> agent.act([0, 0, 2, 1])               # east leads back to (0, 1, Y, G), a state of D
2
>>> agent.explain([0, 0, 2, 1])
'recovery with xy (1 step to the data)'
>>> agent.act([4, 4, 2, 1]) == REQUEST
True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from factored_reco._validation import as_states
from factored_reco.dataset import Dataset
from factored_reco.exceptions import ConfigError, NotFittedError, ParameterError
from factored_reco.model import FactoredModel, load_model
from factored_reco.recovery import REQUEST, RecoveryMDP, RecoverySolution

__all__ = [
    "REQUEST",
    "Policy",
    "BasePolicy",
    "ImitationPolicy",
    "RecoAgent",
    "DynamicReco",
    "Supervisor",
    "SupervisedPolicy",
    "as_rng",
]


#: The words ``RecoAgent(abstractions=...)`` accepts besides abstraction names.
SELECTIONS = ("declared", "safe")


def as_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """Turn a seed argument into a ``numpy.random.Generator``."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


@runtime_checkable
class Policy(Protocol):
    """What every agent answers (like stable-baselines3's ``PolicyPredictor``)."""

    def act(self, state) -> int:
        """One action (or :data:`REQUEST`) for one state."""

    def act_batch(self, states) -> np.ndarray:
        """Actions (or :data:`REQUEST`) for an ``(n, k)`` array of states."""


class BasePolicy:
    """Implements ``act`` through ``act_batch``; subclasses write ``act_batch``."""

    def act(self, state) -> int:
        model = self._state_model()
        if model is not None:
            return int(self.act_batch(as_states(model, state, single=True))[0])
        return int(self.act_batch(np.asarray(state)[None, :])[0])

    def _state_model(self):
        """The model whose states this policy takes (for validation), or None."""
        return None

    def act_batch(self, states) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _check_fitted(self, attr: str) -> None:
        if not hasattr(self, attr):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(data) first"
            )


def _as_states(states) -> np.ndarray:
    s = np.asarray(states)
    return s[None, :] if s.ndim == 1 else s


def _check_data(data) -> Dataset:
    if not isinstance(data, Dataset):
        raise ParameterError(
            f"data must be a Dataset (Dataset.load(path, model) reads a file); got "
            f"{type(data).__name__}"
        )
    return data


class ImitationPolicy(BasePolicy):
    """The tabular imitation policy ``pi_D`` on ``S_D``.

    In a state of the data it samples action ``a`` with probability
    ``N(s, a) / N(s)`` (or, with ``greedy=True``, takes the most frequent
    action, ties to the lowest index); elsewhere it returns :data:`REQUEST`.

    Parameters
    ----------
    greedy : bool
        Most frequent action instead of count-weighted sampling.
    seed : int, Generator or None
        Randomness of the sampling.

    Examples
    --------
    >>> from factored_reco import load_model, Dataset
    >>> data = Dataset("taxi", states=[[0, 0, 0, 1]] * 3, actions=[2, 2, 0],
    ...                next_states=[[0, 1, 0, 1]] * 2 + [[1, 0, 0, 1]])
    >>> pi = ImitationPolicy(greedy=True).fit(data)
    >>> pi.act([0, 0, 0, 1]), pi.act([3, 3, 0, 1])
    (2, -1)
    >>> samples = ImitationPolicy(seed=0).fit(data).act_batch([[0, 0, 0, 1]] * 3000)
    >>> round(float(np.mean(samples == 2)), 1)
    0.7
    """

    def __init__(self, greedy: bool = False, seed: int | np.random.Generator | None = None):
        self.greedy = greedy
        self.seed = seed

    def fit(self, data: Dataset) -> ImitationPolicy:
        """Count ``N(s, a)`` on the expert's steps of ``data`` (explored ones left out); returns self."""
        _check_data(data)
        data = data.expert_steps()
        self.data_ = data
        self.space_ = data.space
        counts = data.action_counts
        self.cumulative_ = np.cumsum(counts, axis=1)
        self.greedy_actions_ = (
            np.argmax(counts, axis=1) if len(counts) else np.zeros(0, dtype=np.int64)
        )
        self.rng_ = as_rng(self.seed)
        return self

    def _state_model(self):
        return self.data_.model if hasattr(self, "data_") else None

    def covers(self, states) -> np.ndarray:
        """Whether states are in ``S_D``."""
        self._check_fitted("data_")
        return self.data_.contains(states)

    def act_ids(self, ids) -> np.ndarray:
        """Actions for flat ground ids (REQUEST outside ``S_D``)."""
        self._check_fitted("data_")
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full(ids.shape, REQUEST, dtype=np.int64)
        sd = self.data_.visited_ids
        if len(sd) == 0:
            return out
        pos = np.searchsorted(sd, ids).clip(max=len(sd) - 1)
        hit = sd[pos] == ids
        rows = pos[hit]
        if self.greedy:
            out[hit] = self.greedy_actions_[rows]
        else:
            cum = self.cumulative_[rows]
            u = self.rng_.random(len(rows)) * cum[:, -1]
            out[hit] = np.argmax(cum > u[:, None], axis=1)
        return out

    def act_batch(self, states) -> np.ndarray:
        self._check_fitted("data_")
        return self.act_ids(self.space_.encode(as_states(self.data_.model, states)))


class RecoAgent(BasePolicy):
    """Tabular RECO (Definition 3), and Dynamic RECO (Algorithm 1) with several abstractions.

    In a state of ``S_D`` it follows the imitation policy; elsewhere it follows
    the recovery policy of the coarsest abstraction (largest ``|S_bar|``; ties
    to the order given) whose recoverable set ``S_P`` contains the state; where
    none does, it returns :data:`REQUEST`.

    Parameters
    ----------
    model : FactoredModel or str
    data : Dataset, optional
        When given, the agent is fitted on construction.
    abstractions : sequence or {"declared", "safe"}, optional
        Declared abstraction names or variable lists; default (or
        ``"declared"``): every abstraction the model declares. One abstraction
        gives RECO, several give Dynamic RECO. ``"safe"``: Safe Dynamic RECO,
        the declared abstractions that the consistency check calls *safe* on
        the data it is fitted on (structurally, empirically, context and
        episode-end consistent; :func:`~factored_reco.consistency.check_abstractions`),
        coarsest first; when none is, the full state (every variable), which
        recovers nothing: imitation with requests. The two words take
        precedence over abstraction names; pass ``["safe"]`` for an
        abstraction called that.
    gamma : float
        Discount of the recovery MDPs (paper: 0.95).
    greedy : bool
        Greedy imitation policy instead of count-weighted sampling.
    seed : int, Generator or None
        Randomness of the imitation policy.
    method : {"auto", "bfs", "vi"}
        Recovery solver (see :meth:`RecoveryMDP.solve`).

    Attributes
    ----------
    solutions_ : list of RecoverySolution
        One per abstraction used, coarsest first.
    abstractions_ : list of tuple of str
        The abstractions used (with ``"safe"``: the safe ones, or the full state).
    imitation_ : ImitationPolicy
    checks_ : dict of str to AbstractionCheck
        With ``"safe"``: the check of every declared abstraction (why it is safe or not).
    fallback_ : bool
        With ``"safe"``: no declared abstraction is safe, so the agent uses the full state.

    Notes
    -----
    **Safe Dynamic RECO, the trade-off.** A model-consistent abstraction
    reaches the data from every state it calls recoverable (Definition 5),
    but only if nothing it drops decides where an episode ends: where a
    dropped variable is a parent of the failure end, the recovery MDP copies
    a move onto contexts where it ends the episode badly (a grid with holes:
    ``{row}`` copies "down from row r" onto the column whose cell below is a
    hole). ``"safe"`` recovers only with abstractions that cannot do that, so
    it recovers from fewer states (more requests, at most Imitation's), and
    never steers into an end the abstraction cannot see. With taxi's honest
    model (its only end, the dropoff, is the goal) every declared abstraction
    is safe and ``"safe"`` equals ``"declared"``.

    References
    ----------
    Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from
    Expert Demonstrations." ICAPS 2021.
    """

    #: Source code of a decision taken by the imitation policy.
    IMITATION = 0

    def __init__(
        self,
        model: FactoredModel | str,
        data: Dataset | None = None,
        abstractions: Sequence | None = None,
        gamma: float = 0.95,
        greedy: bool = False,
        seed: int | np.random.Generator | None = None,
        method: str = "auto",
    ):
        self.model = load_model(model)
        self.selection = "all"
        if isinstance(abstractions, str) and abstractions in SELECTIONS:
            self.selection = "safe" if abstractions == "safe" else "all"
            abstractions = None
        if abstractions is None:
            abstractions = list(self.model.abstractions)
            if not abstractions:
                raise ConfigError(
                    f"{self.model.source}: the model declares no abstractions; pass abstractions=[...]"
                )
        if isinstance(abstractions, str):
            abstractions = [abstractions]
        if len(abstractions) == 0:
            raise ConfigError("abstractions must name at least one abstraction")
        self.abstractions = [self.model.abstraction(a) for a in abstractions]
        self.gamma = gamma
        self.greedy = greedy
        self.seed = seed
        self.method = method
        if data is not None:
            self.fit(data)

    def _state_model(self):
        return self.model

    def fit(self, data: Dataset) -> RecoAgent:
        """Fit the imitation policy and solve one recovery MDP per abstraction.

        With ``abstractions="safe"``, first check every candidate on ``data``
        (:func:`~factored_reco.consistency.check_abstractions`) and keep the
        safe ones, reusing the recovery solutions the check solved.
        """
        _check_data(data)
        if self.selection == "safe":
            from factored_reco.consistency import check_abstractions

            self.checks_ = check_abstractions(
                self.model, data, self.abstractions, gamma=self.gamma, method=self.method
            )
            safe = [c for c in self.checks_.values() if c.safe]
            self.fallback_ = not safe
            if safe:
                used = [c.variables for c in safe]
                solutions = [c.solution for c in safe]
            else:
                used = [self.model.variable_names]
                solutions = [
                    RecoveryMDP.build(self.model, data, list(used[0])).solve(
                        self.gamma, method=self.method
                    )
                ]
        else:
            used = list(self.abstractions)
            solutions = [
                RecoveryMDP.build(self.model, data, a).solve(self.gamma, method=self.method)
                for a in used
            ]
        # coarsest first; Python's sort is stable, so ties keep the given order
        order = sorted(range(len(solutions)), key=lambda i: -solutions[i].mdp.n_abstract)
        self.solutions_: list[RecoverySolution] = [solutions[i] for i in order]
        self.abstractions_ = [tuple(used[i]) for i in order]
        self.imitation_ = ImitationPolicy(self.greedy, self.seed).fit(data)
        self.data_ = data
        return self

    @property
    def source_names(self) -> list[str]:
        """Name of each decision source: ``"imitation"``, then each abstraction (coarsest first)."""
        self._check_fitted("solutions_")
        return ["imitation"] + [s.mdp.name for s in self.solutions_]

    def decide_batch(self, states) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their sources for an ``(n, k)`` array of states.

        Returns
        -------
        actions : ndarray of int64
            Chosen actions, :data:`REQUEST` where the agent asks.
        sources : ndarray of int64
            ``0`` imitation, ``i + 1`` the recovery policy of ``solutions_[i]``,
            ``-1`` a request.
        """
        self._check_fitted("solutions_")
        states = as_states(self.model, states)
        ids = self.data_.space.encode(states)
        actions = self.imitation_.act_ids(ids)
        sources = np.where(actions != REQUEST, self.IMITATION, -1)
        todo = np.flatnonzero(actions == REQUEST)
        for i, sol in enumerate(self.solutions_):
            if len(todo) == 0:
                break
            acts = sol.policy(states[todo])
            ok = acts != REQUEST
            actions[todo[ok]] = acts[ok]
            sources[todo[ok]] = i + 1
            todo = todo[~ok]
        return actions, sources

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]

    def explain(self, state) -> str:
        """Why the agent acts as it does in ``state``, in words."""
        self._check_fitted("solutions_")
        states = as_states(self.model, state, single=True)
        _, sources = self.decide_batch(states)
        src = int(sources[0])
        if src == self.IMITATION:
            return "imitation (the state is in the data)"
        if src > 0:
            sol = self.solutions_[src - 1]
            d = int(sol.steps_to_data(states)[0])
            return f"recovery with {sol.mdp.name} ({d} step{'s' if d != 1 else ''} to the data)"
        if getattr(self, "fallback_", False):
            why = "; ".join(
                f"{name}: {c.verdict}" for name, c in getattr(self, "checks_", {}).items()
            )
            return (
                "request: not in the data; no declared abstraction is safe "
                f"({why}), so the agent recovers with the full state, which recovers nothing"
            )
        names = ", ".join(s.mdp.name for s in self.solutions_)
        return f"request: not in the data, and no abstraction ({names}) recovers from it"

    def __repr__(self) -> str:
        if self.selection == "safe":
            names = "safe"
        else:
            names = [self.model.abstraction_name(a) for a in self.abstractions]
        return f"{type(self).__name__}(model={self.model.name!r}, abstractions={names!r}, gamma={self.gamma})"


class DynamicReco(RecoAgent):
    """Dynamic RECO (Algorithm 1): :class:`RecoAgent` over several abstractions.

    Identical to :class:`RecoAgent`; the name says what the agent is when it is
    given more than one abstraction (default: all the model declares).
    """


class Supervisor:
    """Answers requests with an expert's action and counts the calls.

    Parameters
    ----------
    expert : Policy or callable
        Supplies the action for a state (``expert.act_batch`` or
        ``expert(states)`` over an ``(n, k)`` array).

    Attributes
    ----------
    calls : int
        Total number of requests answered.
    calls_per_episode : dict of int to int
        Requests per episode id.
    call_log : list of (episode, step)
        When each request came.
    """

    def __init__(self, expert):
        self.expert = expert
        self.reset()

    def reset(self) -> None:
        """Forget all counts."""
        self.calls = 0
        self.calls_per_episode: dict[int, int] = {}
        self.call_log: list[tuple[int, int]] = []

    def _expert_actions(self, states: np.ndarray) -> np.ndarray:
        if hasattr(self.expert, "act_batch"):
            return np.asarray(self.expert.act_batch(states), dtype=np.int64)
        return np.asarray(self.expert(states), dtype=np.int64)

    def answer_batch(self, states, episodes=None, steps=None) -> np.ndarray:
        """The expert's actions for requested states; counts one call per state."""
        states = _as_states(states)
        n = len(states)
        episodes = (
            np.zeros(n, dtype=np.int64) if episodes is None else np.broadcast_to(episodes, (n,))
        )
        steps = np.full(n, -1, dtype=np.int64) if steps is None else np.broadcast_to(steps, (n,))
        self.calls += n
        for e, t in zip(episodes.tolist(), steps.tolist()):
            self.calls_per_episode[e] = self.calls_per_episode.get(e, 0) + 1
            self.call_log.append((e, t))
        return self._expert_actions(states) if n else np.zeros(0, dtype=np.int64)

    def answer(self, state, episode: int = 0, step: int = -1) -> int:
        """The expert's action for one requested state."""
        return int(self.answer_batch(np.asarray(state)[None, :], [episode], [step])[0])


class SupervisedPolicy(BasePolicy):
    """An agent whose requests are answered by a :class:`Supervisor`; never returns REQUEST."""

    def __init__(self, agent: Policy, supervisor: Supervisor):
        self.agent = agent
        self.supervisor = supervisor

    def act_batch(self, states, episodes=None, steps=None) -> np.ndarray:
        states = _as_states(states)
        actions = np.asarray(self.agent.act_batch(states), dtype=np.int64).copy()
        ask = actions == REQUEST
        if ask.any():
            ep = None if episodes is None else np.broadcast_to(episodes, (len(states),))[ask]
            st = None if steps is None else np.broadcast_to(steps, (len(states),))[ask]
            actions[ask] = self.supervisor.answer_batch(states[ask], ep, st)
        return actions
