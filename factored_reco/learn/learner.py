""":func:`learn_dbn`: per action and next-slice node, the smallest parent set the data supports.

The method, the evidence kept for every edge and how failures are learned
are described in :mod:`factored_reco.learn`; the searches themselves are in
:mod:`factored_reco.learn.search`, the result in :mod:`factored_reco.learn.results`.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from pathlib import Path

import numpy as np

from factored_reco._validation import Bound, as_rng, field
from factored_reco.consistency._empirical import _Context, _nodes, known_failures
from factored_reco.consistency._statistics import p_text
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_source
from factored_reco.exceptions import ConfigError, DatasetError, ModelMismatchError
from factored_reco.learn.results import LearnedDBN, LearnedEdge
from factored_reco.learn.search import (
    _deterministic_node,
    _edge_evidence,
    _NodeSearch,
    _score_search,
    _stochastic_nodes,
)
from factored_reco.model.dbn import ALWAYS, DBN, END_NODES
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["learn_dbn", "METHODS", "ASSUMPTIONS"]


#: Structure-learning methods of :func:`learn_dbn`.
METHODS = ("test", "score")


#: What an untestable edge becomes: kept (conservative) or dropped (optimistic).
ASSUMPTIONS = ("conservative", "optimistic")


_SCORES = ("bic", "bdeu")


_FAILURE_MODES = ("auto", "copy", "learn", "none")


#: Chi-square p-values below this times alpha skip the Monte Carlo test (it could only give its floor).
_DECISIVE = 1e-9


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
    min_coverage: float = 0.99,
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
        For a candidate's absence to count as tested, the share, in (0, 1], of
        the data's states (each visit counted) whose configuration of
        (parents, candidate) must have been tried under the action. Default
        0.99: a configuration the data visits often but never under the
        action (an expert that never drives into a wall) keeps the edge
        untestable, while the few rare states a random exploration leaves
        untried do not; the report names them (``LearnedEdge.untried``). 1:
        every configuration seen must be tried.
    n_resamples : int
        Monte Carlo tables per test (redrawn with more when near the threshold).
    seed : int, Generator or None
        Randomness of the Monte Carlo tests.
    failure : {"auto", "copy", "learn", "none"}
        The failure node: copied from the input model, learned from the
        failure steps of the data (:func:`~factored_reco.data.failures.failure_steps`:
        the data's ``failed`` column, the model's ``[failure]`` rule, or the
        default rule), or left undeclared. ``"auto"`` learns it from the
        ``failed`` column or the declared rule when the data holds what the
        rule reads; else copies it when the input declares failure parents;
        else learns it from the default rule when the data has rewards and
        ends; else leaves it undeclared.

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
        failure node, or ``failure="learn"`` on data that does not say which
        steps fail (no ``failed`` column, and not the columns the rule reads).

    Examples
    --------
    >>> from factored_reco.data.collection import collect
    >>> learned = learn_dbn("taxi", collect("taxi", 20, seed=0))
    >>> learned.edge("south", "y", "y").status
    'learned'
    >>> e = learned.edge("east", "x", "y")          # the expert never drives into a wall
    >>> e.status, e.kept
    ('untestable', True)
    >>> print(e.reason)
    20 of 25 configurations of (y, x) seen in the data never tried under east (e.g. y=3, x=0; y=2, x=3; y=0, x=4 and 17 more); they hold 171 of the data's 264 states, 64.8% (min_coverage=0.99 allows 1%)
    """

    model = load_model(model)
    model.require_discrete("learn_dbn")
    for name, value, allowed in (
        ("method", method, METHODS),
        ("assume", assume, ASSUMPTIONS),
        ("score", score, _SCORES),
        ("failure", failure, _FAILURE_MODES),
    ):
        if value not in allowed:
            raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    alpha = field("alpha", alpha)
    min_coverage = field("min_coverage", min_coverage)
    min_count = field("min_count", min_count)
    n_resamples = Bound("int", 99, 10**7).check("n_resamples", n_resamples)

    sources, all_data = _combined_data(model, data, explore)
    failure = _failure_mode(failure, model, all_data)
    ctx = _Context(model, all_data, as_rng(seed), float(alpha), int(min_count), int(n_resamples), 3)
    ctx.decisive = _DECISIVE * float(alpha)
    targets = [n for n in _nodes(model, all_data) if n.kind != "failure" or failure == "learn"]
    results = _search_parents(ctx, targets, method, score)

    edges, nodes, chosen, notes = [], [], {}, []
    for res in results:
        node_edges, parents, node_row = _node_result(
            ctx, res, all_data, method, score, assume, min_coverage, notes
        )
        edges += node_edges
        chosen[(node_row["action"], node_row["node"])] = parents
        nodes.append(node_row)
    for a in model.actions:
        if not np.any(all_data.actions == model.action_index(a)):
            notes.append(f"no transitions under {a}: every edge under it is untestable")

    learned_nodes = {n.name if n.kind == "variable" else n.kind for n in targets}
    copied = _copied_nodes(model, learned_nodes, failure)
    dbn, dropped = _assemble(model, chosen, copied)
    settings_source = failure_source(all_data) if failure == "learn" else None
    notes += dropped
    learned_model = _with_dbn(model, dbn)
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
        "failure_source": settings_source,
    }
    return LearnedDBN(learned_model, model, edges, nodes, copied, sources, settings, notes)


def _search_parents(ctx, targets: list, method: str, score: str) -> list:
    """Search the parents of every (action, node): by tests (deterministic first) or by score."""

    results = []
    for a in range(ctx.model.n_actions):
        rows = np.flatnonzero(ctx.data.actions == a)
        for node in targets:
            results.append(_NodeSearch(a, node, rows, bool(ctx.stochastic[a])))
    if method == "score":
        _score_search(ctx, results, score)
    else:
        for res in results:
            if not res.stochastic:
                _deterministic_node(ctx, res)
        _stochastic_nodes(ctx, [r for r in results if r.stochastic and len(r.rows)])
    return results


def _with_dbn(model: FactoredModel, dbn) -> FactoredModel:
    """``model`` with the learned ``dbn`` (its description says so)."""

    doc = model.to_dict()
    doc["dbn"] = dbn.to_dict()
    doc["model"]["description"] = (
        model.description + "; " if model.description else ""
    ) + "DBN learned from data (factored-reco learn-dbn)"
    return FactoredModel.from_dict(doc, source=f"<learned from {model.source}>")


def _combined_data(model: FactoredModel, data, explore) -> tuple[list, Dataset]:
    """The expert data and the exploration data bound to ``model``: their descriptions, and one data set."""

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

    return sources, all_data


def _failure_mode(failure: str, model: FactoredModel, all_data: Dataset) -> str:
    """What ``failure="auto"`` means for this model and data; an explicit mode checked against them."""

    known = known_failures(all_data)
    stated = all_data.failed is not None or model.failure is not None  # facts, not a guess
    declared_failure = model.dbn is not None and model.dbn.declares("failure")
    if failure == "auto":
        if known and stated:
            failure = "learn"
        else:
            failure = "copy" if declared_failure else "learn" if known else "none"
    elif failure == "copy" and not declared_failure:
        raise ConfigError(
            f"{model.source}: failure='copy' (--failure copy) needs a failure node in the input "
            "model ([dbn] failure or [dbn.ends.ACTION] failure); use learn or none"
        )
    elif failure == "learn" and not known:
        raise ConfigError(
            f"{all_data.source}: failure='learn' (--failure learn) needs data that says which "
            "steps fail: a failed column in every data set, or the rewards and terminated flags "
            "the failure rule reads; use copy or none"
        )

    return failure


def _node_result(ctx, res, all_data: Dataset, method, score, assume, min_coverage, notes: list):
    """One searched node's edges, its chosen parents and its row of ``nodes`` (notes added to ``notes``)."""

    model = ctx.model
    names = model.variable_names
    edges = []
    absent = _edge_evidence(ctx, res, all_data.states, float(min_coverage))
    for ev in absent:
        t = res.absent_tests.get(ev.parent)
        if t is not None:
            ev.test, ev.statistic, ev.p_value = t.method, t.statistic, t.p_value
            ev.adjusted_p_value, ev.p_value_is_bound = t.adjusted, t.p_is_bound
            ev.reason += (
                f"; {t.method} test: G = {t.statistic:.4g}, {t.p_text()} "
                f"({p_text(t.adjusted, t.p_is_bound, 'adjusted')})"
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
    always = False
    if node.kind in ("terminal", "failure") and not keep and len(res.rows):
        out = node.out[res.rows]
        if out.min() == 1 and node.kind == "terminal":  # every step ends: "always"
            always = True
            notes.append(
                f"terminal under {action} is true on every transition; it is written as "
                'terminal = "always" ([] would mean it never happens)'
            )
        elif out.min() == 1:  # always ends: [] would read "never ends"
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
                p_value_is_bound=bool(ev.p_value_is_bound),
                coverage=None if ev.coverage is None else float(ev.coverage),
                untried=tuple(ev.untried),
            )
        )
    parents = ALWAYS if always else tuple(names[q] for q in keep)
    row = {
        "action": action,
        "node": label,
        "kind": node.kind,
        "transitions": int(len(res.rows)),
        "stochastic": bool(res.stochastic),
        "parents": ALWAYS if always else list(parents),
    }
    return edges, parents, row


def _copied_nodes(model: FactoredModel, learned_nodes: set, failure: str) -> dict:
    """The episode-end nodes not learned from the data, each with why (copied or not declared)."""

    copied = {}
    for node in END_NODES:
        if node in learned_nodes:
            continue
        if node == "failure":
            copied[node] = {
                "copy": "copied from the input model: the data has no failure flag, and what "
                "counts as a failure is the model's declaration",
                "none": "not declared: the data does not say which steps fail (no failed column, "
                "and not the rewards and ends the failure rule reads), so every end counts as a "
                "possible failure",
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
    return copied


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
    return data.replace(model=model), None


def _array_hash(d: Dataset) -> str:
    h = hashlib.sha256()
    for name in ("states", "actions", "next_states", "rewards", "terminated", "episode", "failed"):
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
            top[node] = ALWAYS if node == "terminal" and src.terminal_always else getattr(src, node)
            for a in acts:
                if node in src.ends.get(a, {}):
                    own = src.ends[a][node]
                    always = node == "terminal" and a in src.always_own
                    ends.setdefault(a, {})[node] = ALWAYS if always else own
        else:
            top[node] = None
    # where failures are ends (no [failure] reward_below), an action the learned DBN says
    # never ends has no failure parents
    step_failures = model.failure is not None and model.failure.fires_on_steps
    probe = DBN(
        model.variable_names, acts, default, overrides, top["reward"], top["terminal"], None, ends
    )
    for a in acts:
        if (
            ends.get(a, {}).get("failure")
            and not probe.terminal_parents(a)
            and not probe.ends_always(a)
            and not step_failures
        ):
            del ends[a]["failure"]
            notes.append(
                f"[dbn.ends.{a}] failure dropped: the learned DBN says {a} never ends an episode, "
                "and the model's failures are episode ends; if a step under it that does not end "
                "can fail, declare [failure] reward_below = R and learn again"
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
        step_failures=step_failures,
    )
    return dbn, notes
