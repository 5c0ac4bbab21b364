"""RECO and Dynamic RECO (Definition 3, Algorithm 1): imitation in S_D, recovery in S_P, a request elsewhere.

A :class:`RecoAgent` fits one recovery MDP per candidate abstraction on its
data; with several it is Dynamic RECO (the largest abstraction whose
recoverable set holds the state acts), with ``abstractions="safe"`` Safe
Dynamic RECO (only the abstractions the consistency check calls safe).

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

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from factored_reco._validation import as_states
from factored_reco.agents.archive import read_agent, write_agent
from factored_reco.agents.imitation import ImitationPolicy, _check_data, _same_model_data
from factored_reco.base import REQUEST, BasePolicy
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import FactoredModel, load_model
from factored_reco.recovery.mdp import RecoveryMDP, RecoverySolution
from factored_reco.recovery.update import update_solution

__all__ = ["RecoAgent", "DynamicReco"]


#: The words ``RecoAgent(abstractions=...)`` accepts besides abstraction names.
SELECTIONS = ("declared", "safe")


def _given_solutions(solutions, gamma: float) -> dict:
    """``{variables: RecoverySolution}`` from what :meth:`RecoAgent.fit` accepts as ``solutions``."""
    if solutions is None:
        return {}
    checks = getattr(solutions, "checks", None)
    items = (checks or solutions).values() if checks is not None else None
    out = {}
    if items is None:
        if not hasattr(solutions, "items"):
            raise ConfigError(
                "solutions must be a ConsistencyReport or a mapping of abstractions to "
                f"recovery solutions; got {type(solutions).__name__}"
            )
        for key, sol in solutions.items():
            if hasattr(sol, "variables") and hasattr(sol, "solution"):  # an AbstractionCheck
                key, sol = tuple(sol.variables), sol.solution
            out[tuple(key)] = sol
    else:
        out = {tuple(c.variables): c.solution for c in items}
    return {k: s for k, s in out.items() if s is not None and float(s.gamma) == float(gamma)}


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
        failure-consistent; :func:`~factored_reco.consistency.check_abstractions`),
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
    only_safe : bool
        Keep only the given abstractions that are safe on the data (what
        ``abstractions="safe"`` does with the declared ones).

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
    dropped variable is a parent of the failure node, the recovery MDP copies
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

    _not_params = ("data",)

    def __init__(
        self,
        model: FactoredModel | str,
        data: Dataset | None = None,
        abstractions: Sequence | None = None,
        gamma: float = 0.95,
        greedy: bool = False,
        seed: int | np.random.Generator | None = None,
        method: str = "auto",
        only_safe: bool = False,
    ):
        # the parameters as given (get_params, clone); the model resolved and the
        # abstractions checked here, so that a bad one fails at construction
        self.model = load_model(model)
        self.abstractions = abstractions
        self.gamma = gamma
        self.greedy = greedy
        self.seed = seed
        self.method = method
        self.only_safe = only_safe
        self._selection, self._candidates = self._resolve(abstractions)
        if data is not None:  # the documented shortcut: RecoAgent(model, data) == .fit(data)
            self.fit(data)

    def _resolve(self, abstractions) -> tuple[str, list[tuple[str, ...]]]:
        """``("safe" or "all", the candidate abstractions' variables)`` of the parameters."""
        selection = "safe" if self.only_safe else "all"
        if isinstance(abstractions, str) and abstractions in SELECTIONS:
            if abstractions == "safe":
                selection = "safe"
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
        return selection, [self.model.abstraction(a) for a in abstractions]

    def _state_model(self):
        return self.model

    def fit(self, data: Dataset, solutions=None) -> RecoAgent:
        """Fit the imitation policy and solve one recovery MDP per abstraction.

        With ``abstractions="safe"``, first check every candidate on ``data``
        (:func:`~factored_reco.consistency.check_abstractions`) and keep the
        safe ones, reusing the recovery solutions the check solved.

        Parameters
        ----------
        data : Dataset
        solutions : ConsistencyReport, mapping, optional
            Recovery solutions already solved on this ``data`` with this
            agent's ``gamma`` and ``method``, used instead of solving again: a
            :class:`~factored_reco.consistency.ConsistencyReport` of ``data``
            (its checks' solutions), a mapping of names to
            :class:`~factored_reco.consistency.AbstractionCheck`, or a mapping
            of variable tuples (model order) to
            :class:`~factored_reco.recovery.mdp.RecoverySolution`. A solution with
            another ``gamma`` is not used.

        Examples
        --------
        >>> from factored_reco import check_consistency
        >>> from factored_reco.data.collection import collect
        >>> data = collect("taxi", 10, seed=0)
        >>> report = check_consistency("taxi", data, warn=False)
        >>> agent = RecoAgent("taxi", abstractions=["xy", "xyp"]).fit(data, solutions=report)
        >>> all(s is report[s.mdp.name].solution for s in agent.solutions_)  # solved once
        True
        """
        _check_data(data)
        # the parameters as they are now (set_params may have changed them since __init__)
        self._selection, self._candidates = self._resolve(self.abstractions)
        self.imitation_ = ImitationPolicy(self.greedy, self.seed).fit(data)
        self._solve(data, previous=None, given=_given_solutions(solutions, self.gamma))
        self.data_ = data
        return self

    def update(self, transitions: Dataset) -> RecoAgent:
        """Add transitions (a supervisor's answers) and refit only what they change; returns self.

        The result equals :meth:`fit` on the union of the data and
        ``transitions`` (same values, recoverable sets, policies and so the
        same requests; only the imitation policy's sampling randomness goes
        on where it was). Per recovery MDP, the update re-solves as little as
        it can (see :attr:`last_update_`):

        - ``"unchanged"``: the abstract data and the goal states are the same;
        - ``"columns"``: the abstract transition matrices are the same, so only
          the contexts (assignments of the dropped variables) that gained a
          state of the data are solved again, and the policy rows of abstract
          states whose tie-break order changed are recomputed;
        - ``"full"``: a new abstract transition or outcome; the MDP is solved
          again.

        With ``abstractions="safe"`` the abstractions are checked again on the
        union data (an answer can contradict one), with the recovery
        solutions updated as above.

        Parameters
        ----------
        transitions : Dataset
            Transitions of the same model, typically the supervisor's answers
            (``supervised`` flags set).

        Examples
        --------
        >>> from factored_reco import load_model, Dataset
        >>> model = load_model("taxi")
        >>> agent = RecoAgent(model, Dataset(model, states=[[0, 1, 2, 1]], actions=[0],
        ...                   next_states=[[1, 1, 2, 1]]), abstractions=["xy"], greedy=True)
        >>> agent.act([0, 0, 2, 1]) == REQUEST     # west of the data: xy saw no move from there
        True
        >>> answer = Dataset(model, states=[[0, 0, 2, 1]], actions=[2], next_states=[[0, 1, 2, 1]],
        ...                  supervised=[True])
        >>> agent.update(answer).act([0, 0, 2, 1]), agent.explain([0, 0, 2, 1])
        (2, 'imitation (the state is in the data)')
        >>> agent.last_update_["abstractions"]["xy"]["kind"]    # a new abstract transition
        'full'
        """

        self._check_fitted("solutions_")
        t0 = time.perf_counter()
        transitions = _same_model_data(self.data_, transitions)
        before = self.data_.n_visited
        if len(transitions):
            self.imitation_.update(transitions)
            data = self.imitation_.data_
            infos = self._solve(data, previous=self._previous_solutions())
            self.data_ = data
        else:
            same = {"kind": "unchanged", "reason": "", "columns": 0, "rows": 0, "seconds": 0.0}
            infos = {name: dict(same) for name in self.source_names[1:]}
        self.last_update_ = {
            "transitions": len(transitions),
            "new_states": self.data_.n_visited - before,
            "abstractions": infos,
            "seconds": time.perf_counter() - t0,
        }
        return self

    def _previous_solutions(self) -> dict:
        """Every solution the agent holds, by variables (the checked ones too, with ``"safe"``)."""
        out = {tuple(s.mdp.variables): s for s in self.solutions_}
        for c in getattr(self, "checks_", {}).values():
            out.setdefault(tuple(c.variables), c.solution)
        return out

    def _solve(self, data: Dataset, previous: dict | None, given: dict | None = None) -> dict:
        """Solve the recovery MDPs on ``data`` (updating ``previous`` solutions); returns update infos.

        ``given``: solutions already solved on ``data``, by variables (used as they are).
        """
        infos: dict[str, dict] = {}

        def solve(variables) -> RecoverySolution:
            key = tuple(self.model.abstraction(list(variables)))
            if given and key in given:
                return given[key]
            mdp = RecoveryMDP.build(self.model, data, list(variables))
            old = None if previous is None else previous.get(tuple(mdp.variables))
            if old is None:
                return mdp.solve(self.gamma, method=self.method)

            sol, info = update_solution(old, mdp, method=self.method)
            infos[mdp.name] = info
            return sol

        if self._selection == "safe":
            from factored_reco.consistency import check_abstractions

            given = {tuple(self.model.abstraction(a)): solve(a) for a in self._candidates}
            self.checks_ = check_abstractions(
                self.model,
                data,
                self._candidates,
                gamma=self.gamma,
                method=self.method,
                solutions=given,
            )
            safe = [c for c in self.checks_.values() if c.safe]
            self.fallback_ = not safe
            if safe:
                used = [c.variables for c in safe]
                solutions = [c.solution for c in safe]
            else:
                used = [self.model.variable_names]
                solutions = [solve(used[0])]
        else:
            used = list(self._candidates)
            solutions = [solve(a) for a in used]
        # coarsest first; Python's sort is stable, so ties keep the given order
        order = sorted(range(len(solutions)), key=lambda i: -solutions[i].mdp.n_abstract)
        self.solutions_: list[RecoverySolution] = [solutions[i] for i in order]
        self.abstractions_ = [tuple(used[i]) for i in order]
        return infos

    @property
    def source_names(self) -> list[str]:
        """Name of each decision source: ``"imitation"``, then each abstraction (coarsest first)."""
        self._check_fitted("solutions_")
        return ["imitation"] + [s.mdp.name for s in self.solutions_]

    def decide_batch(self, states, check_input: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their sources for an ``(n, k)`` array of states.

        ``check_input=False`` skips the validation of ``states`` (the caller
        checked them: an int64 ``(n, k)`` array of the model's domain).

        Returns
        -------
        actions : ndarray of int64
            Chosen actions, :data:`REQUEST` where the agent asks.
        sources : ndarray of int64
            ``0`` imitation, ``i + 1`` the recovery policy of ``solutions_[i]``,
            ``-1`` a request.
        """
        self._check_fitted("solutions_")
        if check_input:
            states = as_states(self.model, states)
        ids = self.data_.space.encode(states, check_input=False)
        actions = self.imitation_.act_ids(ids)
        sources = np.where(actions != REQUEST, self.IMITATION, -1)
        todo = np.flatnonzero(actions == REQUEST)
        for i, sol in enumerate(self.solutions_):
            if len(todo) == 0:
                break
            acts = sol.policy(states[todo], check_input=False)
            ok = acts != REQUEST
            actions[todo[ok]] = acts[ok]
            sources[todo[ok]] = i + 1
            todo = todo[~ok]
        return actions, sources

    def act_batch(self, states) -> np.ndarray:
        return self.decide_batch(states)[0]

    def _act_checked(self, states) -> np.ndarray:
        return self.decide_batch(states, check_input=False)[0]

    @property
    def stochastic(self) -> bool:
        """Whether ``act`` samples (the count-weighted imitation policy on ``S_D``)."""
        return not self.greedy

    def action_probabilities(self, states) -> np.ndarray:
        """Definition 3's distribution: ``(n, n_actions + 1)``, the last column REQUEST.

        On ``S_D`` the imitation policy's ``N(s, a) / N(s)``; elsewhere all on
        the recovery action of the coarsest abstraction whose ``S_P`` holds
        the state; where none does, all on REQUEST.

        Examples
        --------
        >>> from factored_reco import Dataset
        >>> data = Dataset("taxi", states=[[0, 1, 2, 1]] * 2, actions=[0, 1],
        ...                next_states=[[1, 1, 2, 1], [0, 1, 2, 1]])
        >>> agent = RecoAgent("taxi", data, abstractions=["xy"])
        >>> agent.action_probabilities([[0, 1, 2, 1], [0, 0, 2, 1], [4, 4, 2, 1]])
        array([[0.5, 0.5, 0. , 0. , 0. , 0. , 0. ],
               [0. , 0. , 1. , 0. , 0. , 0. , 0. ],
               [0. , 0. , 0. , 0. , 0. , 0. , 1. ]])
        """
        self._check_fitted("solutions_")
        states = as_states(self.model, states)
        probs = self.imitation_.probabilities_ids(
            self.data_.space.encode(states, check_input=False)
        )
        todo = np.flatnonzero(probs[:, REQUEST] == 1.0)
        for sol in self.solutions_:
            if len(todo) == 0:
                break
            acts = sol.policy(states[todo], check_input=False)
            ok = acts != REQUEST
            rows = todo[ok]
            probs[rows] = 0.0
            probs[rows, acts[ok]] = 1.0
            todo = todo[~ok]
        return probs

    def save(self, path) -> Path:
        """Write the fitted agent (data, imitation, every recovery solution, random state); returns the path.

        The one file format of :mod:`factored_reco.data.archive` (``.npz``, no
        pickle); :meth:`load` gives an agent that acts as this one would from
        now on.

        Examples
        --------
        >>> import tempfile
        >>> from factored_reco import Dataset
        >>> data = Dataset("taxi", states=[[0, 1, 2, 1]], actions=[0], next_states=[[1, 1, 2, 1]])
        >>> agent = DynamicReco("taxi", data, seed=0)
        >>> again = RecoAgent.load(agent.save(tempfile.mkdtemp() + "/agent.npz"), "taxi")
        >>> type(again).__name__, again.act([0, 0, 2, 1]) == agent.act([0, 0, 2, 1])
        ('DynamicReco', True)
        """
        self._check_fitted("solutions_")
        return write_agent(self, path, "reco_agent")

    @classmethod
    def load(cls, path, model) -> RecoAgent:
        """Read an agent :meth:`save` wrote (a RecoAgent or DynamicReco, as saved), for ``model``."""
        return read_agent(path, model, AGENT_CLASSES, ("reco_agent",), f"{cls.__name__}.load")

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
        tried = []
        for sol in self.solutions_:
            sb = int(sol.mdp.index.abstract_ids(states)[0])
            seen = bool(np.any(sol.mdp.abstract.states == sb))
            shown = self.model.format_state(states[0][sol.mdp.index.keep], sol.mdp.variables)
            why = (
                "seen in the data, but no recovery path leads back to it"
                if seen
                else "never seen in the data"
            )
            tried.append(f"{sol.mdp.name} ({shown}: {why})")
        text = "request: not in the data; no abstraction recovers from it: " + "; ".join(tried)
        unsafe = [c for c in getattr(self, "checks_", {}).values() if not c.safe]
        if unsafe:
            text += "; not used, not safe: " + "; ".join(f"{c.name} ({c.verdict})" for c in unsafe)
        return text

    def __repr__(self) -> str:
        if self._selection == "safe" and [*self._candidates] == [*self.model.abstractions.values()]:
            names = "safe"
        elif self._selection == "safe":
            names = "safe: " + ", ".join(self.model.abstraction_name(a) for a in self._candidates)
        else:
            names = [self.model.abstraction_name(a) for a in self._candidates]
        return f"{type(self).__name__}(model={self.model.name!r}, abstractions={names!r}, gamma={self.gamma})"


class DynamicReco(RecoAgent):
    """Dynamic RECO (Algorithm 1): :class:`RecoAgent` over several abstractions.

    Identical to :class:`RecoAgent` (same parameters, same behaviour, saved
    and loaded under its own name); the name says what the agent is when it
    is given more than one abstraction (default: all the model declares).

    Examples
    --------
    >>> from factored_reco import Dataset
    >>> data = Dataset("taxi", states=[[0, 1, 2, 1]], actions=[0], next_states=[[1, 1, 2, 1]])
    >>> agent = DynamicReco("taxi", data, greedy=True)
    >>> agent.source_names             # imitation, then the declared abstractions, coarsest first
    ['imitation', 'xyp', 'xy', 'y']
    >>> isinstance(agent, RecoAgent)
    True
    """


#: The classes a saved tabular agent file builds (:mod:`factored_reco.agents.archive`).
AGENT_CLASSES = {
    "ImitationPolicy": ImitationPolicy,
    "RecoAgent": RecoAgent,
    "DynamicReco": DynamicReco,
    "RecoveryMDP": RecoveryMDP,
    "RecoverySolution": RecoverySolution,
}
