"""Property tests over random small factored domains (hypothesis).

Each example is a random tabular model (2-4 variables with 2-5 values, 2-4
actions), a random DBN, random true dynamics that respect it (deterministic or
stochastic), and expert data rolled out in those dynamics. The references are
built here, state by state, straight from SPEC.md: the ground recovery MDP of
Definition 1 solved exactly by policy iteration, breadth-first search for the
fewest recovery steps, and the true dynamics for "does the recovery policy
get back to the data".

Examples run derandomized (the same 100 per property on every run); set
``FR_PROPERTY_RANDOM=1`` to explore new ones and ``FR_PROPERTY_EXAMPLES=N``
to run more.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from factored_reco import Dataset, FactoredModel, RecoAgent, RecoveryMDP
from factored_reco.recovery.mdp import REQUEST
from tests.reference import bfs_distances, dense_recovery_mdp

PROPERTY = settings(
    max_examples=int(os.environ.get("FR_PROPERTY_EXAMPLES", "100")),
    deadline=None,
    derandomize=os.environ.get("FR_PROPERTY_RANDOM") != "1",
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    print_blob=True,
)


# --------------------------------------------------------------------- domains


@dataclass
class Domain:
    """A random factored domain: model, true dynamics, expert data."""

    model: FactoredModel
    sizes: list[int]
    names: list[str]
    affected: list[frozenset[int]]  # per action: the variables it can change
    parents: dict[tuple[int, int], tuple[int, ...]]  # (action, variable) -> parents
    states: list[tuple[int, ...]]  # every ground state, in mixed-radix order
    P: np.ndarray  # true dynamics P[s, a, s'] over ground state positions
    data: Dataset
    stochastic: bool

    @property
    def n_actions(self) -> int:
        return self.P.shape[1]

    def index(self, state) -> int:
        return self.states.index(tuple(int(v) for v in state))


@st.composite
def domains(draw, stochastic: bool | None = None):
    k = draw(st.integers(2, 4))
    sizes = draw(st.lists(st.integers(2, 5), min_size=k, max_size=k))
    n_actions = draw(st.integers(2, 4))
    if stochastic is None:
        stochastic = draw(st.booleans())
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    names = [f"v{i}" for i in range(k)]
    # the DBN: each action changes one or two variables, each a function of itself
    # (usually) and now and then of another variable
    affected, parents = [], {}
    for a in range(n_actions):
        n_changed = 1 if rng.random() < 0.7 else min(2, k)
        changed = frozenset(int(i) for i in rng.choice(k, size=n_changed, replace=False))
        affected.append(changed)
        for v in range(k):
            if v in changed:
                ps = {int(i) for i in np.flatnonzero(rng.random(k) < 0.2)}
                if rng.random() < 0.8:
                    ps.add(v)
                parents[(a, v)] = tuple(sorted(ps))
            else:
                parents[(a, v)] = (v,)
    overrides = {}
    for a in range(n_actions):
        table = {names[v]: [names[p] for p in parents[(a, v)]] for v in affected[a]}
        if table:
            overrides[f"a{a}"] = table
    model = FactoredModel.from_dict(
        {
            "variables": {n: {"size": s} for n, s in zip(names, sizes)},
            "actions": {"names": [f"a{a}" for a in range(n_actions)]},
            "dbn": {"default": {n: [n] for n in names}, "action": overrides},
        },
        source="<random>",
    )
    # true dynamics: per (action, variable) a table from parent values to a distribution
    states = list(itertools.product(*[range(s) for s in sizes]))
    S = len(states)
    arr = np.array(states)
    P = np.ones((S, n_actions, S))
    for a in range(n_actions):
        for v in range(k):
            ps = parents[(a, v)]
            if v not in affected[a]:
                factor = (arr[:, v][:, None] == np.arange(sizes[v])[None, :]).astype(float)
            else:
                configs = list(itertools.product(*[range(sizes[p]) for p in ps]))
                table = {}
                for c in configs:
                    dist = np.zeros(sizes[v])
                    if stochastic and rng.random() < 0.6:
                        support = rng.choice(sizes[v], size=2, replace=False)
                        dist[support] = rng.dirichlet([1.0, 1.0]) * 0.98 + 0.01
                        dist /= dist.sum()
                    else:
                        dist[rng.integers(sizes[v])] = 1.0
                    table[c] = dist
                factor = np.array([table[tuple(s[p] for p in ps)] for s in states])
            # P[s, a, s'] *= factor[s, s'_v]
            P[:, a, :] *= factor[:, arr[:, v]]
    assert np.allclose(P.sum(axis=2), 1.0)
    # expert data: a random (mostly deterministic) policy rolled out from random starts
    policy = rng.integers(n_actions, size=S)
    rows_s, rows_a, rows_s2, rows_e = [], [], [], []
    for e in range(int(rng.integers(1, 11))):
        s = int(rng.integers(S))
        for _ in range(int(rng.integers(1, 11))):
            a = int(policy[s]) if rng.random() < 0.8 else int(rng.integers(n_actions))
            s2 = int(rng.choice(S, p=P[s, a]))
            rows_s.append(states[s])
            rows_a.append(a)
            rows_s2.append(states[s2])
            rows_e.append(e)
            s = s2
    data = Dataset(
        model, np.array(rows_s), np.array(rows_a), np.array(rows_s2), episode=np.array(rows_e)
    )
    return Domain(model, sizes, names, affected, parents, states, P, data, stochastic)


def abstractions(dom: Domain, draw, min_size: int = 1) -> list[list[str]]:
    """A few distinct random abstractions of the domain (non-empty variable sets)."""
    k = len(dom.sizes)
    # the full set never recovers (a state outside S_D was never seen); it is one option of many
    subsets = [c for r in range(1, k) for c in itertools.combinations(range(k), r)] + [
        tuple(range(k))
    ]
    picks = draw(st.lists(st.sampled_from(subsets), min_size=min_size, max_size=3, unique=True))
    return [[dom.names[i] for i in p] for p in picks]


def consistent_abstraction(dom: Domain, seed_vars) -> list[str]:
    """The smallest superset of ``seed_vars`` closed under parents (every action) and
    under "an action that changes a kept variable may change only kept variables"."""
    keep = set(seed_vars)
    while True:
        grown = set(keep)
        for a in range(dom.n_actions):
            for v in keep:
                grown |= set(dom.parents[(a, v)])
            if dom.affected[a] & grown:
                grown |= dom.affected[a]
        if grown == keep:
            return [dom.names[i] for i in sorted(keep)]
        keep = grown


# ------------------------------------------------------------------ references


def ground_recovery_mdp(dom: Domain, keep_names: list[str]):
    """Definition 1, state by state: ``(P, R, goal)`` with the sink ``z`` as the last state."""
    keep = [dom.names.index(n) for n in keep_names]
    d = dom.data
    return dense_recovery_mdp(dom.sizes, dom.n_actions, keep, d.states, d.actions, d.next_states)


def policy_iteration(P, R, gamma):
    """Exact optimal values of a small dense MDP (Howard's policy iteration)."""
    A, n, _ = P.shape
    pi = np.zeros(n, dtype=int)
    eye = np.eye(n)
    for _ in range(1000):
        Ppi = P[pi, np.arange(n)]
        V = np.linalg.solve(eye - gamma * Ppi, R[pi, np.arange(n)])
        Q = R + gamma * P @ V
        best = Q.argmax(axis=0)
        improve = Q[best, np.arange(n)] > Q[pi, np.arange(n)] + 1e-13
        if not improve.any():
            return V
        pi = np.where(improve, best, pi)
    raise AssertionError("policy iteration did not converge")


#: Fewest steps from each ground state to S_D over edges of positive probability (-1: never).
bfs_steps = bfs_distances


def all_states(dom: Domain) -> np.ndarray:
    return np.array(dom.states, dtype=np.int64)


def relevant_action_names(mdp) -> list[str]:
    return [mdp.model.actions[a] for a in mdp.relevant_actions()]


# ------------------------------------------------------------------ properties


@PROPERTY
@given(data=st.data(), dom=domains(), gamma=st.sampled_from([0.5, 0.8, 0.95]))
def test_values_equal_the_brute_force_ground_mdp(data, dom, gamma):
    """RecoveryMDP.solve equals the dense ground recovery MDP of Definition 1, to 1e-9."""
    for abstraction in abstractions(dom, data.draw):
        sol = RecoveryMDP.build(dom.model, dom.data, abstraction).solve(gamma)
        P, R, goal = ground_recovery_mdp(dom, abstraction)
        V = policy_iteration(P, R, gamma)[:-1]
        np.testing.assert_allclose(sol.value(all_states(dom)), V, rtol=0, atol=1e-9)
        event(f"method={sol.method}, S_P empty={sol.n_recoverable == 0}")
        assert np.all(sol.value(all_states(dom))[goal] == 1.0)


@PROPERTY
@given(data=st.data(), dom=domains(), gamma=st.sampled_from([0.5, 0.9, 0.95]))
def test_distances_values_and_recoverable_sets_are_exact(data, dom, gamma):
    """Steps to S_D equal BFS; deterministic recovery MDPs have V = gamma**d; S_P is reachability."""
    for abstraction in abstractions(dom, data.draw):
        mdp = RecoveryMDP.build(dom.model, dom.data, abstraction)
        sol = mdp.solve(gamma)
        P, _, goal = ground_recovery_mdp(dom, abstraction)
        d = bfs_steps(P, goal)
        X = all_states(dom)
        assert np.array_equal(sol.steps_to_data(X), d)
        assert np.array_equal(sol.recoverable(X), d > 0)
        assert sol.n_recoverable == int(np.sum(d > 0)) and sol.n_unrecoverable == int(np.sum(d < 0))
        policy = sol.policy(X)
        assert np.all((policy == REQUEST) == (d <= 0))
        keep = [dom.names.index(n) for n in abstraction]
        outcomes: dict[tuple, set] = {}
        for s, a, s2 in zip(
            dom.data.states.tolist(), dom.data.actions.tolist(), dom.data.next_states.tolist()
        ):
            outcomes.setdefault((tuple(s[i] for i in keep), a), set()).add(
                tuple(s2[i] for i in keep)
            )
        deterministic = all(len(o) == 1 for o in outcomes.values())
        assert mdp.deterministic == deterministic
        if deterministic:
            expected = np.where(d >= 0, gamma ** d.astype(float), 0.0)
            assert np.array_equal(sol.value(X), expected)
            assert sol.method == "bfs"
            vi = mdp.solve(gamma, method="vi")
            np.testing.assert_allclose(vi.value(X), expected, rtol=0, atol=1e-9)
            assert np.array_equal(vi.recoverable(X), d > 0)


def _reaches_data_in_true_dynamics(dom: Domain, sol, goal: np.ndarray, d: np.ndarray) -> None:
    """Every S_P state reaches S_D following pi_O in the true dynamics.

    Deterministic dynamics: the true successor is the one the recovery MDP
    predicts, so S_D is reached in exactly d steps. Stochastic: some path of
    positive probability under pi_O reaches S_D.
    """
    X = all_states(dom)
    pi = sol.policy(X)
    sp = np.flatnonzero(d > 0)
    if dom.stochastic:
        # states from which S_D is reached with positive probability following pi_O
        good = goal.copy()
        for _ in range(len(dom.states)):
            step = np.zeros_like(good)
            step[sp] = (dom.P[sp, pi[sp], :] > 0) @ good > 0
            new = good | step
            if np.array_equal(new, good):
                break
            good = new
        assert good[sp].all(), [dom.states[i] for i in sp[~good[sp]]]
        return
    succ = dom.P.argmax(axis=2)  # deterministic: the single outcome
    for i in sp:
        s, steps = int(i), 0
        while not goal[s]:
            assert d[s] > 0, f"{dom.states[i]} left S_P at {dom.states[s]}"
            s2 = int(succ[s, pi[s]])
            assert d[s2] == d[s] - 1, "the true successor is not the one the recovery MDP predicts"
            s, steps = s2, steps + 1
        assert steps == d[i]


@PROPERTY
@given(dom=domains(), data=st.data())
def test_recoverable_states_reach_the_data_under_consistent_abstractions(dom, data):
    """Under a model-consistent abstraction, pi_O gets back to S_D in the true dynamics.

    The abstraction is closed under the DBN's parents, and every action that
    can change a kept variable changes only kept variables (the other
    variables keep their values, as Definition 1 assumes).
    """
    k = len(dom.sizes)
    seed_vars = data.draw(st.lists(st.integers(0, k - 1), min_size=1, max_size=2, unique=True))
    abstraction = consistent_abstraction(dom, seed_vars)
    mdp = RecoveryMDP.build(dom.model, dom.data, abstraction)
    relevant = relevant_action_names(mdp)
    assert dom.model.dbn.is_closed(abstraction, relevant)
    assert dom.model.dbn.violations(abstraction, relevant) == []
    if not dom.stochastic:
        assert mdp.deterministic  # consistent + deterministic dynamics: one outcome per (s_bar, a)
    sol = mdp.solve(data.draw(st.sampled_from([0.5, 0.9, 0.95])))
    P, _, goal = ground_recovery_mdp(dom, abstraction)
    event(
        f"stochastic={dom.stochastic}, S_P empty={sol.n_recoverable == 0}, all variables={len(abstraction) == k}"
    )
    _reaches_data_in_true_dynamics(dom, sol, goal, bfs_steps(P, goal))


@PROPERTY
@given(dom=domains(), data=st.data())
def test_structural_check_of_random_abstractions(dom, data):
    """For random abstractions: when the DBN says consistent for the relevant actions and
    the relevant actions change only kept variables, S_P reaches S_D in the true dynamics;
    and the DBN's verdict matches its listed violations."""
    for abstraction in abstractions(dom, data.draw):
        mdp = RecoveryMDP.build(dom.model, dom.data, abstraction)
        relevant = relevant_action_names(mdp)
        closed = dom.model.dbn.is_closed(abstraction, relevant)
        violations = dom.model.dbn.violations(abstraction, relevant)
        assert closed == (violations == [])
        keep = {dom.names.index(n) for n in abstraction}
        for action, variable, parent in violations:
            a = dom.model.actions.index(action)
            assert dom.names.index(variable) in keep and dom.names.index(parent) not in keep
            assert dom.names.index(parent) in dom.parents[(a, dom.names.index(variable))]
        frame = all(dom.affected[a] <= keep for a in mdp.relevant_actions())
        event(f"closed={closed}, frame={frame}")
        if closed and frame:
            sol = mdp.solve(0.9)
            event(f"checked reachability, S_P empty={sol.n_recoverable == 0}")
            P, _, goal = ground_recovery_mdp(dom, abstraction)
            _reaches_data_in_true_dynamics(dom, sol, goal, bfs_steps(P, goal))


@PROPERTY
@given(dom=domains(), data=st.data())
def test_dynamic_reco_follows_the_coarsest_recoverable_abstraction(dom, data):
    """Algorithm 1: imitation on S_D; else the largest |S_bar| among abstractions that
    recover the state (ties: the order given); a request only where none does."""
    abs_list = abstractions(dom, data.draw, min_size=2)
    gamma = 0.9
    agent = RecoAgent(dom.model, dom.data, abstractions=abs_list, gamma=gamma, greedy=True)
    X = all_states(dom)
    actions, sources = agent.decide_batch(X)
    in_data = dom.data.contains(X)
    sols = [RecoveryMDP.build(dom.model, dom.data, a).solve(gamma) for a in abs_list]
    sizes = [int(np.prod([dom.sizes[dom.names.index(n)] for n in a])) for a in abs_list]
    order = sorted(
        range(len(abs_list)), key=lambda i: -sizes[i]
    )  # stable: ties keep the given order
    assert [s.mdp.variables for s in agent.solutions_] == [tuple(abs_list[i]) for i in order]
    recoverable = np.stack([sols[i].recoverable(X) for i in order])  # coarsest first
    any_rec = recoverable.any(axis=0)
    assert np.all(sources[in_data] == RecoAgent.IMITATION)
    assert np.all(actions[in_data] != REQUEST)
    outside = ~in_data
    assert np.all((actions[outside] == REQUEST) == ~any_rec[outside])
    assert np.all((sources[outside] == -1) == ~any_rec[outside])
    event(f"recovered by several abstractions: {bool((recoverable.sum(axis=0) > 1).any())}")
    first = np.argmax(recoverable, axis=0)
    chosen = outside & any_rec
    assert np.array_equal(sources[chosen], first[chosen] + 1)
    for j, i in enumerate(order):
        pick = chosen & (first == j)
        assert np.array_equal(actions[pick], sols[i].policy(X[pick]))


# ------------------------------------------------------------ regression tests


def _chain_model(n: int) -> FactoredModel:
    return FactoredModel.from_dict(
        {
            "variables": {"x": {"size": n}, "c": {"size": 2}},
            "actions": {"names": ["forward", "back"]},
            "dbn": {"default": {"x": ["x"], "c": ["c"]}},
        },
        source="<chain>",
    )


def _chain_data(model: FactoredModel, n: int) -> Dataset:
    """Context c=1: a corridor the expert walked forward once and back twice from every
    cell; context c=0: the data holds only the last cell. Abstraction {x}: from (0, c=0)
    the only way back to the data is n-1 steps forward."""
    s, a, s2 = [], [], []
    for x in range(n - 1):
        s.append([x, 1]), a.append(0), s2.append([x + 1, 1])
    for x in range(1, n):
        for _ in range(2):
            s.append([x, 1]), a.append(1), s2.append([x - 1, 1])
    s.append([n - 1, 0]), a.append(0), s2.append([n - 1, 0])
    return Dataset(model, np.array(s), np.array(a), np.array(s2))


def test_far_recoverable_states_move_towards_the_data():
    """Regression: when gamma**d falls below the tie tolerance (1e-12) of greedy_actions,
    every action looked tied and the tie went to the expert's most frequent action
    ("back", away from the data, or into the sink), so pi_O never reached S_D from
    far recoverable states. The recovery policy must make progress wherever d > 0."""
    n = 60
    model = _chain_model(n)
    data = _chain_data(model, n)
    for method in ("bfs", "vi"):
        sol = RecoveryMDP.build(model, data, ["x"]).solve(0.5, method=method)
        far = np.array([[x, 0] for x in range(n - 1)])
        assert np.array_equal(sol.steps_to_data(far), n - 1 - np.arange(n - 1))
        assert np.all(sol.policy(far) == 0), f"{method}: {sol.policy(far)}"
