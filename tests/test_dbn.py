"""The declared DBN: parents, closures, closed abstractions, networkx and pgmpy views."""

from __future__ import annotations

import itertools

import pytest

from factored_reco.model.dbn import DBN


def test_parents_and_overrides(taxi_model):
    dbn = taxi_model.dbn
    assert dbn.parents("x", "east") == ("y", "x")
    assert dbn.parents("x", 0) == ("x",)
    assert dbn.parents("passenger", "pickup") == ("y", "x", "passenger")
    assert dbn.reward_parents() == taxi_model.variable_names


def test_closed_abstractions_are_exactly_the_closed_subsets(taxi_model):
    dbn = taxi_model.dbn
    names = taxi_model.variable_names
    for actions in (None, ["south", "north"], ["east", "west", "pickup"]):
        brute = set()
        for r in range(1, len(names) + 1):
            for combo in itertools.combinations(names, r):
                if dbn.is_closed(combo, actions):
                    brute.add(combo)
        assert set(dbn.closed_abstractions(actions)) == brute


@pytest.mark.parametrize("seed", range(3))
def test_closed_abstractions_under_their_own_actions_are_exactly_the_self_closed_subsets(
    taxi_model, seed
):
    """With the actions a function of the set (growing with it, as relevant actions do), every
    set closed under its own actions is found, and nothing else."""
    import numpy as np

    dbn = taxi_model.dbn
    names = taxi_model.variable_names
    rng = np.random.default_rng(seed)
    # each variable brings some actions; a set's actions are the union of its variables'
    brings = {v: [a for a in dbn.actions if rng.random() < 0.4] for v in names}

    def actions_of(vs):
        return sorted({a for v in vs for a in brings[v]})

    brute = {
        combo
        for r in range(1, len(names) + 1)
        for combo in itertools.combinations(names, r)
        if dbn.is_closed(combo, actions_of(combo))
    }
    found = dbn.closed_abstractions(actions_of)
    assert set(found) == brute and len(found) == len(brute)
    assert found == sorted(found, key=lambda t: (len(t), [names.index(v) for v in t]))
    first = dbn.closed_abstractions(actions_of, limit=2)
    assert len(first) == min(2, len(brute)) and set(first) <= brute


def test_violations_name_action_variable_parent(taxi_model):
    assert taxi_model.dbn.violations(["x"], ["east", "north"]) == [("east", "x", "y")]
    assert taxi_model.dbn.violations(["y", "x"], range(6)) == []


def test_networkx_graph(taxi_model):
    g = taxi_model.dbn.graph()
    assert g.has_edge(("y", 0), ("x", 1)) and g.edges[("y", 0), ("x", 1)]["actions"] == [
        "east",
        "west",
    ]
    assert not taxi_model.dbn.graph("north").has_edge(("y", 0), ("x", 1))
    # end nodes are plain strings; taxi's reward depends on all four under every action,
    # its episode end on all four under dropoff only, and no end is a failure
    assert g.in_degree("reward") == 4 and g.in_degree("terminal") == 4
    assert g.in_degree("failure") == 0
    assert g.edges[("destination", 0), "terminal"]["actions"] == ["dropoff"]
    assert g.edges[("y", 0), "reward"]["actions"] == ["pickup", "dropoff"]
    assert g.edges[("destination", 0), "reward"]["actions"] == ["dropoff"]
    assert taxi_model.dbn.graph("north").in_degree("terminal") == 0


def test_per_action_end_parents_and_their_defaults():
    dbn = DBN(
        ["a", "b", "c"],
        ["stay", "move", "jump"],
        {"a": ("a",), "b": ("b",), "c": ("c",)},
        reward=("a",),
        failure=("b",),
        ends={
            "stay": {"terminal": ()},
            "jump": {"terminal": ("a", "c"), "failure": ("c",), "reward": ("a", "b")},
        },
    )
    # terminal: per action, else undeclared = every variable
    assert dbn.terminal_parents("stay") == ()
    assert dbn.terminal_parents("move") == ("a", "b", "c")
    assert dbn.terminal_parents("jump") == ("a", "c")
    # failure: per action, else [dbn] failure, except where the action never ends
    assert dbn.failure_parents("stay") == ()
    assert dbn.failure_parents("move") == ("b",)
    assert dbn.failure_parents("jump") == ("c",)
    assert dbn.reward_parents("move") == ("a",) and dbn.reward_parents("jump") == ("a", "b")
    # without an action: the union over actions
    assert dbn.failure_parents() == ("b", "c") and dbn.reward_parents() == ("a", "b")
    assert dbn.end_violations(["a", "c"], ["stay", "move", "jump"]) == [("move", ("b",))]
    assert dbn.end_violations(["c"], ["jump"], node="terminal") == [("jump", ("a",))]
    # failure undeclared anywhere: the episode end's parents (every end may be a failure)
    plain = DBN(["a", "b"], ["go"], {"a": ("a",), "b": ("b",)}, terminal=("a",))
    assert plain.failure_parents("go") == ("a",)
    assert DBN(["a"], ["go"], {"a": ("a",)}).failure_parents("go") == ("a",)
    with pytest.raises(KeyError, match="unknown end node 'done'"):
        dbn.end_parents("done", "stay")


def test_variables_named_like_end_nodes_do_not_collide():
    """A variable may be called reward, terminal or failure: graph keys stay distinct."""
    names = ["reward", "terminal", "failure"]
    dbn = DBN(
        names,
        ["go", "stop"],
        {v: (v,) for v in names},
        overrides={"go": {"failure": ("reward", "failure")}},
        terminal=("terminal",),
        failure=("failure",),
        ends={"stop": {"reward": ("reward", "terminal")}},
    )
    g = dbn.graph()
    for v in names:
        assert (v, 0) in g and (v, 1) in g and v in g
    assert g.nodes["reward"]["node"] == "reward" and g.nodes[("reward", 1)]["variable"] == "reward"
    assert g.edges[("reward", 0), ("failure", 1)]["actions"] == ["go"]
    assert g.edges[("failure", 0), "failure"]["actions"] == ["go", "stop"]
    # reward: every variable under go (not declared), reward and terminal under stop
    assert g.edges[("terminal", 0), "reward"]["actions"] == ["go", "stop"]
    assert g.edges[("failure", 0), "reward"]["actions"] == ["go"]
    assert set(g.predecessors("terminal")) == {("terminal", 0)}
    assert set(g.predecessors(("terminal", 1))) == {("terminal", 0)}
    pytest.importorskip("pgmpy")
    net = dbn.to_pgmpy("go")
    assert (("reward", 0), ("failure", 1)) in set(net.edges())


def test_pgmpy_structure(taxi_model):
    pytest.importorskip("pgmpy")
    dbn = taxi_model.dbn.to_pgmpy("east")
    assert (("y", 0), ("x", 1)) in set(dbn.edges())
    assert (("y", 0), ("x", 1)) not in set(taxi_model.dbn.to_pgmpy("north").edges())
