"""The declared two-slice dynamic Bayesian network of a factored model.

The DBN is the single source for structural consistency, candidate
abstractions (variable sets closed under parents), the Factored Batch RL
baseline and the export to pgmpy. Nodes are ``(variable, 0)`` (current slice)
and ``(variable, 1)`` (next slice); edges carry the actions under which they
hold.

Examples
--------
>>> from factored_reco import load_model
>>> dbn = load_model("taxi").dbn
>>> dbn.parents("x", "east"), dbn.parents("x", "north")
(('y', 'x'), ('x',))
>>> sorted(dbn.parent_closure({"x"}, ["east"]))
['x', 'y']
>>> dbn.closed_abstractions()[:4]    # closed under the parents of every action
[('y',), ('destination',), ('y', 'x'), ('y', 'destination')]
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

__all__ = ["DBN"]


class DBN:
    """Per-action parent sets of every next-slice variable.

    Parameters
    ----------
    variables : sequence of str
        Variable names in model order.
    actions : sequence of str
        Action names.
    default : dict of str to tuple of str
        Parents of each next-slice variable under every action.
    overrides : dict of str to dict, optional
        ``overrides[action][variable]`` replaces the default parents under that action.
    reward, terminal : tuple of str or None
        Parents of the reward and episode-end nodes (None: not declared,
        treated as all variables).
    """

    def __init__(
        self,
        variables: Sequence[str],
        actions: Sequence[str],
        default: dict[str, tuple[str, ...]],
        overrides: dict[str, dict[str, tuple[str, ...]]] | None = None,
        reward: tuple[str, ...] | None = None,
        terminal: tuple[str, ...] | None = None,
    ):
        self.variables = tuple(variables)
        self.actions = tuple(actions)
        self.default = {v: tuple(default[v]) for v in self.variables}
        self.overrides = {a: dict(t) for a, t in (overrides or {}).items()}
        self.reward = tuple(reward) if reward is not None else None
        self.terminal = tuple(terminal) if terminal is not None else None

    # ----------------------------------------------------------------- queries
    def _action_name(self, action: str | int) -> str:
        if isinstance(action, str):
            if action not in self.actions:
                raise KeyError(f"unknown action {action!r} (actions: {', '.join(self.actions)})")
            return action
        return self.actions[int(action)]

    def parents(self, variable: str, action: str | int) -> tuple[str, ...]:
        """Current-slice parents of ``variable'`` under ``action`` (model order)."""
        a = self._action_name(action)
        if variable not in self.default:
            raise KeyError(
                f"unknown variable {variable!r} (variables: {', '.join(self.variables)})"
            )
        return self.overrides.get(a, {}).get(variable, self.default[variable])

    def reward_parents(self) -> tuple[str, ...]:
        """Parents of the reward node (all variables when not declared)."""
        return self.reward if self.reward is not None else self.variables

    def terminal_parents(self) -> tuple[str, ...]:
        """Parents of the episode-end node (all variables when not declared)."""
        return self.terminal if self.terminal is not None else self.variables

    def parent_closure(
        self, variables: Iterable[str], actions: Iterable[str | int] | None = None
    ) -> set[str]:
        """Smallest superset of ``variables`` closed under parents for ``actions``.

        ``actions`` defaults to all actions.
        """
        acts = [self._action_name(a) for a in (self.actions if actions is None else actions)]
        closed = set(variables)
        frontier = list(closed)
        while frontier:
            v = frontier.pop()
            for a in acts:
                for p in self.parents(v, a):
                    if p not in closed:
                        closed.add(p)
                        frontier.append(p)
        return closed

    def is_closed(
        self, variables: Iterable[str], actions: Iterable[str | int] | None = None
    ) -> bool:
        """True when no parent of ``variables`` under ``actions`` lies outside them."""
        vs = set(variables)
        return self.parent_closure(vs, actions) == vs

    def closed_abstractions(
        self, actions: Iterable[str | int] | None = None
    ) -> list[tuple[str, ...]]:
        """Every non-empty variable set closed under parents for ``actions``.

        Sorted by size, then by model order; each set is in model order. The
        enumeration walks the closures of all subsets, so it is meant for
        models with up to about 20 variables.
        """
        acts = list(self.actions if actions is None else actions)
        order = {v: i for i, v in enumerate(self.variables)}
        found: set[tuple[str, ...]] = set()
        # closures of single variables generate the lattice: a closed set is a
        # union of closures of its members, and a union of closed sets is closed
        atoms = {
            tuple(sorted(self.parent_closure({v}, acts), key=order.get)) for v in self.variables
        }
        atoms_list = sorted(atoms, key=lambda t: (len(t), [order[v] for v in t]))
        for r in range(1, len(atoms_list) + 1):
            for combo in itertools.combinations(atoms_list, r):
                union = set().union(*combo)
                found.add(tuple(sorted(union, key=order.get)))
        return sorted(found, key=lambda t: (len(t), [order[v] for v in t]))

    def violations(
        self, variables: Iterable[str], actions: Iterable[str | int]
    ) -> list[tuple[str, str, str]]:
        """``(action, variable, parent)`` triples with a parent outside ``variables``."""
        vs = set(variables)
        out = []
        for a in (self._action_name(x) for x in actions):
            for v in self.variables:
                if v in vs:
                    out += [(a, v, p) for p in self.parents(v, a) if p not in vs]
        return out

    # ------------------------------------------------------------------ graphs
    def graph(self, action: str | int | None = None):
        """The two-slice DBN as a networkx ``DiGraph``.

        Nodes are ``(variable, 0)`` and ``(variable, 1)`` plus ``("reward", 1)``
        and ``("terminal", 1)``; each edge has an ``actions`` attribute, the
        list of actions under which it holds. With ``action`` given, only the
        edges that hold under it.

        Examples
        --------
        >>> from factored_reco import load_model
        >>> g = load_model("taxi").dbn.graph()
        >>> g.edges[("y", 0), ("x", 1)]["actions"]
        ['east', 'west']
        """
        import networkx as nx

        g = nx.DiGraph()
        for v in self.variables:
            g.add_node((v, 0), variable=v, slice=0)
            g.add_node((v, 1), variable=v, slice=1)
        acts = self.actions if action is None else (self._action_name(action),)
        for a in acts:
            for v in self.variables:
                for p in self.parents(v, a):
                    if g.has_edge((p, 0), (v, 1)):
                        g.edges[(p, 0), (v, 1)]["actions"].append(a)
                    else:
                        g.add_edge((p, 0), (v, 1), actions=[a])
        for node, parents in (
            ("reward", self.reward_parents()),
            ("terminal", self.terminal_parents()),
        ):
            g.add_node((node, 1), variable=node, slice=1)
            for p in parents:
                g.add_edge((p, 0), (node, 1), actions=list(acts))
        return g

    def to_pgmpy(self, action: str | int):
        """The DBN under one action as a pgmpy ``DynamicBayesianNetwork`` (structure only).

        pgmpy's DBN has one structure, so each action gives its own network;
        :class:`~factored_reco.baselines.factored_batch_rl.FactoredBatchRL`
        attaches fitted CPDs to them.
        """
        from pgmpy.models import DynamicBayesianNetwork

        a = self._action_name(action)
        dbn = DynamicBayesianNetwork()
        dbn.add_nodes_from(self.variables)
        edges = []
        for v in self.variables:
            for p in self.parents(v, a):
                edges.append(((p, 0), (v, 1)))
        dbn.add_edges_from(edges)
        return dbn

    def to_dict(self) -> dict:
        """The ``[dbn]`` table of the model file."""
        out: dict = {}
        if self.reward is not None:
            out["reward"] = list(self.reward)
        if self.terminal is not None:
            out["terminal"] = list(self.terminal)
        out["default"] = {v: list(ps) for v, ps in self.default.items()}
        if self.overrides:
            out["action"] = {
                a: {v: list(ps) for v, ps in t.items()} for a, t in self.overrides.items()
            }
        return out

    def __repr__(self) -> str:
        return f"DBN(variables={list(self.variables)}, overrides={list(self.overrides)})"
