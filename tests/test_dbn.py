"""The declared DBN: parents, closures, closed abstractions, networkx and pgmpy views."""

from __future__ import annotations

import itertools

import pytest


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
    assert g.in_degree(("reward", 1)) == 4


def test_pgmpy_structure(taxi_model):
    pytest.importorskip("pgmpy")
    dbn = taxi_model.dbn.to_pgmpy("east")
    assert (("y", 0), ("x", 1)) in set(dbn.edges())
    assert (("y", 0), ("x", 1)) not in set(taxi_model.dbn.to_pgmpy("north").edges())
