"""The structure Factored Batch RL fits: the DBN's parent sets, their configurations, the counts.

:class:`_Structure` (one per model, cached): every distinct parent set of the
next-state variables under every action and of the reward and terminal
nodes, the configuration of every ground state in each, and the rows of
every ``(action, state)`` in a variable's stacked CPD table;
:func:`_count` and :func:`_normalize` turn data into CPDs.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.space import FactoredSpace, radix_multipliers

__all__ = ["_ParentSet", "_Structure", "_structure", "_count", "_normalize"]


@dataclass(frozen=True)
class _ParentSet:
    """One distinct tuple of parent variables and its configuration indexing."""

    indices: tuple[int, ...]  # variable indices, model order
    multipliers: np.ndarray  # mixed radix over the parents' sizes (first most significant)
    n_configs: int
    state_configs: np.ndarray  # configuration id of every ground state, (S,)

    def configs(self, states: np.ndarray) -> np.ndarray:
        if not self.indices:
            return np.zeros(len(states), dtype=np.int64)
        return states[:, list(self.indices)] @ self.multipliers


class _Structure:
    """Parent sets of every (action, variable) and of the reward and terminal nodes.

    Built once per model (cached): the parent configuration of every ground
    state for every distinct parent set, which both fitting and the ground
    tables use.
    """

    def __init__(self, model: FactoredModel):
        model.require_discrete("FactoredBatchRL")
        self.sizes = model.sizes
        self.space = FactoredSpace(self.sizes)
        all_states = self.space.all_states()
        order = {v: i for i, v in enumerate(model.variable_names)}
        sets: dict[tuple[int, ...], int] = {}
        self.parent_sets: list[_ParentSet] = []

        def intern(names) -> int:
            idx = tuple(sorted(order[n] for n in names))
            if idx not in sets:
                sizes = self.sizes[list(idx)] if idx else np.zeros(0, dtype=np.int64)
                mult = radix_multipliers(sizes) if idx else np.zeros(0, dtype=np.int64)
                n_cfg = math.prod(int(s) for s in sizes) if idx else 1
                ps = _ParentSet(idx, mult, n_cfg, np.zeros(0, dtype=np.int64))
                ps = _ParentSet(idx, mult, n_cfg, ps.configs(all_states))
                sets[idx] = len(self.parent_sets)
                self.parent_sets.append(ps)
            return sets[idx]

        # var_sets[a][v]: index into parent_sets of the parents of v' under a
        self.var_sets = [
            [intern(model.dbn.parents(v, a)) for v in model.variable_names] for a in model.actions
        ]
        self.reward_set = intern(model.dbn.reward_parents())
        self.terminal_set = intern(model.dbn.terminal_parents())
        # per variable, its CPDs of every action stacked (action a's configurations at rows
        # offsets[v][a]:offsets[v][a + 1]): the row of every (a, s), the distinct parent sets
        # and which of them each action uses
        A = model.n_actions
        self.offsets, self.rows, self.sets, self.set_of = [], [], [], []
        for v in range(model.n_variables):
            used = [self.var_sets[a][v] for a in range(A)]
            n_cfg = [self.parent_sets[j].n_configs for j in used]
            off = np.concatenate([[0], np.cumsum(n_cfg)]).astype(np.int64)
            self.offsets.append(off)
            self.rows.append(
                np.stack([self.parent_sets[j].state_configs + off[a] for a, j in enumerate(used)])
            )
            distinct = list(dict.fromkeys(used))
            self.sets.append(distinct)
            self.set_of.append(np.array([distinct.index(j) for j in used], dtype=np.int64))


_STRUCTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _structure(model: FactoredModel) -> _Structure:
    s = _STRUCTURES.get(model)
    if s is None:
        s = _STRUCTURES[model] = _Structure(model)
    return s


def _count(actions, configs, values, n_actions: int, n_configs: int, n_values: int):
    """``(N[a, c, x], N[a, c])``: how often value ``x`` follows configuration ``c`` under action ``a``, and in all."""
    rows = actions * n_configs + configs
    counts = np.bincount(rows * n_values + values, minlength=n_actions * n_configs * n_values)
    totals = np.bincount(rows, minlength=n_actions * n_configs)
    return counts.reshape(n_actions, n_configs, n_values), totals.reshape(n_actions, n_configs)


def _cpd_views(model, st: _Structure, tables: list) -> dict:
    """``cpds_[action][variable]``: views of each variable's stacked table (all actions' rows)."""
    return {
        aname: {
            var.name: tables[v][st.offsets[v][a] : st.offsets[v][a + 1]]
            for v, var in enumerate(model.variables)
        }
        for a, aname in enumerate(model.actions)
    }


def _normalize(counts: np.ndarray, prior: float, totals: np.ndarray | None = None) -> np.ndarray:
    """Rows of ``counts + prior`` divided by their sums; an all-zero row becomes uniform.

    Maximum likelihood (``prior=0``) follows pgmpy's convention for a parent
    configuration never seen: a uniform distribution. ``totals``: the rows'
    sums of ``counts`` when the caller has them (integers, so their float
    is the row's float sum exactly; used without a prior).
    """
    c = counts.astype(np.float64)
    if prior:  # (counts + 0.0 is counts)
        c += prior
    if prior or totals is None:
        tot = c.sum(axis=-1, keepdims=True)
    else:
        tot = totals.astype(np.float64)[..., None]
    seen = tot > 0
    out = c / np.where(seen, tot, 1.0)  # c / tot where seen (no division by zero to silence)
    out[~seen[..., 0]] = 1.0 / c.shape[-1]
    return out
