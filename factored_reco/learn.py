"""Learn the DBN of a tabular model from transitions, with the evidence for every edge.

Most users know their variables and actions but not, per action, which
variables each next value depends on. :func:`learn_dbn` finds, for every
action and every next-slice node (each variable's next value, the reward, the
episode end and the failure end), the smallest parent set the data supports,
says how sure it is, and returns a :class:`LearnedDBN` that writes a model file
(:meth:`LearnedDBN.save`): the input's variables, actions and abstractions,
the learned ``[dbn]`` tables, a comment per edge with its evidence, and a
header naming the data it came from.

Methods
-------
``method="test"`` (default): under an action deterministic in the data, the
exact functional test (the next value is a function of the parents on every
transition; forward, add the variable that removes the most conflicts;
backward, drop every parent not needed); under a stochastic action, the
homogeneity tests of :func:`~factored_reco.consistency.check_consistency`
(G statistic, chi-square or Monte Carlo conditional p-value, Holm's correction
over the first round, then Bonferroni) in a forward-backward search.
``method="score"``: pgmpy's hill climbing (BIC or BDeu) on the two-slice
data of one action, every edge into the current slice and between next-slice
nodes forbidden.

Evidence
--------
Every candidate edge ``parent -> node`` under an action is *learned* (with its
statistic and p-value, the conflicts it removes, or its score gain),
*rejected* (tested: at least ``min_count`` transitions in which the candidate
varies with the learned parents fixed, and every configuration of parents and
candidate that the data shows anywhere tried under this action) or
*untestable* (too few such transitions, or configurations of the state never
tried under this action: an expert that never drives into a wall never shows
that the wall matters). ``assume="conservative"`` (default) keeps untestable
edges in the written DBN, ``"optimistic"`` drops them.

Failures
--------
The data has no failure flag. With ``failure="auto"`` the failure node is
copied from the input model when it declares one (what counts as a failure is
the user's knowledge), else learned from the reward rule of
:func:`~factored_reco.consistency.failing_ends` (an end that pays less than
the best end in the data) when the data has rewards and ends, else left
undeclared (every end a possible failure). The reward and episode-end nodes
are learned when the data has rewards and ``terminated``; otherwise the input
model's declarations are copied.

Examples
--------
Three binary variables; ``b`` copies ``a`` under ``copy`` and stays under
``stay``; ``c`` never changes.

>>> import numpy as np
>>> from factored_reco import FactoredModel, Dataset
>>> model = FactoredModel.from_dict({
...     "variables": {"a": {"size": 2}, "b": {"size": 2}, "c": {"size": 2}},
...     "actions": {"names": ["copy", "stay"]}})
>>> s = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)] * 4)
>>> acts = np.repeat([0, 1], len(s) // 2)
>>> nxt = s.copy(); nxt[acts == 0, 1] = s[acts == 0, 0]
>>> learned = learn_dbn(model, Dataset(model, s, acts, nxt), min_count=4)
>>> learned.dbn.parents("b", "copy"), learned.dbn.parents("b", "stay")
(('a',), ('b',))
>>> [e.status for e in learned.edges if e.action == "copy" and e.node == "b"]
['learned', 'rejected', 'rejected']
>>> text = learned.to_toml()          # a comment per edge: the evidence
>>> print(text.split("[dbn.action.copy]")[1].split("[dbn")[0].strip())
# b' = [a] under copy
#   copy (16 transitions, deterministic):
#     a            learned           without a, 16 transitions in 1 stratum disagree (given nothing else: a=0 -> b'=0; a=1 -> b'=1)
#     b            rejected          no effect on 16 transitions in which b varies given a, 4/4 configurations
#     c            rejected          no effect on 16 transitions in which c varies given a, 4/4 configurations
b = ["a"]

References
----------
Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from Expert
Demonstrations." ICAPS 2021 (the DBN behind Definition 5).
Koller and Friedman. *Probabilistic Graphical Models*, 2009, section 18.4.3
(score-based structure search).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factored_reco import __version__
from factored_reco._io import atomic_write_text
from factored_reco._learn_search import (
    _deterministic_node,
    _edge_evidence,
    _NodeSearch,
    _score_search,
    _stochastic_nodes,
)
from factored_reco._toml import dumps
from factored_reco._utils import as_rng
from factored_reco.consistency._checks import _Context, _nodes
from factored_reco.dataset import Dataset
from factored_reco.dbn import DBN, END_NODES
from factored_reco.exceptions import ConfigError, DatasetError, ModelMismatchError, UnknownNameError
from factored_reco.model import FactoredModel, load_model

__all__ = [
    "learn_dbn",
    "LearnedDBN",
    "LearnedEdge",
    "dbn_differences",
    "METHODS",
    "ASSUMPTIONS",
]

#: Structure-learning methods of :func:`learn_dbn`.
METHODS = ("test", "score")
#: What an untestable edge becomes: kept (conservative) or dropped (optimistic).
ASSUMPTIONS = ("conservative", "optimistic")
_SCORES = ("bic", "bdeu")
_FAILURE_MODES = ("auto", "copy", "learn", "none")
#: Chi-square p-values below this times alpha skip the Monte Carlo test (it could only give its floor).
_DECISIVE = 1e-9


@dataclass(frozen=True)
class LearnedEdge:
    """The evidence for one candidate edge ``parent -> node`` under ``action``.

    Attributes
    ----------
    action : str
    node : str
        The next-slice variable, or ``"reward"``, ``"terminal"``, ``"failure"``.
    kind : str
        ``"variable"`` or the end node's name.
    parent : str
        The current-slice variable.
    status : str
        ``"learned"`` (a parent), ``"rejected"`` (tested, no dependence found)
        or ``"untestable"`` (see :attr:`reason`).
    kept : bool
        Whether the edge is in the learned DBN (learned edges, and untestable
        ones under ``assume="conservative"``).
    test : str
        ``"conflict"`` (deterministic action: functional test), ``"chi2"`` or
        ``"monte-carlo"`` (homogeneity test), ``"bic"``/``"bdeu"`` (score), or
        ``"none"``.
    reason : str
        The evidence in words.
    transitions : int
        Transitions in which ``parent`` varies with the other parents held fixed.
    configurations : tuple of int
        ``(tried, seen)``: configurations of the parents and this candidate
        tried under the action, and seen in the states of all the data
        (absent edges; ``(0, 0)`` for learned ones).
    statistic, p_value, adjusted_p_value : float or None
        The test's G statistic (or, for ``"conflict"``, the transitions that
        disagree without the parent), p-value and Bonferroni/Holm-adjusted p-value.
    score_gain : float or None
        ``method="score"``: the local score with the edge minus without it.
    """

    action: str
    node: str
    kind: str
    parent: str
    status: str
    kept: bool
    test: str
    reason: str
    transitions: int = 0
    configurations: tuple = (0, 0)
    statistic: float | None = None
    p_value: float | None = None
    adjusted_p_value: float | None = None
    score_gain: float | None = None

    @property
    def shown(self) -> str:
        """``x'`` for a variable's next value, the end node's name otherwise."""
        return f"{self.node}'" if self.kind == "variable" else self.node

    def to_dict(self) -> dict:
        return {
            "action": self.action,
            "node": self.node,
            "kind": self.kind,
            "parent": self.parent,
            "status": self.status,
            "kept": self.kept,
            "test": self.test,
            "reason": self.reason,
            "transitions": self.transitions,
            "configurations": list(self.configurations),
            "statistic": self.statistic,
            "p_value": self.p_value,
            "adjusted_p_value": self.adjusted_p_value,
            "score_gain": self.score_gain,
        }


@dataclass(eq=False)
class LearnedDBN:
    """The result of :func:`learn_dbn`: the learned model and the evidence behind it.

    Attributes
    ----------
    model : FactoredModel
        The input model with the learned DBN (``assume`` applied); write it
        with :meth:`save`.
    input_model : FactoredModel
    edges : list of LearnedEdge
        Every candidate edge of every learned ``(action, node)``, in model order.
    nodes : list of dict
        Per learned ``(action, node)``: ``action``, ``node``, ``kind``,
        ``transitions``, ``stochastic`` and ``parents`` (as written).
    copied : dict
        End nodes not learned from the data, and why (``{"failure": "..."}``).
    sources : list of dict
        The data sets: ``role`` (``"data"`` or ``"explore"``), ``source``,
        ``transitions``, ``episodes``, ``explored`` steps, ``sha256`` of the
        arrays and, for a file, ``file_sha256``.
    settings : dict
        The arguments of :func:`learn_dbn`.
    """

    model: FactoredModel
    input_model: FactoredModel
    edges: list
    nodes: list
    copied: dict
    sources: list
    settings: dict
    notes: list = field(default_factory=list)

    @property
    def dbn(self) -> DBN:
        """The learned DBN (``model.dbn``)."""
        return self.model.dbn

    @property
    def untestable(self) -> list[LearnedEdge]:
        """The edges the data could not test (kept or dropped according to ``assume``)."""
        return [e for e in self.edges if e.status == "untestable"]

    def edge(self, action: str, node: str, parent: str) -> LearnedEdge:
        """The evidence for one edge.

        Raises
        ------
        UnknownNameError
            No such learned edge candidate (also a ``KeyError``).
        """
        for e in self.edges:
            if (e.action, e.node, e.parent) == (action, node, parent):
                return e
        raise UnknownNameError(f"no candidate edge {parent} -> {node} under {action} was learned")

    def differences(self, other: DBN | FactoredModel | None = None) -> list[dict]:
        """Where the learned DBN differs from another (default: the input model's DBN).

        See :func:`dbn_differences`; empty when the input model has no DBN.
        """
        if other is None:
            other = self.input_model.dbn
        if isinstance(other, FactoredModel):
            other = other.dbn
        if other is None:
            return []
        nodes = {n["node"] if n["kind"] == "variable" else n["kind"] for n in self.nodes}
        return dbn_differences(self.dbn, other, nodes=nodes)

    # ---------------------------------------------------------------- output
    def to_dict(self) -> dict:
        """Plain JSON types: settings, sources, nodes, edges, the learned ``[dbn]`` table."""
        return {
            "model": self.model.name,
            "input_model_source": self.input_model.source,
            "settings": dict(self.settings),
            "sources": [dict(s) for s in self.sources],
            "copied": dict(self.copied),
            "notes": list(self.notes),
            "nodes": [dict(n) for n in self.nodes],
            "edges": [e.to_dict() for e in self.edges],
            "dbn": self.dbn.to_dict(),
            "differences_from_input": self.differences(),
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent) + "\n"

    def to_toml(self) -> str:
        """The learned model file: header, the input's tables, the learned DBN, evidence comments."""
        return dumps(self.model.to_dict(), _comments(self))

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_toml` atomically; :func:`~factored_reco.load_model` reads it back."""

        return atomic_write_text(path, self.to_toml())

    def summary(self) -> str:
        """A few lines for the terminal: edges per status, untestable edges, differences."""
        count = Counter(e.status for e in self.edges)
        what = "kept" if self.settings["assume"] == "conservative" else "dropped"
        unt = f"{count['untestable']} untestable"
        if count["untestable"]:
            unt += f" ({what}: assume {self.settings['assume']})"
        lines = [
            f"learned {_plural(count['learned'], 'edge')} from "
            f"{_plural(sum(s['transitions'] for s in self.sources), 'transition')}; "
            f"{count['rejected']} candidate edges tested and rejected, {unt}"
        ]
        shown = self.untestable[:8]
        for e in shown:
            lines.append(f"  untestable: {e.parent} -> {e.shown} under {e.action}: {e.reason}")
        if len(self.untestable) > len(shown):
            lines.append(f"  ... and {len(self.untestable) - len(shown)} more untestable edges")
        diffs = self.differences()
        if self.input_model.dbn is not None:
            if diffs:
                lines.append(
                    f"differs from the DBN of {self.input_model.source} in {len(diffs)} places:"
                )
                for d in diffs[:8]:
                    lines.append("  " + _describe_difference(d))
                if len(diffs) > 8:
                    lines.append(f"  ... and {len(diffs) - 8} more")
            else:
                lines.append(f"equal in structure to the DBN of {self.input_model.source}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)

    def __repr__(self) -> str:
        count = Counter(e.status for e in self.edges)
        return (
            f"LearnedDBN(model={self.model.name!r}, learned={count['learned']}, "
            f"rejected={count['rejected']}, untestable={count['untestable']}, "
            f"assume={self.settings['assume']!r})"
        )


# ---------------------------------------------------------------------------
# Comparing DBNs
# ---------------------------------------------------------------------------


def dbn_differences(learned: DBN, reference: DBN, nodes=None) -> list[dict]:
    """Every ``(action, node)`` whose parents differ between two DBNs over the same variables.

    Parameters
    ----------
    learned, reference : DBN
    nodes : iterable of str, optional
        Compare only these nodes (variable names and end-node names); default:
        every variable and every end node.

    Returns
    -------
    list of dict
        ``{"action", "node", "kind", "learned", "reference", "extra", "missing"}``:
        parents of each, the parents only the learned DBN has, and those it lacks.

    Examples
    --------
    >>> from factored_reco import load_model
    >>> taxi, rainy = load_model("taxi").dbn, load_model("taxi_rainy").dbn
    >>> [(d["action"], d["node"], d["extra"]) for d in dbn_differences(rainy, taxi)]
    [('south', 'x', ['y']), ('north', 'x', ['y']), ('east', 'y', ['x']), ('west', 'y', ['x'])]
    """
    if tuple(learned.variables) != tuple(reference.variables) or tuple(learned.actions) != tuple(
        reference.actions
    ):
        raise ConfigError(
            "dbn_differences compares DBNs over the same variables and actions; got "
            f"{list(learned.variables)} / {list(learned.actions)} and "
            f"{list(reference.variables)} / {list(reference.actions)}"
        )
    wanted = None if nodes is None else set(nodes)
    out = []
    for a in learned.actions:
        for node in list(learned.variables) + list(END_NODES):
            if wanted is not None and node not in wanted:
                continue
            if node in END_NODES:
                kind = node
                x, y = learned.end_parents(node, a), reference.end_parents(node, a)
            else:
                kind = "variable"
                x, y = learned.parents(node, a), reference.parents(node, a)
            if set(x) != set(y):
                out.append(
                    {
                        "action": a,
                        "node": node,
                        "kind": kind,
                        "learned": list(x),
                        "reference": list(y),
                        "extra": [p for p in x if p not in y],
                        "missing": [p for p in y if p not in x],
                    }
                )
    return out


def _describe_difference(d: dict) -> str:
    shown = f"{d['node']}'" if d["kind"] == "variable" else d["node"]
    parts = []
    if d["extra"]:
        parts.append("adds " + ", ".join(d["extra"]))
    if d["missing"]:
        parts.append("drops " + ", ".join(d["missing"]))
    return f"{shown} under {d['action']}: {' and '.join(parts)} (declared: [{', '.join(d['reference'])}])"


# ---------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------


def learn_dbn(
    model: FactoredModel | str,
    data: Dataset | str | os.PathLike,
    explore=None,
    *,
    method: str = "test",
    assume: str = "conservative",
    score: str = "bic",
    alpha: float = 0.01,
    min_count: int = 10,
    min_coverage: float = 1.0,
    n_resamples: int = 1999,
    seed: int | np.random.Generator | None = 0,
    failure: str = "auto",
) -> LearnedDBN:
    """Learn, per action, the parents of every next-slice node from transitions.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model (a path or bundled name is loaded); its DBN, if it
        declares one, is not used except to copy the nodes the data cannot
        give (see ``failure``) and to compare with.
    data : Dataset or path
        The expert data.
    explore : Dataset, path or a list of them, optional
        More transitions of the same environment (e.g. ``collect --epsilon``):
        they inform the DBN like the expert data.
    method : {"test", "score"}
        Conditional-independence tests with a forward-backward search, or
        pgmpy's score-based hill climbing (module docstring).
    assume : {"conservative", "optimistic"}
        Keep or drop the untestable edges in the learned DBN.
    score : {"bic", "bdeu"}
        The structure score of ``method="score"``.
    alpha : float
        Family-wise level of the homogeneity tests (stochastic actions).
    min_count : int
        Fewest transitions in which a candidate varies (parents fixed) for its
        absence to count as tested; also the fewest for a homogeneity test.
    min_coverage : float
        Share, in (0, 1], of the configurations of (parents, candidate) seen in
        the states of the data that must be tried under the action for the
        candidate's absence to count as tested (default 1: all of them).
    n_resamples : int
        Monte Carlo tables per test (redrawn with more when near the threshold).
    seed : int, Generator or None
        Randomness of the Monte Carlo tests.
    failure : {"auto", "copy", "learn", "none"}
        The failure node: copied from the input model, learned from the
        reward rule (:func:`~factored_reco.consistency.failing_ends`), or left
        undeclared; ``"auto"`` copies when the input declares one, learns when
        the data has rewards and ends, else leaves it undeclared.

    Returns
    -------
    LearnedDBN

    Raises
    ------
    DatasetError
        No transitions, or a data set of another model (other variables,
        domains or actions).
    ModelFileError
        The model is not tabular.
    ConfigError
        An argument out of range, ``failure="copy"`` for a model without a
        failure node, or ``failure="learn"`` without rewards and ends.

    Examples
    --------
    >>> from factored_reco.collection import collect
    >>> learned = learn_dbn("taxi", collect("taxi", 20, seed=0))
    >>> learned.edge("south", "y", "y").status
    'learned'
    >>> e = learned.edge("east", "x", "y")          # the expert never drives into a wall
    >>> e.status, e.kept
    ('untestable', True)
    >>> print(e.reason)
    20 of 25 configurations of (y, x) seen in the data never tried under east (e.g. y=0, x=0; y=0, x=1; y=0, x=4 and 17 more)
    """

    model = load_model(model)
    model.require_discrete("learn_dbn")
    if method not in METHODS:
        raise ConfigError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if assume not in ASSUMPTIONS:
        raise ConfigError(f"assume must be one of {', '.join(ASSUMPTIONS)}; got {assume!r}")
    if score not in _SCORES:
        raise ConfigError(f"score must be one of {', '.join(_SCORES)}; got {score!r}")
    if failure not in _FAILURE_MODES:
        raise ConfigError(f"failure must be one of {', '.join(_FAILURE_MODES)}; got {failure!r}")
    if not (isinstance(alpha, (int, float)) and 0.0 < alpha < 1.0):
        raise ConfigError(f"alpha must satisfy 0 < alpha < 1; got {alpha!r}")
    if not (isinstance(min_coverage, (int, float)) and 0.0 < min_coverage <= 1.0):
        raise ConfigError(f"min_coverage must satisfy 0 < min_coverage <= 1; got {min_coverage!r}")
    for name, value, low in (("min_count", min_count, 1), ("n_resamples", n_resamples, 99)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ConfigError(f"{name} must be an integer >= {low}; got {value!r}")

    parts = [("data", _bind(model, data))]
    if explore is not None:
        if isinstance(explore, (Dataset, str, os.PathLike)):
            explore = [explore]
        parts += [("explore", _bind(model, e)) for e in explore]
    sources = [_describe_source(role, d, original) for role, (d, original) in parts]
    datasets = [d for _, (d, _) in parts]
    if sum(len(d) for d in datasets) == 0:
        raise DatasetError(
            f"{', '.join(d.source for d in datasets)}: no transitions; nothing to learn a DBN from"
        )
    all_data = datasets[0] if len(datasets) == 1 else Dataset.concatenate(datasets)
    if len(datasets) > 1:
        all_data.source = " + ".join(d.source for d in datasets)

    has_ends = all_data.rewards is not None and all_data.terminated is not None
    declared_failure = model.dbn is not None and model.dbn.declares("failure")
    if failure == "auto":
        failure = "copy" if declared_failure else "learn" if has_ends else "none"
    elif failure == "copy" and not declared_failure:
        raise ConfigError(
            f"{model.source}: failure='copy' (--failure copy) needs a failure node in the input "
            "model ([dbn] failure or [dbn.ends.ACTION] failure); use learn or none"
        )
    elif failure == "learn" and not has_ends:
        raise ConfigError(
            f"{all_data.source}: failure='learn' (--failure learn) needs rewards and terminated "
            "flags in every data set; use copy or none"
        )

    ctx = _Context(model, all_data, as_rng(seed), float(alpha), int(min_count), int(n_resamples), 3)
    ctx.decisive = _DECISIVE * float(alpha)
    targets = [n for n in _nodes(model, all_data) if n.kind != "failure" or failure == "learn"]
    results = []
    for a in range(model.n_actions):
        rows = np.flatnonzero(all_data.actions == a)
        for node in targets:
            results.append(_NodeSearch(a, node, rows, bool(ctx.stochastic[a])))
    if method == "score":
        _score_search(ctx, results, score)
    else:
        for res in results:
            if not res.stochastic:
                _deterministic_node(ctx, res)
        _stochastic_nodes(ctx, [r for r in results if r.stochastic and len(r.rows)])

    edges, nodes, chosen, notes = [], [], {}, []
    names = model.variable_names
    for res in results:
        absent = _edge_evidence(ctx, res, all_data.states, float(min_coverage))
        for ev in absent:
            t = res.absent_tests.get(ev.parent)
            if t is not None:
                ev.test, ev.statistic, ev.p_value = t.method, t.statistic, t.p_value
                ev.adjusted_p_value = t.adjusted
                ev.reason += (
                    f"; {t.method} test: G = {t.statistic:.4g}, p = {t.p_value:.3g} "
                    f"(adjusted {t.adjusted:.3g})"
                )
            elif res.stochastic and method == "test" and ev.status != "untestable":
                ev.test = "none"
            if ev.parent in res.absent_gains:
                ev.test = score
                ev.score_gain = res.absent_gains[ev.parent]
                ev.reason += f"; {score.upper()} change {ev.score_gain:.4g} if added"
        by_parent = {ev.parent: ev for ev in res.evidence + absent}
        keep = [
            q
            for q in range(model.n_variables)
            if by_parent[q].status == "learned"
            or (by_parent[q].status == "untestable" and assume == "conservative")
        ]
        node = res.node
        label = node.name if node.kind == "variable" else node.kind
        action = model.actions[res.action]
        if node.kind in ("terminal", "failure") and not keep and len(res.rows):
            out = node.out[res.rows]
            if out.min() == 1:  # always ends: [] would read "never ends"
                keep = list(range(model.n_variables))
                notes.append(
                    f"{label} under {action} is true on every transition; it is written with "
                    "every variable as a parent, since [] would mean it never happens"
                )
        for q in range(model.n_variables):
            ev = by_parent[q]
            edges.append(
                LearnedEdge(
                    action=action,
                    node=label,
                    kind=node.kind,
                    parent=names[q],
                    status=ev.status,
                    kept=q in keep,
                    test=ev.test,
                    reason=ev.reason,
                    transitions=int(ev.transitions),
                    configurations=tuple(int(x) for x in ev.configurations),
                    statistic=None if ev.statistic is None else float(ev.statistic),
                    p_value=None if ev.p_value is None else float(ev.p_value),
                    adjusted_p_value=None
                    if ev.adjusted_p_value is None
                    else float(ev.adjusted_p_value),
                    score_gain=None if ev.score_gain is None else float(ev.score_gain),
                )
            )
        chosen[(action, label)] = tuple(names[q] for q in keep)
        nodes.append(
            {
                "action": action,
                "node": label,
                "kind": node.kind,
                "transitions": int(len(res.rows)),
                "stochastic": bool(res.stochastic),
                "parents": list(chosen[(action, label)]),
            }
        )
    for a in model.actions:
        if not np.any(all_data.actions == model.action_index(a)):
            notes.append(f"no transitions under {a}: every edge under it is untestable")

    learned_nodes = {n.name if n.kind == "variable" else n.kind for n in targets}
    copied = {}
    for node in END_NODES:
        if node in learned_nodes:
            continue
        if node == "failure":
            copied[node] = {
                "copy": "copied from the input model: the data has no failure flag, and what "
                "counts as a failure is the model's declaration",
                "none": "not declared: the data has no failure flag (and no rewards and ends to "
                "apply the reward rule to), so every end counts as a possible failure",
            }[failure]
        elif model.dbn is not None and model.dbn.declares(node):
            copied[node] = (
                f"copied from the input model: the data has no "
                f"{'rewards' if node == 'reward' else 'terminated flags'}"
            )
        else:
            copied[node] = (
                f"not declared (every variable a parent): the data has no "
                f"{'rewards' if node == 'reward' else 'terminated flags'}"
            )
    dbn, dropped = _assemble(model, chosen, copied)
    notes += dropped
    doc = model.to_dict()
    doc["dbn"] = dbn.to_dict()
    doc["model"]["description"] = (
        model.description + "; " if model.description else ""
    ) + "DBN learned from data (factored-reco learn-dbn)"
    learned_model = FactoredModel.from_dict(doc, source=f"<learned from {model.source}>")
    settings = {
        "method": method,
        "score": score if method == "score" else None,
        "assume": assume,
        "alpha": float(alpha),
        "min_count": int(min_count),
        "min_coverage": float(min_coverage),
        "n_resamples": int(n_resamples),
        "seed": seed if isinstance(seed, (int, type(None))) else "Generator",
        "failure": failure,
    }
    return LearnedDBN(
        model=learned_model,
        input_model=model,
        edges=edges,
        nodes=nodes,
        copied=copied,
        sources=sources,
        settings=settings,
        notes=notes,
    )


def _bind(model: FactoredModel, data) -> tuple[Dataset, object]:
    """``data`` as a Dataset of ``model`` (loaded from a path, or re-validated); and the original."""
    if isinstance(data, (str, os.PathLike)):
        return Dataset.load(data, model), data
    if not isinstance(data, Dataset):
        raise DatasetError(f"data must be a Dataset or a data set path; got {type(data).__name__}")
    other = data.model
    same = (
        other.variable_names == model.variable_names
        and tuple(other.sizes) == tuple(model.sizes)
        and other.actions == model.actions
    )
    if not same:  # another DBN is fine (that is what is learned); other variables are not
        raise ModelMismatchError(
            f"{data.source}: the data set belongs to model {other.name!r}, not {model.name!r}: "
            f"its variables ({', '.join(v.describe() for v in other.variables)}) or actions "
            f"({', '.join(other.actions)}) differ; load it with Dataset.load(path, model)"
        )
    if other is model:
        return data, None
    return (
        Dataset(
            model,
            data.states,
            data.actions,
            data.next_states,
            data.rewards,
            data.terminated,
            data.episode,
            data.supervised,
            data.explored,
            source=data.source,
        ),
        None,
    )


def _array_hash(d: Dataset) -> str:
    h = hashlib.sha256()
    for name in ("states", "actions", "next_states", "rewards", "terminated", "episode"):
        arr = getattr(d, name)
        if arr is None:
            continue
        h.update(name.encode())
        arr = np.ascontiguousarray(arr, dtype=np.float64 if arr.dtype.kind == "f" else np.int64)
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _describe_source(role: str, d: Dataset, original) -> dict:
    out = {
        "role": role,
        "source": d.source,
        "transitions": len(d),
        "episodes": d.n_episodes,
        "rewards": d.rewards is not None,
        "terminated": d.terminated is not None,
        "sha256": _array_hash(d),
    }
    if original is not None and Path(original).is_file():
        out["file_sha256"] = hashlib.sha256(Path(original).read_bytes()).hexdigest()
    return out


def _mode(values: list[tuple], own: str | None = None) -> tuple:
    """The most common parent tuple; ties to one holding ``own`` (the variable itself), then the first.

    >>> _mode([("a",), ("b",)], own="b"), _mode([("a",), ("b",), ("a",)], own="b")
    (('b',), ('a',))
    """
    count = Counter(values)
    best = max(count.values())
    tied = [v for v in values if count[v] == best]
    return next((v for v in tied if own in v), tied[0])


def _assemble(model: FactoredModel, chosen: dict, copied: dict) -> tuple[DBN, list[str]]:
    """The learned per-action parents as ``[dbn.default]``/``[dbn.action]`` and ``[dbn]``/``[dbn.ends]``."""
    acts = model.actions
    default, overrides = {}, {}
    for v in model.variable_names:
        per = [chosen[(a, v)] for a in acts]
        default[v] = _mode(per, v)
        for a, ps in zip(acts, per):
            if ps != default[v]:
                overrides.setdefault(a, {})[v] = ps
    top: dict[str, tuple | None] = {}
    ends: dict[str, dict] = {}
    notes = []
    src = model.dbn
    for node in END_NODES:
        if node not in copied:
            per = [chosen[(a, node)] for a in acts]
            top[node] = _mode(per)
            for a, ps in zip(acts, per):
                if ps != top[node]:
                    ends.setdefault(a, {})[node] = ps
        elif src is not None and src.declares(node) and not copied[node].startswith("not "):
            top[node] = getattr(src, node)
            for a in acts:
                if node in src.ends.get(a, {}):
                    ends.setdefault(a, {})[node] = src.ends[a][node]
        else:
            top[node] = None
    # a failure is an end: no failure parents under an action the learned DBN says never ends
    probe = DBN(
        model.variable_names, acts, default, overrides, top["reward"], top["terminal"], None, ends
    )
    for a in acts:
        if ends.get(a, {}).get("failure") and not probe.terminal_parents(a):
            del ends[a]["failure"]
            notes.append(
                f"[dbn.ends.{a}] failure of the input model dropped: the learned DBN says {a} "
                "never ends an episode"
            )
    ends = {a: t for a, t in ends.items() if t}
    dbn = DBN(
        model.variable_names,
        acts,
        default,
        overrides,
        top["reward"],
        top["terminal"],
        top["failure"],
        ends,
    )
    return dbn, notes


# ---------------------------------------------------------------------------
# The model file's comments
# ---------------------------------------------------------------------------


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _comments(learned: LearnedDBN) -> dict:
    s = learned.settings
    model = learned.model
    dbn = model.dbn
    inp = learned.input_model
    header = [
        f"Learned by factored-reco learn-dbn (factored_reco {__version__}) from {inp.source}",
        f"  (input model sha256 {inp.content_hash}).",
    ]
    for src in learned.sources:
        line = (
            f"{src['role']}: {src['source']}: {_plural(src['transitions'], 'transition')}, "
            f"{_plural(src['episodes'], 'episode')}, arrays sha256 {src['sha256']}"
        )
        header.append(line)
        if "file_sha256" in src:
            header.append(f"  file sha256 {src['file_sha256']}")
    if s["method"] == "test":
        how = (
            "method test: exact functional test under deterministic actions; under stochastic "
            f"ones G tests (chi-square or Monte Carlo, {s['n_resamples']} tables), Holm then "
            f"Bonferroni at alpha {s['alpha']}; seed {s['seed']}"
        )
    else:
        how = (
            f"method score: pgmpy hill climbing with the {s['score'].upper()} score, DBN edges only"
        )
    header.append(how)
    header.append(
        f"an absent edge is tested when at least min_count={s['min_count']} transitions vary its "
        f"parent (other parents fixed) and {s['min_coverage']:.0%} of the configurations the "
        "data shows were tried under the action; otherwise untestable"
    )
    n_unt = len(learned.untestable)
    header.append(
        f"assume {s['assume']}: untestable edges are "
        + ("kept" if s["assume"] == "conservative" else "dropped")
        + f" ({n_unt} in this file, marked 'untestable' below)"
    )
    for node, why in learned.copied.items():
        header.append(f"{node}: {why}")
    if s["failure"] == "learn":
        header.append(
            "failure: learned from the reward rule: an end whose reward is below the best end "
            "reward in the data counts as a failure; review it"
        )
    header += [f"note: {n}" for n in learned.notes]
    header += [
        "",
        "Review before use: an untestable edge is one the data cannot confirm or rule out;",
        "collect exploration data (factored-reco collect --epsilon) or edit the parents by hand,",
        "then run factored-reco check on this file.",
    ]
    comments: dict = {("", None): header}

    by_node: dict[tuple, list] = {}
    for e in learned.edges:
        by_node.setdefault((e.action, e.node), []).append(e)
    info = {(n["action"], n["node"]): n for n in learned.nodes}

    def evidence(action: str, node: str) -> list[str]:
        n = info[(action, node)]
        kind = "stochastic" if n["stochastic"] else "deterministic"
        lines = [f"  {action} ({n['transitions']} transitions, {kind}):"]
        for e in by_node[(action, node)]:
            status = e.status
            if status == "untestable":
                status += " (kept)" if e.kept else " (dropped)"
            lines.append(f"    {e.parent:<12} {status:<17} {e.reason}")
        return lines

    def block(table: str, key: str, node: str, actions: list[str]) -> None:
        learned_here = [a for a in actions if (a, node) in info]
        if not learned_here:
            return
        ps = dbn.parents(node, learned_here[0]) if node not in END_NODES else None
        if node in END_NODES:
            ps = dbn.end_parents(node, learned_here[0])
        shown = f"{node}'" if node not in END_NODES else node
        lines = [f"{shown} = [{', '.join(ps)}] under {', '.join(learned_here)}"]
        for a in learned_here:
            lines += evidence(a, node)
        comments[(table, key)] = lines

    acts = model.actions
    for v in model.variable_names:
        over = [a for a in acts if v in dbn.overrides.get(a, {})]
        block("dbn.default", v, v, [a for a in acts if a not in over])
        for a in over:
            block(f"dbn.action.{a}", v, v, [a])
    for node in END_NODES:
        if node in learned.copied:
            if getattr(dbn, node) is not None:
                comments[("dbn", node)] = [learned.copied[node]]
            for a in acts:
                if node in dbn.ends.get(a, {}):
                    comments[(f"dbn.ends.{a}", node)] = [learned.copied[node]]
            continue
        own = [a for a in acts if node in dbn.ends.get(a, {})]
        block("dbn", node, node, [a for a in acts if a not in own])
        for a in own:
            block(f"dbn.ends.{a}", node, node, [a])
    return comments
