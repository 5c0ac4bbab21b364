"""What :func:`~factored_reco.learn.learner.learn_dbn` returns: the learned DBN, the evidence for every edge, and the model file it writes.

:class:`LearnedEdge` is one candidate edge under one action with its verdict
and evidence; :class:`LearnedDBN` holds the learned :class:`~factored_reco.model.dbn.DBN`,
every edge, the data it came from, and writes the model file with a comment per
edge (:meth:`LearnedDBN.to_toml`, :meth:`LearnedDBN.save`). :func:`dbn_differences`
compares two DBNs edge by edge.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from factored_reco import __version__
from factored_reco._io import atomic_write_text
from factored_reco.exceptions import ConfigError, UnknownNameError
from factored_reco.model.dbn import DBN, END_NODES
from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.toml_writer import dumps

__all__ = ["LearnedDBN", "LearnedEdge", "dbn_differences"]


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
    p_value_is_bound : bool
        The p-values are upper bounds: no Monte Carlo table was as extreme as the data.
    coverage : float or None
        Absent edges: the share of the data's states (each visit counted) whose
        configuration of (parents, candidate) was tried under the action.
    untried : list of str
        Absent edges: those configurations seen in the data but never tried
        under the action, most visited first (at most 20; ``configurations``
        gives the count).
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
    p_value_is_bound: bool = False
    coverage: float | None = None
    untried: tuple = ()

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
            "p_value_is_bound": self.p_value_is_bound,
            "coverage": self.coverage,
            "untried": list(self.untried),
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
        partial = [e for e in self.edges if e.status == "rejected" and e.untried]
        if partial:
            worst = min(partial, key=lambda e: (e.coverage, e.action, e.node, e.parent))
            lines.append(
                f"  {_plural(len(partial), 'rejected edge')} tested without some states of the "
                f"data, never tried under the action (at most {1 - worst.coverage:.2%} of the "
                f"data's states; e.g. {worst.untried[0]} under {worst.action}): "
                "the edge's comment names them (so does --report: untried)"
            )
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
        f"parent (other parents fixed) and the configurations tried under the action cover "
        f"{s['min_coverage']:.0%} of the data's states (min_coverage); otherwise untestable"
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
        source = s.get("failure_source")
        if source == "column":
            header.append("failure: learned from the data's failed column")
        elif source == "rule":
            header.append(
                f"failure: learned from the model's [failure] rule ({learned.model.failure.describe()})"
            )
        else:
            header.append(
                "failure: learned from the default rule: an end whose reward is below the best end "
                "reward in the data counts as a failure; review it, or declare [failure]"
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
