"""The declared two-slice dynamic Bayesian network of a factored model.

The DBN is the single source for structural consistency, candidate
abstractions (variable sets closed under parents), the Factored Batch RL
baseline and the export to pgmpy. Nodes are ``(variable, 0)`` (current slice)
and ``(variable, 1)`` (next slice); edges carry the actions under which they
hold. Three more next-slice nodes describe how a step ends, per action: the
reward, the episode end (``terminal``) and the *failure* (a step the user does
not want: a hole, a crash, a cliff; see :mod:`factored_reco.model.failure`).
In graphs they are the plain
strings ``"reward"``, ``"terminal"`` and ``"failure"``, which can never equal a
variable's ``(name, slice)`` key, so a variable may have any of those names.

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
>>> dbn.terminal_parents("north"), dbn.terminal_parents("dropoff")  # only dropoff ends
((), ('y', 'x', 'passenger', 'destination'))
>>> dbn.failure_parents("dropoff")      # ... and that end is the goal, never a failure
()
>>> cliff = DBN(["row", "col"], ["right"], {"row": ("row",), "col": ("col",)}, terminal=(),
...             reward=("row", "col"), step_failures=True)
>>> cliff.failure_parents("right")       # a cliff: a step that does not end can fail
('row', 'col')
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence

from factored_reco.exceptions import UnknownNameError

__all__ = ["DBN", "END_NODES", "ALWAYS"]

#: The nodes of a step's end, in report order: reward, episode end, failure end.
END_NODES = ("reward", "terminal", "failure")

#: ``terminal = "always"``: the action always ends the episode (its end depends on nothing).
ALWAYS = "always"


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
    reward, terminal, failure : tuple of str or None
        Parents of the reward, episode-end and failure nodes under every
        action (``[dbn]`` of the model file); None: not declared. ``terminal``
        may be :data:`ALWAYS` (``"always"``): every action ends the episode.
    ends : dict of str to dict, optional
        ``ends[action][node]`` (node one of :data:`END_NODES`) replaces the
        parents of that node under that action (``[dbn.ends.ACTION]``);
        ``ends[action]["terminal"]`` may be :data:`ALWAYS`.
    step_failures : bool
        A step that does not end the episode can be a failure (the model's
        ``[failure]`` declares ``reward_below``).

    Notes
    -----
    Undeclared end nodes are read conservatively (:meth:`end_parents`): the
    reward and the episode end depend on every variable. An undeclared
    failure node has the parents of every step the failure rule can flag:
    with ``step_failures``, those of the reward and the episode end under the
    same action (a failure is a function of the step's reward and end);
    otherwise the failures are ends, the node has the parents of the episode
    end (every end counts as a possible failure), and under an action that
    never ends an episode (``terminal = []``) it has none. An action declared
    to always end the episode (``terminal = "always"``, :meth:`ends_always`)
    has an episode end without parents that is always true; its failure
    node, when not declared, depends on every variable. Such an action never
    moves a recovery MDP (it ends the episode): it is never recovery-relevant.

    Examples
    --------
    >>> dbn = DBN(["a"], ["go", "stop"], {"a": ("a",)}, terminal=(),
    ...           ends={"stop": {"terminal": "always"}})
    >>> dbn.ends_always("stop"), dbn.ends_always("go"), dbn.terminal_parents("stop")
    (True, False, ())
    >>> dbn.always_ending(), dbn.to_dict()["ends"]
    (('stop',), {'stop': {'terminal': 'always'}})
    """

    def __init__(
        self,
        variables: Sequence[str],
        actions: Sequence[str],
        default: dict[str, tuple[str, ...]],
        overrides: dict[str, dict[str, tuple[str, ...]]] | None = None,
        reward: tuple[str, ...] | None = None,
        terminal: tuple[str, ...] | None = None,
        failure: tuple[str, ...] | None = None,
        ends: dict[str, dict[str, tuple[str, ...]]] | None = None,
        *,
        step_failures: bool = False,
    ):
        self.variables = tuple(variables)
        self.step_failures = bool(step_failures)
        self.actions = tuple(actions)
        self.default = {v: tuple(default[v]) for v in self.variables}
        self.overrides = {a: dict(t) for a, t in (overrides or {}).items()}
        self.reward = tuple(reward) if reward is not None else None
        #: Whether ``[dbn] terminal = "always"``: every action (unless overridden) ends the episode.
        self.terminal_always = terminal == ALWAYS
        self.terminal = (
            () if self.terminal_always else (tuple(terminal) if terminal is not None else None)
        )
        self.failure = tuple(failure) if failure is not None else None
        always = set()
        for a, t in (ends or {}).items():
            if t and t.get("terminal") == ALWAYS:
                always.add(a)
        #: The actions whose own ``[dbn.ends.ACTION] terminal`` is ``"always"``.
        self.always_own = frozenset(always)
        self.ends = {
            a: {n: () if ps == ALWAYS else tuple(ps) for n, ps in t.items()}
            for a, t in (ends or {}).items()
            if t
        }
        for a, t in self.ends.items():
            if a not in self.actions:
                raise UnknownNameError(f"unknown action {a!r} (actions: {', '.join(self.actions)})")
            for n in t:
                if n not in END_NODES:
                    raise UnknownNameError(
                        f"unknown end node {n!r} (nodes: {', '.join(END_NODES)})"
                    )

    # ----------------------------------------------------------------- queries
    def ends_always(self, action: str | int) -> bool:
        """Whether ``action`` always ends the episode (``terminal = "always"``)."""
        a = self._action_name(action)
        if a in self.always_own:
            return True
        return self.terminal_always and "terminal" not in self.ends.get(a, {})

    def always_ending(self) -> tuple[str, ...]:
        """The actions that always end the episode, in action order."""
        found = self.__dict__.get("_always_ending")
        if found is None:  # asked by every recovery MDP: once per DBN, like _action_set
            found = self.__dict__["_always_ending"] = tuple(
                a for a in self.actions if self.ends_always(a)
            )
        return found

    def _action_name(self, action: str | int) -> str:
        if isinstance(action, str):
            known = self.__dict__.get("_action_set")
            if known is None:  # a set, not the tuple: O(1) per query with 10^4 actions
                known = self.__dict__["_action_set"] = frozenset(self.actions)
            if action not in known:
                raise UnknownNameError(
                    f"unknown action {action!r} (actions: {', '.join(self.actions)})"
                )
            return action
        return self.actions[int(action)]

    def parents(self, variable: str, action: str | int) -> tuple[str, ...]:
        """Current-slice parents of ``variable'`` under ``action`` (model order)."""
        a = self._action_name(action)
        if variable not in self.default:
            raise UnknownNameError(
                f"unknown variable {variable!r} (variables: {', '.join(self.variables)})"
            )
        return self.overrides.get(a, {}).get(variable, self.default[variable])

    def end_parents(self, node: str, action: str | int | None = None) -> tuple[str, ...]:
        """Parents of an end node (``"reward"``, ``"terminal"`` or ``"failure"``) under ``action``.

        The action's ``[dbn.ends.ACTION]`` entry, else the ``[dbn]`` one, else
        the conservative default: every variable for the reward and the
        episode end; for the failure node, the episode end's parents (and the
        reward's too when a step that does not end can fail, ``step_failures``).
        When failures are ends only, under an action that never ends an episode
        (no terminal parents) the failure node has no parents. Without
        ``action``: the union over all actions (model order), the parents the
        node has under some action.

        Examples
        --------
        >>> dbn = DBN(["a", "b"], ["stay", "jump"], {"a": ("a",), "b": ("b",)},
        ...           terminal=(), ends={"jump": {"terminal": ("a", "b"), "failure": ("b",)}})
        >>> dbn.end_parents("terminal", "stay"), dbn.end_parents("terminal", "jump")
        ((), ('a', 'b'))
        >>> dbn.end_parents("failure", "jump"), dbn.end_parents("failure")
        (('b',), ('b',))
        >>> dbn.end_parents("reward", "stay")        # not declared: every variable
        ('a', 'b')
        """
        if node not in END_NODES:
            raise UnknownNameError(f"unknown end node {node!r} (nodes: {', '.join(END_NODES)})")
        if action is None:
            union = {p for a in self.actions for p in self.end_parents(node, a)}
            return tuple(v for v in self.variables if v in union)
        a = self._action_name(action)
        own = self.ends.get(a, {})
        if node in own:
            return own[node]
        if node == "failure":
            terminal = self.end_parents("terminal", a)
            if self.ends_always(a):  # it always ends: a failure or not, by every variable
                return self.failure if self.failure is not None else self.variables
            if self.step_failures:
                if self.failure is not None:
                    return self.failure
                both = set(terminal) | set(self.end_parents("reward", a))
                return tuple(v for v in self.variables if v in both)
            if not terminal:
                return ()
            return self.failure if self.failure is not None else terminal
        declared = self.reward if node == "reward" else self.terminal
        return declared if declared is not None else self.variables

    def reward_parents(self, action: str | int | None = None) -> tuple[str, ...]:
        """Parents of the reward node under ``action`` (see :meth:`end_parents`)."""
        return self.end_parents("reward", action)

    def terminal_parents(self, action: str | int | None = None) -> tuple[str, ...]:
        """Parents of the episode-end node under ``action`` (see :meth:`end_parents`)."""
        return self.end_parents("terminal", action)

    def failure_parents(self, action: str | int | None = None) -> tuple[str, ...]:
        """Parents of the failure node under ``action`` (see :meth:`end_parents`)."""
        return self.end_parents("failure", action)

    def declares(self, node: str, action: str | int | None = None) -> bool:
        """Whether the model file gives the parents of an end node (under ``action``, or anywhere).

        >>> from factored_reco import load_model
        >>> dbn = load_model("taxi").dbn
        >>> dbn.declares("failure"), dbn.declares("terminal", "dropoff")
        (True, True)
        """
        if node not in END_NODES:
            raise UnknownNameError(f"unknown end node {node!r} (nodes: {', '.join(END_NODES)})")
        top = {"reward": self.reward, "terminal": self.terminal, "failure": self.failure}[node]
        if top is not None:
            return True
        if action is None:
            return any(node in t for t in self.ends.values())
        return node in self.ends.get(self._action_name(action), {})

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
        self, actions: Iterable[str | int] | Callable | None = None, *, limit: int | None = None
    ) -> list[tuple[str, ...]]:
        """Every non-empty variable set closed under parents for ``actions``.

        Sorted by size, then by model order; each set is in model order. The
        enumeration walks the closures of unions of single-variable closures,
        so it is meant for models with up to about 20 variables.

        Parameters
        ----------
        actions : sequence of action names or indices, or callable, optional
            The actions whose parents count (default: all). A callable maps a
            variable set (a tuple in model order) to the actions *it* is
            closed under, e.g. its recovery-relevant actions (Definition 4):
            a set is then closed when it holds the parents of its members
            under its own actions, and each candidate is grown until it is.
        limit : int, optional
            Stop after this many sets (the first ones the enumeration finds).

        Examples
        --------
        >>> from factored_reco import load_model
        >>> dbn = load_model("taxi").dbn
        >>> dbn.closed_abstractions(["north", "south"])[:3]
        [('y',), ('x',), ('passenger',)]
        >>> dbn.closed_abstractions(lambda vs: ["east"] if vs == ("x",) else [])[:2]
        [('y',), ('passenger',)]
        """
        order = {v: i for i, v in enumerate(self.variables)}

        def canon(vs) -> tuple[str, ...]:
            return tuple(sorted(vs, key=order.get))

        def by_size(t: tuple[str, ...]):
            return (len(t), [order[v] for v in t])

        if callable(actions):
            actions_of = actions
            cache: dict[frozenset, tuple[str, ...]] = {}

            def close(vs: frozenset) -> tuple[str, ...]:
                # the actions grow with the set: close again until it stops growing
                if vs not in cache:
                    grown = vs
                    while True:
                        bigger = frozenset(self.parent_closure(grown, actions_of(canon(grown))))
                        if bigger == grown:
                            break
                        grown = bigger
                    cache[vs] = canon(grown)
                return cache[vs]

        else:
            acts = list(self.actions if actions is None else actions)

            def close(vs: frozenset) -> tuple[str, ...]:
                return canon(self.parent_closure(vs, acts))

        # closures of single variables generate the lattice: a closed set is the
        # closure of the union of its members' closures
        atoms = sorted({close(frozenset([v])) for v in self.variables}, key=by_size)
        found: set[tuple[str, ...]] = set()
        for r in range(1, len(atoms) + 1):
            for combo in itertools.combinations(atoms, r):
                union = frozenset().union(*combo)
                # under fixed actions a union of closed sets is closed already
                found.add(close(union) if callable(actions) else canon(union))
                if limit is not None and len(found) >= limit:
                    return sorted(found, key=by_size)
        return sorted(found, key=by_size)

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

    def end_violations(
        self, variables: Iterable[str], actions: Iterable[str | int], node: str = "failure"
    ) -> list[tuple[str, tuple[str, ...]]]:
        """``(action, parents outside variables)`` of an end node, for the actions where some are.

        >>> from factored_reco import load_model
        >>> dbn = load_model("taxi").dbn
        >>> dbn.end_violations(["y"], ["north", "dropoff"], node="terminal")
        [('dropoff', ('x', 'passenger', 'destination'))]
        >>> dbn.end_violations(["y"], ["north", "dropoff"])    # failure: none declared
        []
        """
        vs = set(variables)
        out = []
        for a in (self._action_name(x) for x in actions):
            outside = tuple(p for p in self.end_parents(node, a) if p not in vs)
            if outside:
                out.append((a, outside))
        return out

    # ------------------------------------------------------------------ graphs
    def graph(self, action: str | int | None = None):
        """The two-slice DBN as a networkx ``DiGraph``.

        Nodes are ``(variable, 0)`` and ``(variable, 1)`` plus the end nodes
        ``"reward"``, ``"terminal"`` and ``"failure"`` (plain strings, so they
        never collide with a variable of the same name); each edge has an
        ``actions`` attribute, the list of actions under which it holds. With
        ``action`` given, only the edges that hold under it.

        Examples
        --------
        >>> from factored_reco import load_model
        >>> g = load_model("taxi").dbn.graph()
        >>> g.edges[("y", 0), ("x", 1)]["actions"]
        ['east', 'west']
        >>> g.edges[("passenger", 0), "terminal"]["actions"]
        ['dropoff']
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
        for node in END_NODES:
            g.add_node(node, node=node, slice=1)
            for a in acts:
                for p in self.end_parents(node, a):
                    if g.has_edge((p, 0), node):
                        g.edges[(p, 0), node]["actions"].append(a)
                    else:
                        g.add_edge((p, 0), node, actions=[a])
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
        if self.terminal_always:
            out["terminal"] = ALWAYS
        elif self.terminal is not None:
            out["terminal"] = list(self.terminal)
        if self.failure is not None:
            out["failure"] = list(self.failure)
        out["default"] = {v: list(ps) for v, ps in self.default.items()}
        if self.overrides:
            out["action"] = {
                a: {v: list(ps) for v, ps in t.items()} for a, t in self.overrides.items()
            }
        if self.ends:
            out["ends"] = {
                a: {
                    n: ALWAYS if n == "terminal" and a in self.always_own else list(t[n])
                    for n in END_NODES
                    if n in t
                }
                for a in self.actions
                if (t := self.ends.get(a))
            }
        return out

    def __repr__(self) -> str:
        return f"DBN(variables={list(self.variables)}, overrides={list(self.overrides)})"
