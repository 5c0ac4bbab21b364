"""Factored Batch RL: fit the declared DBN's parameters on the data, then plan on them.

The paper's upper baseline (Ponnambalam et al. 2021, after Simão and Spaan
2019): the structure of the dynamics is known (the model's DBN), its
parameters are not. :class:`FactoredBatchRL` fits, for every action ``a``,

- every next-state CPD ``P(v' | pa_a(v), a)`` (parents from
  ``model.dbn.parents(v, a)``),
- the reward node: a discrete variable over the distinct rewards seen in the
  data, with parents ``model.dbn.reward_parents()``; the planner uses its
  expectation ``E[r | pa_r, a]`` (for maximum likelihood, the mean reward of
  the transitions with that parent configuration),
- the terminal node ``P(terminated | pa_d, a)``, parents
  ``model.dbn.terminal_parents()`` (an action declared ``terminal = "always"``
  ends the episode with probability 1, whatever the data),

(for the reward and terminal nodes, the parents the node has under some
action, so one parent set serves every action; the action is a parent too),

either with pgmpy's estimators or with an equivalent vectorized count, builds
the ground MDP (``P(s' | s, a) = prod_v P(v' | pa_a(v), a)``, times the
probability of not terminating), and solves it with the project's sparse
value iteration. Nothing is specific to a domain: the tables follow from the
DBN alone.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1], [0, 1, 0, 1]], actions=[2, 2],
...                next_states=[[0, 1, 0, 1], [0, 2, 0, 1]], rewards=[-1.0, 20.0])
>>> fbrl = FactoredBatchRL(model).fit(data)
>>> fbrl.cpds_["east"]["x"].shape            # x' | (y, x) under east: 25 configurations
(25, 5)
>>> fbrl.cpds_["east"]["x"][0]               # seen once: (y=0, x=0) -> x' = 1
array([0., 1., 0., 0., 0.])
>>> sid = int(fbrl.space_.encode([0, 0, 0, 1]))
>>> fbrl.unseen_[:, sid]                     # only east's parent configurations were all seen
array([ True,  True, False,  True,  True,  True])
>>> fbrl.act([0, 0, 0, 1])                   # east, towards the reward of 20
2
>>> float(fbrl.rewards_[0, sid])             # unseen: r_min = -1 forever, -1 / (1 - 0.99)
-100.0
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from factored_reco._validation import PLANNING_DISCOUNT, _is_number, as_states
from factored_reco.base import BasePolicy
from factored_reco.baselines._fbrl_structure import (
    _count,
    _cpd_views,
    _normalize,
    _Structure,
    _structure,
)
from factored_reco.baselines._pgmpy_tables import _fresh, _pgmpy_table, _tabular_cpd
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError, ParameterError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model
from factored_reco.recovery import _jit
from factored_reco.solvers import (
    ValueIterationResult,
    _stacked_greedy,
    _stacked_iteration,
    evaluate_policy,
)

__all__ = ["FactoredBatchRL", "UNSEEN_MODES", "ESTIMATORS", "MAX_TRANSITION_ENTRIES"]

#: Allowed values of ``unseen``.
UNSEEN_MODES = ("pessimistic", "prior")
#: Allowed values of ``estimator``.
ESTIMATORS = ("counts", "pgmpy")
#: Largest number of nonzero entries, over all actions, of the ground transition
#: matrices :class:`FactoredBatchRL` builds (about 0.3 GB while building).
MAX_TRANSITION_ENTRIES = 20_000_000


# ------------------------------------------------------------------------ policy
class FactoredBatchRL(BasePolicy):
    """The Factored Batch RL baseline: DBN parameters fitted on the data, then planned on.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model; its DBN (``model.dbn``) gives the parents of every
        next-state variable under every action, and of the reward and
        terminal nodes.
    gamma : float
        Discount of the planning problem, ``0 <= gamma < 1`` (0.99, as the
        expert's, makes the shortest successful route optimal in taxi).
    unseen : {"pessimistic", "prior"}
        How parent configurations never seen in the data are treated (see
        Notes).
    prior : float
        Dirichlet pseudo-count per value of every node, used with
        ``unseen="prior"`` (pgmpy: ``DiscreteBayesianEstimator(prior_type=
        "dirichlet", pseudo_counts=prior)``); must be > 0 there.
    estimator : {"counts", "pgmpy"}
        ``"counts"``: vectorized counting (fast; the default, for sweeps).
        ``"pgmpy"``: pgmpy's ``pgmpy.parameter_estimator.DiscreteMLE`` (with
        ``unseen="pessimistic"``) or ``DiscreteBayesianEstimator`` (with
        ``unseen="prior"``), ``state_names`` always given, one Bayesian
        network per action. Both give the same CPDs (tested to 1e-12).
    tol : float
        Value-iteration tolerance on the values.

    Attributes
    ----------
    cpds_ : dict of str to dict of str to ndarray
        ``cpds_[action][variable][c, x] = P(v' = x | parents in configuration c, a)``,
        shape ``(n_parent_configs, |v|)``. Configurations are numbered in
        mixed radix over the parents in model order (first most significant).
        A configuration never seen is uniform (pgmpy's maximum-likelihood
        convention) unless a prior smooths it.
    reward_values_ : ndarray (K,)
        Distinct rewards of the data: the states of the reward node.
    reward_cpds_ : dict of str to ndarray (n_reward_configs, K)
        ``P(r | reward parents, a)``.
    reward_ : ndarray (A, n_reward_configs)
        Expected reward ``E[r | reward parents, a]`` under ``reward_cpds_``.
    terminal_cpds_ : dict of str to ndarray (n_terminal_configs, 2)
        ``P(terminated | terminal parents, a)`` over ``(False, True)``.
    terminal_ : ndarray (A, n_terminal_configs)
        ``P(terminated = True | terminal parents, a)``.
    unseen_ : bool ndarray (A, S)
        ``(a, s)`` pairs with a next-state CPD parent configuration never seen
        under ``a``.
    transitions_ : list of scipy.sparse.csr_matrix (S, S)
        ``transitions_[a][s, s'] = (1 - P(terminated | s, a)) * prod_v P(v' | pa_a(v)(s), a)``:
        the continuing mass; terminal outcomes leave the MDP (value 0 after),
        as in :class:`~factored_reco.experts.OptimalExpert`.
    rewards_ : ndarray (A, S)
        Expected immediate reward used by the planner (see Notes for the
        pessimistic pairs).
    values_ : ndarray (S,)
        Optimal values of the fitted MDP.
    actions_ : ndarray (S,)
        Greedy action of every ground state id (ties to the lowest index).
    r_min_ : float
        The worst reward of the data (the pessimistic reward).
    plan_iterations_ : int
        Value-iteration sweeps of the solve.
    plan_evaluations_ : int
        Exact policy evaluations used to warm-start it (see ``_plan``).
    space_ : FactoredSpace
        Encodes factored states to ground ids.
    data_ : Dataset
        The data it was fitted on.

    Notes
    -----
    **Unseen parent configurations.** With ``unseen="pessimistic"`` (the
    default) every node is fitted by maximum likelihood, and:

    - a pair ``(s, a)`` for which *some next-state CPD* ``P(v' | pa_a(v), a)``
      has a parent configuration ``pa_a(v)(s)`` that never occurs under ``a`` in
      the data is taken to lead to an absorbing state that pays the worst
      reward seen in the data, ``r_min``, at every step forever: its
      transition row is empty and ``rewards_[a, s] = r_min / (1 - gamma)``
      (that absorbing state's value, paid at once; the planner never enters it
      when anything better exists);
    - otherwise, when the reward node's parent configuration was never seen
      under ``a``, the step pays ``r_min``; when the terminal node's was never
      seen, the episode does not end there (probability 0).

    With ``unseen="prior"`` every node gets a Dirichlet prior with pseudo-count
    ``prior`` per value, so an unseen configuration has a uniform next-value
    distribution (every next state becomes possible), the reward of an unseen
    reward configuration is the mean of the distinct rewards seen, and an
    unseen terminal configuration ends the episode with probability 1/2. Seen
    configurations are smoothed the same way: ``(N(x, c) + prior) / (N(c) +
    prior * |v|)``.

    The fitted model is what the DBN can express: it has no intra-slice edges,
    so next-state variables are independent given the current state. When the
    true dynamics correlate them (rainy taxi: a slip moves sideways *instead
    of* forward), the CPDs converge to the true marginals, but their product is
    not the true joint.

    **Size.** The ground matrices have ``sum_s prod_v nnz(P(v' | pa(v)(s), a))``
    entries per action: ``S`` per action for deterministic data, up to ``S**2``
    with a prior (every row dense). Building refuses more than
    :data:`MAX_TRANSITION_ENTRIES` (2e7) entries over all actions, which
    allows about ``10**5`` states with deterministic data and a few thousand
    with ``unseen="prior"``.

    References
    ----------
    Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from
    Expert Demonstrations." ICAPS 2021.
    Simão, Spaan. "Safe Policy Improvement with Baseline Bootstrapping in
    Factored Environments." AAAI 2019.
    """

    def __init__(
        self,
        model: FactoredModel | str,
        gamma: float = 0.99,
        unseen: str = "pessimistic",
        prior: float = 1.0,
        estimator: str = "counts",
        tol: float = 1e-10,
    ):
        self.model = load_model(model)
        self.model.require_discrete("FactoredBatchRL")
        self.model.require_dbn("Factored Batch RL (the DBN's parents of every CPD)")
        try:
            gamma = PLANNING_DISCOUNT.check("gamma", gamma)
        except ParameterError:
            raise ConfigError(
                f"The gamma parameter of FactoredBatchRL must be {PLANNING_DISCOUNT.describe()}. "
                f"Got {gamma!r} instead."
            ) from None
        if unseen not in UNSEEN_MODES:
            raise ConfigError(
                f"The unseen parameter of FactoredBatchRL must be one of {', '.join(map(repr, UNSEEN_MODES))}. "
                f"Got {unseen!r} instead."
            )
        if estimator not in ESTIMATORS:
            raise ConfigError(
                f"The estimator parameter of FactoredBatchRL must be one of {', '.join(map(repr, ESTIMATORS))}. "
                f"Got {estimator!r} instead."
            )
        low = 0 if unseen != "prior" else None
        if not (_is_number(prior) and math.isfinite(prior) and (prior > 0 or prior == low)):
            need = "> 0 with unseen='prior'" if unseen == "prior" else ">= 0"
            raise ConfigError(
                f"The prior parameter of FactoredBatchRL must be a finite number {need}. "
                f"Got {prior!r} instead."
            )
        if not (_is_number(tol) and math.isfinite(tol) and tol > 0):
            raise ConfigError(
                f"The tol parameter of FactoredBatchRL must be a finite number > 0. Got {tol!r} instead."
            )
        self.gamma = float(gamma)
        self.unseen = unseen
        self.prior = float(prior)
        self.estimator = estimator
        self.tol = float(tol)

    def __repr__(self) -> str:
        return (
            f"FactoredBatchRL(model={self.model.name!r}, gamma={self.gamma}, unseen={self.unseen!r}, "
            f"prior={self.prior}, estimator={self.estimator!r})"
        )

    # ------------------------------------------------------------------- fit
    def fit(self, data: Dataset) -> FactoredBatchRL:
        """Fit every CPD, the reward and the terminal node on ``data``, build the tables, plan.

        Parameters
        ----------
        data : Dataset
            Transitions of this model, with rewards. Without ``terminated``,
            no transition is taken to end an episode.

        Returns
        -------
        self

        Raises
        ------
        DatasetError
            The data belongs to another model, is empty, or has no rewards.
        ConfigError
            The ground matrices would exceed :data:`MAX_TRANSITION_ENTRIES`.
        """
        self._check_data(data)
        self.data_ = data
        st = _structure(self.model)
        self._fit_counts(data, st)
        if self.estimator == "pgmpy":
            self._fit_pgmpy(data)
        self._build_tables(st)
        self._plan()
        return self

    def fit_many(self, datasets) -> list[FactoredBatchRL]:
        """One fitted copy of this learner per data set, each what ``fit`` gives on it.

        The counts and the ground tables of all the data sets are made
        together (the same numbers, bit for bit, as one fit each: what the
        experiments' trials need); the planning runs per data set.

        Examples
        --------
        >>> from factored_reco.data.collection import collect
        >>> data = [collect("taxi", n, seed=n) for n in (3, 8)]
        >>> many = FactoredBatchRL("taxi").fit_many(data)
        >>> all((m.actions_ == FactoredBatchRL("taxi").fit(d).actions_).all() for m, d in zip(many, data))
        True
        """
        from factored_reco.baselines._fbrl_batch import fit_batch

        return fit_batch(self, list(datasets), MAX_TRANSITION_ENTRIES)

    def _check_data(self, data: Dataset) -> None:
        if not isinstance(data, Dataset):
            raise DatasetError(f"FactoredBatchRL.fit needs a Dataset; got {type(data).__name__}")
        require_same_model(
            data.model,
            self.model,
            where=data.source,
            what="the data",
            fix="fit a FactoredBatchRL of the data's model",
        )
        if len(data) == 0:
            raise DatasetError(
                f"{data.source}: FactoredBatchRL needs at least one transition; the data set is empty"
            )
        if data.rewards is None:
            raise DatasetError(
                f"{data.source}: FactoredBatchRL needs rewards to plan; the data set has no 'rewards' array "
                "(collect it with factored_reco.collect, or give rewards=...)"
            )

    def _fit_counts(self, data: Dataset, st: _Structure) -> None:
        """Counts of every node; CPDs by counting (overwritten by pgmpy's when asked)."""
        model = self.model
        N, acts = data.next_states, data.actions
        sid = data.state_ids  # a row's parent configurations: the structure's, of its state
        prior = self.prior if self.unseen == "prior" else 0.0
        # every variable's CPDs of all actions in one stacked table (cpds_ holds views of it)
        tables, totals = [], []
        for v, var in enumerate(model.variables):
            # each row's place in the stacked table: its action's block, the configuration
            # of its state in the parent set of that action
            row = st.rows[v][acts, sid]
            n_rows = int(st.offsets[v][-1])
            counts = np.bincount(row * var.size + N[:, v], minlength=n_rows * var.size)
            counts = counts.reshape(n_rows, var.size)
            total = np.bincount(row, minlength=n_rows)  # the rows' sums, by counting
            tables.append(_normalize(counts, prior, total))
            totals.append(total)
        self.cpds_ = _cpd_views(model, st, tables)
        self._tables, self._var_totals = tables, totals
        self._fit_ends(data, st)

    def _fit_ends(self, data: Dataset, st: _Structure) -> None:
        """The reward and terminal nodes' counts and CPDs (see :meth:`_fit_counts`)."""
        model = self.model
        A = model.n_actions
        acts, sid = data.actions, data.state_ids
        prior = self.prior if self.unseen == "prior" else 0.0

        def cfg(j: int) -> np.ndarray:
            return st.parent_sets[j].state_configs[sid]

        rvals, ridx = np.unique(data.rewards, return_inverse=True)
        ps_r = st.parent_sets[st.reward_set]
        rcounts, rtotals = _count(
            acts, cfg(st.reward_set), ridx.ravel(), A, ps_r.n_configs, len(rvals)
        )
        rprobs = _normalize(rcounts, prior, rtotals)
        self.reward_values_ = rvals
        self.reward_cpds_ = {a: rprobs[i] for i, a in enumerate(model.actions)}
        self.reward_ = rprobs @ rvals
        self._reward_totals = rtotals
        self.r_min_ = float(rvals[0])

        term = (
            np.zeros(len(data), dtype=np.int64)
            if data.terminated is None
            else data.terminated.astype(np.int64)
        )
        ps_t = st.parent_sets[st.terminal_set]
        tcounts, ttotals = _count(acts, cfg(st.terminal_set), term, A, ps_t.n_configs, 2)
        tprobs = _normalize(tcounts, prior, ttotals)
        self.terminal_cpds_ = {a: tprobs[i] for i, a in enumerate(model.actions)}
        self.terminal_ = tprobs[:, :, 1]
        self._terminal_totals = ttotals

    def _fit_pgmpy(self, data: Dataset) -> None:
        """Refit every CPD with pgmpy (``DiscreteMLE`` or ``DiscreteBayesianEstimator``)."""
        import pandas as pd
        from pgmpy.models import DiscreteBayesianNetwork
        from pgmpy.parameter_estimator import DiscreteBayesianEstimator, DiscreteMLE

        model = self.model
        k = model.n_variables
        names = model.variable_names
        cur = [f"s{i}" for i in range(k)]
        nxt = [f"n{i}" for i in range(k)]
        state_names = {c: list(range(var.size)) for c, var in zip(cur, model.variables)}
        state_names.update({c: list(range(var.size)) for c, var in zip(nxt, model.variables)})
        state_names["reward"] = self.reward_values_.tolist()
        state_names["terminal"] = [0, 1]
        order = {c: i for i, c in enumerate(cur)}
        term = (
            np.zeros(len(data), dtype=np.int64)
            if data.terminated is None
            else data.terminated.astype(np.int64)
        )
        reward_parents = [cur[model.variable_index(p)] for p in model.dbn.reward_parents()]
        terminal_parents = [cur[model.variable_index(p)] for p in model.dbn.terminal_parents()]
        rewards = []
        terminals = []
        for a, aname in enumerate(model.actions):
            rows = data.actions == a
            frame = {c: data.states[rows, i] for i, c in enumerate(cur)}
            frame.update({c: data.next_states[rows, i] for i, c in enumerate(nxt)})
            frame["reward"] = data.rewards[rows]
            frame["terminal"] = term[rows]
            df = pd.DataFrame(frame)
            edges = [
                (cur[model.variable_index(p)], nxt[i])
                for i, v in enumerate(names)
                for p in model.dbn.parents(v, aname)
            ]
            edges += [(p, "reward") for p in reward_parents] + [
                (p, "terminal") for p in terminal_parents
            ]
            bn = DiscreteBayesianNetwork(edges)
            bn.add_nodes_from(list(df.columns))
            if self.unseen == "prior":
                est = DiscreteBayesianEstimator(
                    state_names=state_names, prior_type="dirichlet", pseudo_counts=self.prior
                )
            else:
                est = DiscreteMLE(state_names=state_names)
            fitted = {cpd.variable: cpd for cpd in est.fit(bn, df).parameters_}
            for i, v in enumerate(names):
                self.cpds_[aname][v] = _pgmpy_table(fitted[nxt[i]], order)
            rewards.append(_pgmpy_table(fitted["reward"], order))
            terminals.append(_pgmpy_table(fitted["terminal"], order))
        self._tables = [np.concatenate([self.cpds_[a][v] for a in model.actions]) for v in names]
        self.reward_cpds_ = dict(zip(model.actions, rewards))
        self.reward_ = np.stack(rewards) @ self.reward_values_
        self.terminal_cpds_ = dict(zip(model.actions, terminals))
        self.terminal_ = np.stack(terminals)[:, :, 1]

    # ----------------------------------------------------------------- tables
    def _build_tables(self, st: _Structure) -> None:
        """The ground matrices and rewards, every action at once (one expansion per variable)."""
        model = self.model
        S = st.space.n
        A = model.n_actions
        pessimistic = self.unseen == "pessimistic"
        mult = st.space.multipliers
        r_cfg = st.parent_sets[st.reward_set].state_configs
        t_cfg = st.parent_sets[st.terminal_set].state_configs
        unseen = np.zeros((A, S), dtype=bool)
        # per variable: the CPDs of every action stacked, and the row of every (a, s) in them
        tables, rows_of = self._tables, []
        width = np.ones((A, S))  # entries per (a, s) row before expansion
        for v in range(model.n_variables):
            at = st.rows[v]
            unseen |= (self._var_totals[v] == 0)[at]
            width *= np.count_nonzero(tables[v] > 0, axis=1)[at]
            rows_of.append(at.ravel())
        keep = ~unseen if pessimistic else np.ones((A, S), dtype=bool)
        total_entries = float(width[keep].sum())
        if total_entries > MAX_TRANSITION_ENTRIES:
            hint = (
                " (unseen='prior' makes every row dense; use unseen='pessimistic')"
                if not pessimistic
                else ""
            )
            raise ConfigError(
                f"{model.source}: FactoredBatchRL would build ground transition matrices with {total_entries:.3g} "
                f"entries for {S} states and {A} actions; at most {MAX_TRANSITION_ENTRIES:.3g} fit{hint}"
            )
        # expand the product of the CPDs over the (a, s) rows kept, variable by variable
        rows = np.flatnonzero(keep)  # a * S + s, sorted by action then state
        cols = np.zeros(len(rows), dtype=np.int64)
        p = np.ones(len(rows))
        for v in range(model.n_variables):
            block = tables[v][rows_of[v][rows]]  # (entries, |v|)
            i, x = np.nonzero(block)
            p = p[i] * block[i, x]
            rows, cols = rows[i], cols[i] + x * mult[v]
        term = self.terminal_[:, t_cfg]
        r = self.reward_[:, r_cfg]
        if pessimistic:
            term = np.where(self._terminal_totals[:, t_cfg] > 0, term, 0.0)
            r = np.where(self._reward_totals[:, r_cfg] > 0, r, self.r_min_)
            r = np.where(unseen, self.r_min_ / (1.0 - self.gamma), r)
        for a, aname in enumerate(model.actions):
            if model.dbn.ends_always(aname):  # declared: this action always ends the episode
                term[a] = 1.0
        p = p * (1.0 - term.ravel()[rows])
        live = p > 0
        rows, cols, p = rows[live], cols[live], p[live]
        # every action's matrix stacked in one (A * S, S) CSR: action a's rows at a * S
        indptr = np.zeros(A * S + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=A * S), out=indptr[1:])
        self._stacked = sp.csr_matrix((p, cols, indptr), shape=(A * S, S))
        self._transitions = None
        self.rewards_ = np.ascontiguousarray(r, dtype=np.float64)
        self.unseen_ = unseen
        self.space_ = st.space

    def _plan(self) -> None:
        """Value iteration; when it is slow, warm starts from exact policy evaluations.

        Plain sweeps converge at rate ``gamma`` where the fitted model loops
        (0.99: thousands of sweeps). After :data:`_SWEEPS` sweeps without
        convergence, the greedy policy is evaluated exactly (a sparse LU
        solve, refined once) and value iteration restarts from its values,
        which are a lower bound of the optimal ones; when that policy is
        optimal the restart converges in one sweep. The values returned are
        always those of a converged value iteration.
        """
        R, gamma = self.rewards_, self.gamma
        stacked = self._stacked
        S = stacked.shape[1]
        # value_iteration's and greedy_actions' own sweeps and comparisons, on the stacked
        # matrix: compiled where numba is loaded (the same numbers), else numpy's
        iterate, greedy = _planners(stacked, R, gamma, self.tol)
        res = iterate(np.zeros(S), _SWEEPS)
        sweeps, evaluations = res.iterations, 0
        while not res.converged and evaluations < _MAX_EVALUATIONS:
            policy = greedy(res.values, 0.0)
            v0 = evaluate_policy(self.transitions_, R, gamma, policy)
            evaluations += 1
            last = evaluations == _MAX_EVALUATIONS
            res = iterate(np.array(v0, dtype=np.float64), 10**6 if last else _SWEEPS)
            sweeps += res.iterations
        self.values_ = res.values
        self.plan_iterations_ = sweeps
        self.plan_evaluations_ = evaluations
        self.actions_ = greedy(res.values, 1e-9)

    @property
    def transitions_(self) -> list:
        """``transitions_[a]``: the ground matrix of action ``a`` (CSR, ``(S, S)``; see the class)."""
        if "_stacked" not in self.__dict__:
            raise AttributeError("transitions_")
        if self._transitions is None:
            M = self._stacked
            S = M.shape[1]
            self._transitions = [
                sp.csr_matrix(
                    (
                        M.data[M.indptr[a * S] : M.indptr[(a + 1) * S]],
                        M.indices[M.indptr[a * S] : M.indptr[(a + 1) * S]],
                        M.indptr[a * S : (a + 1) * S + 1] - M.indptr[a * S],
                    ),
                    shape=(S, S),
                )
                for a in range(M.shape[0] // S)
            ]
        return self._transitions

    # ----------------------------------------------------------------- acting
    def act_ids(self, ids) -> np.ndarray:
        """Actions for flat ground state ids (never :data:`~factored_reco.recovery.mdp.REQUEST`)."""
        self._check_fitted("actions_")
        return self.actions_[np.asarray(ids, dtype=np.int64)]

    def act_batch(self, states) -> np.ndarray:
        """Actions for an ``(n, k)`` array of factored states (never REQUEST)."""
        self._check_fitted("actions_")
        return self.actions_[self.space_.encode(as_states(self.model, states), check_input=False)]

    def _state_model(self):
        return self.model

    # ----------------------------------------------------------------- export
    def to_pgmpy(self) -> dict:
        """The fitted model as one pgmpy ``DynamicBayesianNetwork`` per action.

        pgmpy's DBN has a single structure, so each action (by name) gets its
        own two-slice network: nodes ``(v, 0)`` and ``(v, 1)`` for every
        variable ``v``, and ``("reward", 1)`` and ``("terminal", 1)`` (a
        trailing ``_`` is added when a variable has that name). The CPDs are
        ``TabularCPD`` objects with the variables' value labels as state names:

        - ``(v, 1) | (parents, 0)``: ``cpds_[action][v]``;
        - ``("reward", 1)`` over ``reward_values_`` and ``("terminal", 1)``
          over ``(False, True)``;
        - ``(v, 0)``: the distribution of ``v`` in the states the action was
          taken from (estimated as the other nodes are), so that slice 0 is a
          complete Bayesian network.

        Returns
        -------
        dict of str to pgmpy.models.DynamicBayesianNetwork
            Each passes ``check_model()``.
        """
        self._check_fitted("actions_")
        from pgmpy.factors.discrete import TabularCPD

        model = self.model
        names = set(model.variable_names)
        reward_node = _fresh("reward", names)
        terminal_node = _fresh("terminal", names)
        labels = {v.name: list(v.values) for v in model.variables}
        out = {}
        for aname in model.actions:
            dbn = model.dbn.to_pgmpy(aname)
            dbn.add_edges_from([((p, 0), (reward_node, 1)) for p in model.dbn.reward_parents()])
            dbn.add_edges_from([((p, 0), (terminal_node, 1)) for p in model.dbn.terminal_parents()])
            cpds = []
            marginals = self._slice0_marginals(aname)
            for v in model.variables:
                cpds.append(
                    TabularCPD(
                        (v.name, 0),
                        v.size,
                        marginals[v.name][:, None],
                        state_names={(v.name, 0): labels[v.name]},
                    )
                )
                cpds.append(
                    _tabular_cpd(
                        (v.name, 1),
                        labels[v.name],
                        self.cpds_[aname][v.name],
                        model.dbn.parents(v.name, aname),
                        labels,
                    )
                )
            cpds.append(
                _tabular_cpd(
                    (reward_node, 1),
                    self.reward_values_.tolist(),
                    self.reward_cpds_[aname],
                    model.dbn.reward_parents(),
                    labels,
                )
            )
            cpds.append(
                _tabular_cpd(
                    (terminal_node, 1),
                    [False, True],
                    self.terminal_cpds_[aname],
                    model.dbn.terminal_parents(),
                    labels,
                )
            )
            dbn.add_cpds(*cpds)
            out[aname] = dbn
        return out

    def _slice0_marginals(self, aname: str) -> dict:
        """Distribution of every variable in the states ``aname`` was taken from."""
        a = self.model.action_index(aname)
        prior = self.prior if self.unseen == "prior" else 0.0
        states = self.data_.states[self.data_.actions == a]
        return {
            var.name: _normalize(np.bincount(states[:, v], minlength=var.size), prior)
            for v, var in enumerate(self.model.variables)
        }


def _planners(stacked, R: np.ndarray, gamma: float, tol: float):
    """``(iterate(V0, max_iter) -> ValueIterationResult, greedy(V, tie_tol) -> actions)`` on ``stacked``.

    The compiled ones (:mod:`factored_reco.baselines._fbrl_kernel`) where
    they pay (numba already loaded, or a very large model), numpy's
    (:func:`~factored_reco.solvers._stacked_iteration`, ``_stacked_greedy``)
    elsewhere; both give the same numbers bit for bit.
    """
    A = R.shape[0]
    if _jit.worth(float(stacked.nnz) * _SWEEPS, _JIT_MIN_WORK):
        kern = _jit.kernel("baselines._fbrl_kernel")
        M = stacked
        Rc = np.ascontiguousarray(R, dtype=np.float64)

        def iterate(V0, max_iter):
            V, it, residual, done = kern.sweeps(
                M.indptr, M.indices, M.data, Rc, gamma, tol, int(max_iter), V0
            )
            return ValueIterationResult(V, int(it), float(residual), bool(done))

        def greedy(V, tie_tol):
            return kern.greedy(M.indptr, M.indices, M.data, Rc, gamma, V, tie_tol)[0]

        return iterate, greedy

    def iterate(V0, max_iter):
        return _stacked_iteration(stacked, A, V0, R, gamma, tol, max_iter)

    def greedy(V, tie_tol):
        return _stacked_greedy(stacked, A, V, gamma, R, tie_tol)[0]

    return iterate, greedy


#: Entry-sweeps (stored entries x sweeps) from which compiling the planning is worth loading numba.
_JIT_MIN_WORK = 3e8
#: Value-iteration sweeps before a policy-evaluation warm start.
_SWEEPS = 60
#: Policy evaluations before value iteration is left to converge on its own.
_MAX_EVALUATIONS = 20
