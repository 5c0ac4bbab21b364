"""Brute-force references for tests: the ground recovery MDP built state by state.

Nothing here is used by the library; it is a deliberately plain re-statement of
SPEC.md (Definition 1) that enumerates every ground state with Python loops.
"""

from __future__ import annotations

import itertools
from collections import Counter, defaultdict, deque

import numpy as np


def ground_states(sizes):
    """Every ground state as a tuple, in mixed-radix order (first variable most significant)."""
    return list(itertools.product(*[range(int(n)) for n in sizes]))


def dense_recovery_mdp(sizes, n_actions, keep, states, actions, next_states, failed=None):
    """The ground recovery MDP of Definition 1 as dense arrays.

    Returns ``(P, R, goal)`` with ``P`` of shape ``(A, S + 1, S + 1)`` (the last
    state is the sink ``z``), ``R`` of shape ``(A, S + 1)`` and ``goal`` the
    boolean ``S_D`` mask over the ``S`` ground states. With ``failed`` (one
    flag per transition), a failure transition counts in ``N(s_bar, a)`` and
    leads to ``z`` (SPEC.md, "Episode ends and failures").
    """
    all_states = ground_states(sizes)
    pos = {s: i for i, s in enumerate(all_states)}
    S = len(all_states)
    z = S
    sd = {tuple(map(int, s)) for s in states}
    keep = list(keep)
    counts = defaultdict(Counter)
    failed = [False] * len(states) if failed is None else [bool(f) for f in failed]
    for s, a, s2, f in zip(states, actions, next_states, failed):
        sbar = tuple(int(s[i]) for i in keep)
        sbar2 = "fail" if f else tuple(int(s2[i]) for i in keep)
        counts[(sbar, int(a))][sbar2] += 1
    P = np.zeros((n_actions, S + 1, S + 1))
    R = np.zeros((n_actions, S + 1))
    for s in all_states:
        i = pos[s]
        sbar = tuple(s[j] for j in keep)
        for a in range(n_actions):
            if s in sd:
                P[a, i, z] = 1.0
                R[a, i] = 1.0
            elif (sbar, a) in counts:
                c = counts[(sbar, a)]
                total = sum(c.values())
                for sbar2, n in c.items():
                    if sbar2 == "fail":
                        P[a, i, z] += n / total
                        continue
                    s2 = list(s)
                    for j, v in zip(keep, sbar2):
                        s2[j] = v
                    P[a, i, pos[tuple(s2)]] += n / total
            else:
                P[a, i, z] = 1.0
    P[:, z, z] = 1.0
    goal = np.array([s in sd for s in all_states])
    return P, R, goal


def dense_value_iteration(P, R, gamma, tol=1e-14, max_iter=200_000):
    """Plain dense value iteration to (near) machine precision."""
    V = np.zeros(P.shape[1])
    for _ in range(max_iter):
        Q = R + gamma * np.einsum("aij,j->ai", P, V)
        new = Q.max(axis=0)
        if np.max(np.abs(new - V)) < tol:
            return new
        V = new
    return V


def bfs_distances(P, goal):
    """Fewest steps to a goal over positive-probability edges (-1 unreachable); ignores the sink."""
    A, n1, _ = P.shape
    S = n1 - 1
    preds = defaultdict(set)
    for a in range(A):
        src, dst = np.nonzero(P[a, :S, :S])
        for i, j in zip(src.tolist(), dst.tolist()):
            if not goal[i]:
                preds[j].add(i)
    dist = np.full(S, -1)
    q = deque(np.flatnonzero(goal).tolist())
    dist[goal] = 0
    while q:
        j = q.popleft()
        for i in preds[j]:
            if dist[i] < 0:
                dist[i] = dist[j] + 1
                q.append(i)
    return dist


def true_parents(sizes, P, node, live=None):
    """The variables a node's distribution depends on under each action, from a ``P`` table.

    ``P[s][a]`` is a list of ``(probability, next_state_id, reward, terminated)``
    (gymnasium's form) over the states of the mixed-radix space ``sizes``.
    ``node`` is a variable index, ``"reward"``, ``"terminal"`` or ``"failure"``
    (an end whose reward is below the best end's). ``live`` (state ids,
    default all) are the states an episode can act from: a variable is a parent
    when changing it alone (every other variable fixed, both states live)
    changes the node's distribution somewhere. Returns one sorted tuple of
    variable indices per action.
    """
    states = ground_states(sizes)
    pos = {s: i for i, s in enumerate(states)}
    n_actions = len(P[0])
    live_set = set(range(len(states))) if live is None else {int(i) for i in live}
    best_end = max(
        (r for i in live_set for a in range(n_actions) for p, _, r, t in P[i][a] if t and p > 0),
        default=None,
    )

    def dist(s, a):
        d = Counter()
        for p, s2, r, t in P[pos[s]][a]:
            if node == "reward":
                d[float(r)] += p
            elif node == "terminal":
                d[bool(t)] += p
            elif node == "failure":
                d[bool(t) and best_end is not None and r < best_end] += p
            else:
                d[states[s2][node]] += p
        return {k: round(v, 12) for k, v in d.items() if v > 0}

    out = []
    for a in range(n_actions):
        parents = set()
        for s in states:
            if pos[s] not in live_set:
                continue
            base = dist(s, a)
            for q in range(len(sizes)):
                if q in parents:
                    continue
                for v in range(int(sizes[q])):
                    if v == s[q]:
                        continue
                    t = list(s)
                    t[q] = v
                    if pos[tuple(t)] in live_set and dist(tuple(t), a) != base:
                        parents.add(q)
                        break
        out.append(tuple(sorted(parents)))
    return out


def true_dbn(model, P, live=None, nodes=None):
    """``{(action, node): parent names}`` of a model's variables and end nodes, from ``P``."""
    names = model.variable_names
    nodes = list(range(len(names))) + ["reward", "terminal", "failure"] if nodes is None else nodes
    out = {}
    for node in nodes:
        label = names[node] if isinstance(node, int) else node
        for a, ps in enumerate(true_parents(model.sizes, P, node, live)):
            out[(model.actions[a], label)] = tuple(names[p] for p in ps)
    return out
