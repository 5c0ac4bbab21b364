"""Recovery MDPs of tabular RECO (Definition 1 of the paper).

The recovery MDP of an abstraction ``mu`` has the ground states plus a sink
``z``. States of ``S_D`` earn 1 and move to ``z``; elsewhere an action seen
from ``mu(s)`` in the data moves the abstracted variables as the abstract data
says (maximum likelihood, pooled over ground states) and leaves every other
variable as it is; an unseen ``(mu(s), a)`` leads to ``z``, and so does a
transition that is a failure in the data (a hole, a cliff: absorbing with
value 0, so recovery never plans through a hazard; docs/model-format.md,
"Failures").

Because the non-abstracted variables never change, the ground MDP is one copy
of the abstract MDP per *context* (assignment of the other variables), the
copies differing only in their goal states. :class:`RecoveryMDP` therefore
keeps one sparse abstract matrix per action and a goal matrix
``G[s_bar, context]``; :meth:`RecoveryMDP.solve` finds the values of every
ground state at once, as a matrix ``V[s_bar, context]``, by exact reverse BFS
(deterministic abstract data: ``V = gamma ** d``) or sparse value iteration
(stochastic data). The ground transition matrix is never built.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> # two expert steps, in two contexts (passenger at R, and at Y; destination G)
>>> data = Dataset(model, states=[[0, 0, 0, 1], [0, 1, 2, 1]], actions=[2, 0],
...                next_states=[[0, 1, 0, 1], [1, 1, 2, 1]])
>>> mdp = RecoveryMDP.build(model, data, "xy")
>>> mdp.deterministic, mdp.n_abstract, mdp.n_context
(True, 25, 20)
>>> sol = mdp.solve(gamma=0.95)
>>> # (0, 0, Y, G) is not in the data, but "east" was seen from (y=0, x=0): it
>>> # moves the taxi to (0, 1) and keeps the passenger at Y: a state of S_D
>>> state = [[0, 0, 2, 1]]
>>> sol.value(state), sol.policy(state), sol.recoverable(state)
(array([0.95]), array([2]), array([ True]))
>>> sol.value([[4, 4, 2, 1]]), sol.recoverable([[4, 4, 2, 1]])   # no way back
(array([0.]), array([False]))
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from factored_reco._memory import available_memory, format_bytes
from factored_reco._unique import unique
from factored_reco._validation import (
    MAX_ITER,
    as_states,
    check_open_unit,
    check_positive_float,
    check_positive_int,
)
from factored_reco.base import REQUEST
from factored_reco.data.abstract import AbstractData
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_steps
from factored_reco.exceptions import CapacityError, ConfigError, ConvergenceWarning, ParameterError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model
from factored_reco.recovery.solution_io import read_solution, write_solution
from factored_reco.recovery.solve import (
    _deterministic_recovery,
    _deterministic_successors,
    _stochastic_recovery,
)
from factored_reco.solvers import values_from_distances

__all__ = ["RecoveryMDP", "RecoverySolution", "REQUEST"]


def always_ending(model: FactoredModel) -> list[int]:
    """Indices of the actions the model declares to always end the episode (``terminal = "always"``).

    A recovery MDP never follows them: such a step ends the episode (a move
    to the sink), so they are never recovery-relevant.

    Examples
    --------
    >>> always_ending(load_model("taxi"))
    []
    """
    if model.dbn is None:
        return []
    return [model.action_index(a) for a in model.dbn.always_ending()]


def relevant_actions_of(abstract: AbstractData, exclude=()) -> list[int]:
    """Recovery-relevant actions (Definition 4) of abstract data: those that change ``s_bar``.

    A transition that is a failure is a move to the sink in the recovery MDP
    (moves to ``z`` are ignored), so it makes no action relevant.
    :meth:`RecoveryMDP.relevant_actions` without building the MDP (from
    ``Dataset.expert_steps().abstract(...)`` with ``exclude`` the model's
    :func:`always_ending` actions, it is the same list).

    Examples
    --------
    >>> from factored_reco.data.collection import collect
    >>> data = collect("taxi", 5, seed=0)
    >>> relevant_actions_of(data.abstract("xy")) == RecoveryMDP.build("taxi", data, "xy").relevant_actions()
    True
    """
    moved = abstract.states != abstract.next_states
    if abstract.failed is not None:
        moved &= ~abstract.failed
    return sorted(set(unique(abstract.actions[moved]).tolist()) - set(exclude))


class RecoveryMDP:
    """The recovery MDP of one abstraction, held in abstract form.

    Build it with :meth:`build`.

    Attributes
    ----------
    model : FactoredModel
    variables : tuple of str
        The abstraction.
    abstract : AbstractData
        The abstract data set ``D_bar``.
    transitions : list of scipy.sparse.csr_matrix
        ``transitions[a][s_bar, s_bar']`` = MLE ``N(s_bar, a, s_bar') / N(s_bar, a)``
        over the transitions that are not failures; a transition that is a
        failure in the data leads to ``z`` (absorbing, value 0), so a row sums
        to less than one where some of its transitions failed, and is a row of
        zeros where ``(s_bar, a)`` was never seen or always failed (the move to ``z``).
    goal : ndarray of bool, shape (n_abstract, n_context)
        ``S_D`` in the ``(s_bar, context)`` layout.
    deterministic : bool
        Whether every seen ``(s_bar, a)`` had a single outcome (one ``s_bar'``,
        or a failure every time).
    expert_counts : ndarray of int64, shape (n_abstract, n_actions)
        ``N(s_bar, a)``: how often the expert took each action from each
        abstract state (used to break ties between recovery actions).
    """

    def __init__(
        self,
        model: FactoredModel,
        abstract: AbstractData,
        goal: np.ndarray,
        transitions,
        deterministic: bool,
    ):
        self.model = model
        self.abstract = abstract
        self.variables = abstract.variables
        self.index = abstract.index
        self.goal = goal
        self._transitions = transitions
        self._moves = None  # (s_bar, a, s_bar', prob) of build: transitions made on first use
        self.deterministic = deterministic
        # N(s_bar, a) by one bincount (abstract.action_counts() without np.add.at)
        n_act = abstract.n_actions
        self.expert_counts = np.bincount(
            abstract.states * n_act + abstract.actions, minlength=abstract.n_abstract * n_act
        ).reshape(abstract.n_abstract, n_act)

    @classmethod
    def build(cls, model: FactoredModel | str, data: Dataset, abstraction) -> RecoveryMDP:
        """Build the recovery MDP of ``abstraction`` from expert data.

        Parameters
        ----------
        model : FactoredModel or str
        data : Dataset
            Expert transitions of the same model.
        abstraction : str or list of str
            A declared abstraction name, or the variables to keep.

        Raises
        ------
        DatasetError
            The data belongs to another model.
        AbstractionError
            Unknown abstraction or variables.
        """
        model = load_model(model)
        if not isinstance(data, Dataset):
            raise ParameterError(
                f"data must be a Dataset (Dataset.load(path, model) reads a file); got "
                f"{type(data).__name__}"
            )
        require_same_model(
            data.model, model, where=data.source, fix="load it with Dataset.load(path, model)"
        )
        model.require_discrete("RecoveryMDP.build")
        _check_capacity(model, model.abstraction(abstraction))
        # failures by the one definition, judged on the whole data (explored steps too)
        failed = failure_steps(data)
        if data.explored is not None:
            failed = failed[~data.explored]
        data = data.expert_steps()  # explored steps are dynamics, not the expert's D
        abstract = dataclasses.replace(
            data.abstract(abstraction), failed=failed if failed.any() else None
        )
        n = abstract.n_abstract
        # an action that always ends the episode moves to z: no transitions, never relevant
        ends = always_ending(model)
        *moves, deterministic = abstract.recovery_transitions(exclude=ends)
        goal = np.zeros((n, abstract.index.n_context), dtype=bool)
        sd = data.visited_ids
        sb, ctx = abstract.index.split_ids(sd)
        goal[sb, ctx] = True
        mdp = cls(model, abstract, goal, None, deterministic)
        mdp._moves = tuple(moves)
        return mdp

    @property
    def transitions(self) -> list:
        """One CSR matrix per action (see the class attributes; made on first access)."""
        if self._transitions is None:
            self._transitions = _matrices_of(self._moves, self.n_abstract, self.model.n_actions)
        return self._transitions

    def _successors(self) -> np.ndarray:
        """``succ[a, s_bar]``: the one successor of deterministic data; ``n_abstract`` when none or a self-loop."""
        n = self.n_abstract
        if self._moves is None:
            return _deterministic_successors(self.transitions, n)
        s, a, s2, _ = self._moves
        succ = np.full((self.model.n_actions, n), n, dtype=np.int32)
        succ[a, s] = np.where(s2 == s, n, s2)
        return succ

    @property
    def n_abstract(self) -> int:
        """``|S_bar|``."""
        return self.index.n_abstract

    @property
    def n_context(self) -> int:
        """Number of assignments of the non-abstracted variables."""
        return self.index.n_context

    @property
    def name(self) -> str:
        """The abstraction's declared name, or its variables joined by '+'."""
        return self.model.abstraction_name(self.variables)

    def relevant_actions(self) -> list[int]:
        """Recovery-relevant actions (Definition 4): those that change ``s_bar`` in ``D_bar``.

        An action the model declares to always end the episode is never one.
        """
        return relevant_actions_of(self.abstract, always_ending(self.model))

    def action_priority(self) -> np.ndarray:
        """Per abstract state, actions from most to least taken by the expert (ties: lowest index)."""
        return np.argsort(-self.expert_counts, axis=1, kind="stable")

    def solve(
        self,
        gamma: float = 0.95,
        *,
        method: str = "auto",
        tol: float = 1e-12,
        max_iter: int = 100_000,
    ) -> RecoverySolution:
        """Solve the recovery MDP for every ground state.

        Parameters
        ----------
        gamma : float
            Discount ``gamma_O``, ``0 < gamma < 1`` (paper: 0.95).
        method : {"auto", "bfs", "vi"}
            ``"bfs"``: exact reverse BFS, ``V = gamma ** d`` (deterministic data
            only); ``"vi"``: sparse value iteration; ``"auto"`` picks ``"bfs"``
            when the abstract data is deterministic.
        tol : float
            Value iteration stops when the values are within ``tol`` of the
            fixed point.
        max_iter : int
            Cap on value-iteration sweeps (at least 1). When it is reached before
        convergence, a :class:`~factored_reco.exceptions.ConvergenceWarning`
        is issued and the solution's ``converged`` is False.

        Returns
        -------
        RecoverySolution

        Raises
        ------
        ParameterError
            ``gamma`` not a number in (0, 1), ``tol`` not a finite number > 0,
            ``max_iter`` not an integer >= 1 (integral floats such as ``2.0`` are
            accepted), or an unknown ``method``.
        """
        gamma = check_open_unit("gamma", gamma)
        tol = check_positive_float("tol", tol)
        max_iter = check_positive_int("max_iter", max_iter, maximum=MAX_ITER)
        if not isinstance(method, str) or method not in ("auto", "bfs", "vi"):
            raise ConfigError(f"method must be one of auto, bfs, vi; got {method!r}")
        if method == "bfs" and not self.deterministic:
            raise ConfigError(
                f"method 'bfs' needs deterministic abstract data, but abstraction {self.name!r} saw several "
                "outcomes for some (s_bar, a); use method 'vi' or 'auto'"
            )
        use_bfs = method == "bfs" or (method == "auto" and self.deterministic)
        priority = self.action_priority()
        dtype = np.int8 if self.model.n_actions < 127 else np.int32
        iterations, residual, converged = 0, 0.0, True
        if use_bfs:
            # exact: one bit-parallel reverse BFS gives d, V = gamma ** d and, per pair,
            # the most preferred action that reaches a state one step closer to S_D
            distance, policy = _deterministic_recovery(
                None, self.goal, priority, dtype, succ=self._successors()
            )
            values = None  # gamma ** d, computed on first access
        else:
            # exact reachability first, then value iteration on the rows that can reach
            # S_D; where the values are too small to rank the actions (value iteration is
            # accurate to tol), or the greedy action cannot reach S_D, move one step closer
            values, distance, policy, iterations, residual = _stochastic_recovery(
                self.transitions, self.goal, priority, gamma, tol, max_iter, dtype
            )
            converged = iterations < max_iter
            if not converged:
                warnings.warn(
                    ConvergenceWarning(
                        f"recovery MDP {self.name!r}: value iteration stopped at max_iter="
                        f"{max_iter} sweeps before converging (last change {residual:.3g}, "
                        f"tol {tol:g}); the values are lower bounds: raise max_iter"
                    ),
                    stacklevel=2,
                )
        return RecoverySolution(
            mdp=self,
            gamma=gamma,
            values=values,
            distance=distance,
            policy_table=policy,
            method="bfs" if use_bfs else "vi",
            iterations=iterations,
            residual=residual,
            converged=converged,
        )

    def __repr__(self) -> str:
        return (
            f"RecoveryMDP(abstraction={list(self.variables)}, abstract_states={self.n_abstract}, "
            f"contexts={self.n_context}, deterministic={self.deterministic})"
        )


@dataclass(eq=False)
class RecoverySolution:
    """Values, recovery policy and recoverable set over all ground states.

    Arrays are in the ``(s_bar, context)`` layout of the MDP's
    :class:`~factored_reco.model.space.AbstractionIndex`; the query methods take
    ground states as ``(n, k)`` value-index arrays.

    Attributes
    ----------
    values : ndarray of float64, shape (n_abstract, n_context)
        ``V`` of the recovery MDP: 1 on ``S_D``, 0 where ``S_D`` cannot be reached.
        Kept in float64: float32 would round ``gamma ** d`` by up to 6e-8,
        above the 1e-9 agreement with a ground-matrix solver that is promised
        (deterministic data: exactly ``numpy.power(gamma, d)``). A BFS
        solution computes it from ``distance`` on first access (and keeps
        it): the agents only need ``distance`` and ``policy_table``, so an
        unread value matrix costs neither time nor memory.
    distance : ndarray of int32
        Fewest steps to ``S_D`` over transitions of positive probability
        (0 on ``S_D``, -1 where unreachable); exact (integer reverse BFS).
    policy_table : ndarray of int8 (int32 for 127 actions or more)
        ``pi_O`` on ``S_P``, :data:`REQUEST` elsewhere (including ``S_D``, where
        RECO follows the imitation policy instead).
    method : str
        ``"bfs"`` or ``"vi"``.
    iterations : int
        Value-iteration sweeps (0 for BFS).
    residual : float
        Last sweep's sup-norm change (0 for BFS).
    converged : bool
        False when value iteration stopped at ``max_iter`` (a
        :class:`~factored_reco.exceptions.ConvergenceWarning` was issued).
    """

    mdp: RecoveryMDP
    gamma: float
    values: np.ndarray
    distance: np.ndarray
    policy_table: np.ndarray
    method: str
    iterations: int = 0
    residual: float = 0.0
    converged: bool = True
    _flat_cache: dict = field(default_factory=dict, repr=False)

    def _flat(self, states, check_input: bool) -> np.ndarray:
        if check_input:
            states = as_states(self.mdp.model, states)
        a, c = self.mdp.index.split(states)
        return a * self.mdp.n_context + c

    # ``check_input=False`` (as scikit-learn's ``predict``): the caller validated the
    # states (an int64 (n, k) array of the model's domain), as the agents do once per call.
    def value(self, states, check_input: bool = True) -> np.ndarray:
        """Recovery values of ground states (``(n, k)`` value indices)."""
        return self.values.ravel()[self._flat(states, check_input)]

    def policy(self, states, check_input: bool = True) -> np.ndarray:
        """``pi_O`` of ground states; :data:`REQUEST` outside ``S_P``."""
        return self.policy_table.ravel()[self._flat(states, check_input)].astype(np.int64)

    def recoverable(self, states, check_input: bool = True) -> np.ndarray:
        """Whether ground states are in ``S_P`` (not in ``S_D``, ``S_D`` reachable)."""
        return self.distance.ravel()[self._flat(states, check_input)] > 0

    def steps_to_data(self, states, check_input: bool = True) -> np.ndarray:
        """Fewest recovery steps to ``S_D`` (0 on ``S_D``, -1 when unreachable)."""
        return self.distance.ravel()[self._flat(states, check_input)].astype(np.int64)

    @property
    def recoverable_mask(self) -> np.ndarray:
        """``S_P`` as a boolean ``(n_abstract, n_context)`` matrix."""
        return self.distance > 0

    @property
    def n_recoverable(self) -> int:
        """``|S_P|``."""
        return int(np.count_nonzero(self.distance > 0))

    @property
    def n_unrecoverable(self) -> int:
        """Ground states neither in ``S_D`` nor in ``S_P``."""
        return int(np.count_nonzero(self.distance < 0))

    def by_ground_id(self, table: str = "values") -> np.ndarray:
        """A table (``values``, ``distance`` or ``policy_table``) reindexed by flat ground id."""
        arr = getattr(self, table)
        out = np.empty(self.mdp.index.space.n, dtype=arr.dtype)
        out[self.mdp.index.ground_id_matrix().ravel()] = arr.ravel()
        return out

    # ------------------------------------------------------------ persistence
    def save(self, path) -> Path:
        """Write the solution and its MDP to one archive (``.npz``, no pickle); returns the path.

        The one file format of :mod:`factored_reco.data.archive`; :meth:`load`
        rebuilds the same solution and its :class:`RecoveryMDP`.

        Examples
        --------
        >>> import tempfile
        >>> from factored_reco import Dataset
        >>> data = Dataset("taxi", states=[[0, 1, 2, 1]], actions=[0], next_states=[[1, 1, 2, 1]])
        >>> sol = RecoveryMDP.build("taxi", data, "xy").solve(0.95)
        >>> path = sol.save(tempfile.mkdtemp() + "/xy.npz")
        >>> bool((RecoverySolution.load(path, "taxi").values == sol.values).all())
        True
        """
        return write_solution(self, path)

    @classmethod
    def load(cls, path, model, *, _loader: str = "RecoverySolution.load") -> RecoverySolution:
        """Read a solution :meth:`save` wrote, for ``model`` (its content hash must match).

        Every array is checked against the model, the solution against its own
        MDP, and the content against its checksum.

        Raises
        ------
        PersistenceError
            Not such a file, another kind or model, or a broken invariant.
        """
        return read_solution(path, model, (RecoveryMDP, cls), loader=_loader)

    def __repr__(self) -> str:
        return (
            f"RecoverySolution(abstraction={list(self.mdp.variables)}, method={self.method!r}, "
            f"recoverable={self.n_recoverable}, unrecoverable={self.n_unrecoverable})"
        )


#: Bytes per ground state of a solved recovery MDP: values (float64), distances
#: (int32 at most), policy (int8), goal (bool), and the solvers' working arrays
#: (about two more value-sized arrays).
BYTES_PER_GROUND_STATE = 8 + 4 + 1 + 1 + 16
#: Bytes per (abstract state, action) pair: the counts N(s_bar, a) and their totals,
#: the expert's action priority and the deterministic successor table.
BYTES_PER_ABSTRACT_ACTION = 8 + 8 + 8 + 8 + 4


def _matrices_of(moves, n: int, n_actions: int) -> list:
    """One CSR matrix per action of the recovery MDP (failures absorbing), from its moves.

    ``moves`` is ``(s_bar, a, s_bar', prob)`` of :meth:`AbstractData.recovery_transitions`
    (sorted by action); ``transitions[a][s_bar, s_bar']`` is its probability. A
    row sums to less than one where some of its transitions were failures (the
    rest is the move to the value-0 sink), and is all zeros where ``(s_bar,
    a)`` was never seen or always failed (and for the actions declared to
    always end the episode, left out of the moves).
    """
    s, a, s2, prob = moves
    # sorted by action: one slice per action (O(T + A), not O(T * A)), and one shared
    # empty matrix for every action the data never took (or whose moves all failed)
    bounds = np.searchsorted(a, np.arange(n_actions + 1))
    empty = sp.csr_matrix((n, n), dtype=np.float64)
    transitions = []
    s2 = s2.astype(np.int32 if n < 2**31 else np.int64, copy=False)
    for act in range(n_actions):
        lo, hi = bounds[act], bounds[act + 1]
        if lo == hi:
            transitions.append(empty)
            continue
        # sorted by (s_bar, s_bar') within the action: the CSR arrays directly
        indptr = np.zeros(n + 1, dtype=s2.dtype)
        np.cumsum(np.bincount(s[lo:hi], minlength=n), out=indptr[1:])
        transitions.append(sp.csr_matrix((prob[lo:hi], s2[lo:hi], indptr), shape=(n, n)))
    return transitions


#: Tables at most this big are not checked against the available memory (reading it costs
#: more than solving a small MDP; a process that cannot allocate 16 MiB fails anyway).
_ALWAYS_FITS = 16 * 2**20


def _check_capacity(model: FactoredModel, variables: tuple[str, ...]) -> None:
    """Refuse, before allocating, a recovery MDP whose ``(s_bar, context)`` tables do not fit."""

    n_states = model.n_states
    n_abstract = model.abstract_size(list(variables))
    per_action = n_abstract * model.n_actions * BYTES_PER_ABSTRACT_ACTION
    need = n_states * BYTES_PER_GROUND_STATE + per_action
    if need <= _ALWAYS_FITS:
        return
    room = available_memory()
    if room is None or need <= room:
        return
    name = model.abstraction_name(variables)
    if per_action > room // 2:
        raise CapacityError(
            f"{model.source}: the recovery MDP of {name!r} has {n_abstract} abstract states x "
            f"{model.n_actions} actions, about {format_bytes(per_action)} of tables "
            f"({BYTES_PER_ABSTRACT_ACTION} bytes each) beside {format_bytes(need - per_action)} "
            f"for the {n_states} ground states, but {format_bytes(room)} of memory is available; "
            "use an abstraction that keeps fewer variables, a model with fewer actions or "
            "smaller domains, or a machine with more memory"
        )
    fits = room // BYTES_PER_GROUND_STATE
    raise CapacityError(
        f"{model.source}: the recovery MDP of {name!r} holds a value per "
        f"ground state: {n_abstract} abstract states x {n_states // n_abstract} contexts = "
        f"{n_states} states, about {format_bytes(need)} ({BYTES_PER_GROUND_STATE} bytes each), "
        f"but {format_bytes(room)} of memory is available (room for about {fits} states); "
        "every abstraction of this model needs as much (a value per ground state): use a model "
        "with smaller domains, or a machine with more memory"
    )


def _solution_values(self: RecoverySolution) -> np.ndarray:
    values = self.__dict__.get("_values")
    if values is None:
        values = self.__dict__["_values"] = values_from_distances(self.distance, self.gamma)
    return values


def _set_solution_values(self: RecoverySolution, values) -> None:
    self.__dict__["_values"] = None if values is None else np.asarray(values)


# `values` stays a dataclass field (constructor argument) and reads through this property:
# None means "gamma ** distance", computed on first access
RecoverySolution.values = property(
    _solution_values, _set_solution_values, doc="Recovery values ``V`` (see the class attributes)."
)
