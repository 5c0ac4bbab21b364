"""Tables of the Factored Batch RL baseline in pgmpy's form and back (its ``to_pgmpy`` and pgmpy fit)."""

from __future__ import annotations

import numpy as np

__all__ = ["_fresh", "_tabular_cpd", "_pgmpy_table"]


def _fresh(name: str, taken: set) -> str:
    while name in taken:
        name += "_"
    return name


def _tabular_cpd(node, node_states, table: np.ndarray, parents, labels: dict):
    """A pgmpy ``TabularCPD`` from an ``(n_configs, card)`` table (parents in model order)."""
    from pgmpy.factors.discrete import TabularCPD

    evidence = [(p, 0) for p in parents]
    state_names = {node: list(node_states)}
    state_names.update({(p, 0): labels[p] for p in parents})
    return TabularCPD(
        node,
        len(node_states),
        np.ascontiguousarray(table.T),
        evidence=evidence or None,
        evidence_card=[len(labels[p]) for p in parents] or None,
        state_names=state_names,
    )


def _pgmpy_table(cpd, order: dict) -> np.ndarray:
    """A pgmpy CPD as an ``(n_configs, card)`` table with its parents in model order."""
    # (card, *evidence cards), evidence in pgmpy's (sorted) order
    values = np.asarray(cpd.values, dtype=np.float64)
    evidence = list(cpd.variables[1:])
    perm = [0] + [1 + evidence.index(e) for e in sorted(evidence, key=order.__getitem__)]
    values = values.transpose(perm)
    return values.reshape(values.shape[0], -1).T.copy()
