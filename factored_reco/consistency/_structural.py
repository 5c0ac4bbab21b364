"""The model-only check: what a model file says about its abstractions before any data.

:func:`check_model` (``factored-reco check MODEL`` without ``--data``) validates
the file (loading it raises on any schema error), lays out the declared DBN
per action, and gives the structural verdicts that need no data: for every
abstraction and every action, the parents of the kept variables that lie
outside it (transitions, Definition 5) and the failure node's parents that lie
outside it (episode end); and the variable sets closed under the DBN's
parents. Without data every action counts as relevant: the data decides
which actions are (Definition 4), so ``check MODEL --data DATA`` can only
drop violations of actions the data never uses to move the abstract state.

Examples
--------
>>> report = check_model("taxi")
>>> report["xy"].structurally_consistent, report["xy"].terminal_consistent
(True, True)
>>> report["xy"].safe_actions[:2]
['south', 'north']
>>> [v.to_dict() for v in check_model("taxi", [["x"]])["x"].structural_violations]
[{'action': 'east', 'variable': 'x', 'parent': 'y'}, {'action': 'west', 'variable': 'x', 'parent': 'y'}]
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

from factored_reco.consistency._results import (
    ConsistencyWarning,
    StructuralViolation,
    TerminalViolation,
    _ChecksByName,
)
from factored_reco.model.dbn import END_NODES
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["check_model", "ModelReport", "ModelAbstractionCheck", "dbn_table"]


@dataclass(eq=False)
class ModelAbstractionCheck:
    """The data-free verdict on one abstraction (every action taken as relevant).

    Attributes
    ----------
    name : str
    variables : tuple of str
    declared : bool
        Named by the caller or the model (rather than suggested).
    abstract_states : int or None
        ``|S_bar|`` (None for an abstraction with a continuous variable).
    structural_violations : list of StructuralViolation
        Under some action, a kept variable has a parent the abstraction drops.
    terminal_violations : list of TerminalViolation
        Under some action, the failure node has a parent the abstraction drops.
    safe_actions : list of str
        Actions under which neither happens: recovery may use them safely.
    """

    name: str
    variables: tuple
    declared: bool
    abstract_states: int | None
    structural_violations: list
    terminal_violations: list
    safe_actions: list = field(default_factory=list)
    #: False for a model without a DBN: nothing structural is known (the verdicts are False).
    dbn_declared: bool = True

    @property
    def structurally_consistent(self) -> bool:
        """No transition violation under any action (False without a DBN)."""
        return self.dbn_declared and not self.structural_violations

    @property
    def terminal_consistent(self) -> bool:
        """No failure parent dropped under any action (False without a DBN)."""
        return self.dbn_declared and not self.terminal_violations

    @property
    def safe(self) -> bool:
        """Structurally consistent for transitions and episode ends under every action."""
        return self.structurally_consistent and self.terminal_consistent

    @property
    def verdict(self) -> str:
        """``"structurally safe"``, or which part needs the data to decide."""
        if self.safe:
            return "structurally safe"
        if not self.dbn_declared:
            return "no DBN"
        parts = []
        if self.structural_violations:
            parts.append("transitions")
        if self.terminal_violations:
            parts.append("episode ends")
        return "violated (" + ", ".join(parts) + ")"

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "declared": self.declared,
            "abstract_states": self.abstract_states,
            "structurally_consistent": self.structurally_consistent if self.dbn_declared else None,
            "structural_violations": [v.to_dict() for v in self.structural_violations],
            "terminal_consistent": self.terminal_consistent if self.dbn_declared else None,
            "terminal_violations": [v.to_dict() for v in self.terminal_violations],
            "safe_actions": list(self.safe_actions),
            "structurally_safe": self.safe,
            "verdict": self.verdict,
        }


def _failure_words(model) -> str:
    """What a failure is for ``model`` (its ``[failure]`` rule, or the default), in words."""
    from factored_reco.data.failures import failure_definition

    return failure_definition(model)


def dbn_table(model: FactoredModel) -> dict:
    """The declared DBN per action, defaults applied: ``{action: {node: [parents]}}``.

    Nodes are the next-slice variables (by name) and the end nodes under the
    key ``"ends"``: ``{"reward": [...], "terminal": [...], "failure": [...]}``,
    so a variable named like an end node stays apart.

    >>> dbn_table(load_model("taxi"))["east"]["variables"]["x"]
    ['y', 'x']
    >>> dbn_table(load_model("taxi"))["dropoff"]["ends"]["failure"]
    []

    None for a model without a DBN.
    """
    dbn = model.dbn
    if dbn is None:
        return None
    return {
        a: {
            "variables": {v: list(dbn.parents(v, a)) for v in model.variable_names},
            "ends": {
                node: "always"
                if node == "terminal" and dbn.ends_always(a)
                else list(dbn.end_parents(node, a))
                for node in END_NODES
            },
        }
        for a in model.actions
    }


@dataclass(eq=False)
class ModelReport(_ChecksByName):
    """The result of :func:`check_model`; index it by abstraction name.

    Attributes
    ----------
    model : FactoredModel
    checks : dict of str to ModelAbstractionCheck
        The requested abstractions (default: every declared one).
    suggestions : list of ModelAbstractionCheck
        Every variable set closed under the DBN's parents for all actions,
        structurally safe ones first, then larger ``|S_bar|``.
    """

    model: FactoredModel
    checks: dict
    suggestions: list

    @property
    def inconsistent(self) -> list[str]:
        """Requested abstractions with a transition violation under some action."""
        return [c.name for c in self.checks.values() if not c.structurally_consistent]

    def to_dict(self) -> dict:
        m = self.model
        variables = []
        for v in m.variables:
            if v.is_discrete:
                variables.append({"name": v.name, "values": list(v.values)})
            else:
                variables.append({"name": v.name, "low": v.low, "high": v.high})
        return {
            "model": m.name,
            "model_source": m.source,
            "valid": True,
            "data_source": None,
            "ground_states": m.n_states if m.is_discrete else None,
            "variables": variables,
            "actions": list(m.actions),
            "failure": None if m.failure is None else m.failure.to_dict(),
            "failure_definition": _failure_words(m),
            "dbn": dbn_table(m),
            "abstractions": {name: c.to_dict() for name, c in self.checks.items()},
            "suggested_abstractions": [list(s.variables) for s in self.suggestions],
            "suggestions": [
                {
                    "variables": list(s.variables),
                    "abstract_states": s.abstract_states,
                    "terminal_consistent": s.terminal_consistent,
                    "terminal_violations": [v.to_dict() for v in s.terminal_violations],
                }
                for s in self.suggestions
            ],
        }

    def to_markdown(self) -> str:
        return _markdown(self)

    def __repr__(self) -> str:
        return (
            f"ModelReport(model={self.model.name!r}, abstractions={list(self.checks)}, "
            f"inconsistent={self.inconsistent})"
        )


def _abstract_states(model: FactoredModel, variables) -> int | None:
    vs = [model.variables[model.variable_index(v)] for v in variables]
    if not all(v.is_discrete for v in vs):
        return None
    return math.prod(v.size for v in vs)


def _check(model: FactoredModel, variables, declared: bool) -> ModelAbstractionCheck:
    dbn = model.dbn
    if dbn is None:
        return ModelAbstractionCheck(
            name=model.abstraction_name(tuple(variables)),
            variables=tuple(variables),
            declared=declared,
            abstract_states=_abstract_states(model, variables),
            structural_violations=[],
            terminal_violations=[],
            dbn_declared=False,
        )
    acts = _moving_actions(model)
    structural = [StructuralViolation(*t) for t in dbn.violations(variables, acts)]
    ends = [TerminalViolation(a, o) for a, o in dbn.end_violations(variables, acts)]
    bad = {v.action for v in structural} | {v.action for v in ends}
    return ModelAbstractionCheck(
        name=model.abstraction_name(tuple(variables)),
        variables=tuple(variables),
        declared=declared,
        abstract_states=_abstract_states(model, variables),
        structural_violations=structural,
        terminal_violations=ends,
        safe_actions=[a for a in acts if a not in bad],
    )


def _moving_actions(model: FactoredModel) -> list[str]:
    """The actions that may be recovery-relevant: all but those that always end the episode."""
    if model.dbn is None:
        return list(model.actions)
    return [a for a in model.actions if not model.dbn.ends_always(a)]


def _variable_sets(model: FactoredModel, abstractions) -> list[tuple[str, ...]]:
    """The distinct abstractions asked for (default: every declared one), in model order each."""
    if abstractions is None:
        specs = list(model.abstractions.values())
    elif isinstance(abstractions, str):
        specs = [abstractions]
    else:
        specs = list(abstractions)
    variable_sets: list[tuple[str, ...]] = []
    for spec in specs:
        vs = model.abstraction(spec)
        if vs not in variable_sets:
            variable_sets.append(vs)
    return variable_sets


#: Closed variable sets examined at most (the suggestions of both reports).
_MAX_CANDIDATES = 256


def _closed_candidates(model: FactoredModel, actions) -> list[tuple[str, ...]]:
    """Every variable set closed under DBN parents for ``actions`` (or its own ``actions(set)``).

    :meth:`DBN.closed_abstractions <factored_reco.model.dbn.DBN.closed_abstractions>`
    with a cap of :data:`_MAX_CANDIDATES` sets and a warning when the cap is
    reached; none without a DBN (the suggestions are the DBN's closed sets).
    """
    if model.dbn is None:
        return []
    found = model.dbn.closed_abstractions(actions, limit=_MAX_CANDIDATES)
    if len(found) >= _MAX_CANDIDATES:
        warnings.warn(
            f"{model.source}: more than {_MAX_CANDIDATES} closed variable sets; the suggestions "
            "list only the first ones found",
            ConsistencyWarning,
            stacklevel=4,
        )
    return found


def check_model(model: FactoredModel | str, abstractions=None) -> ModelReport:
    """The structural, data-free part of the consistency check.

    Parameters
    ----------
    model : FactoredModel or str
        A model (a path or bundled name is loaded, which validates it; tabular
        or continuous).
    abstractions : sequence, optional
        Declared names or variable lists; default: every declared abstraction.

    Returns
    -------
    ModelReport

    Raises
    ------
    ModelFileError
        The file does not exist or breaks the schema.
    AbstractionError
        An unknown abstraction or variable.
    """
    model = load_model(model)
    checks: dict[str, ModelAbstractionCheck] = {}
    for vs in _variable_sets(model, abstractions):
        chk = _check(model, vs, declared=True)
        checks[chk.name] = chk
    order = {v: i for i, v in enumerate(model.variable_names)}
    suggestions = [
        _check(model, vs, declared=False)
        for vs in _closed_candidates(model, _moving_actions(model))
        if len(vs) < model.n_variables  # the full state recovers nothing
    ]
    suggestions.sort(
        key=lambda c: (
            not c.terminal_consistent,
            -(c.abstract_states or 0),
            [order[v] for v in c.variables],
        )
    )
    return ModelReport(model, checks, suggestions)


# ---------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------


def _names(xs) -> str:
    """Names joined, ``-`` for none.

    >>> _names(["y", "x"]), _names([])
    ('y, x', '-')
    """
    return ", ".join(xs) if xs else "-"


def dbn_markdown(model: FactoredModel, add) -> None:
    """The declared DBN, introduced, as one table row per action (defaults applied)."""
    add(
        "Parents (current slice) of each next-slice variable and of the reward, episode-end and "
        "failure-end nodes, per action, with the defaults applied:"
    )
    add("")
    table = dbn_table(model)
    head = [f"`{v}'`" for v in model.variable_names] + ["reward", "terminal", "failure"]
    add("| action | " + " | ".join(head) + " |")
    add("|---|" + "---|" * len(head))
    for a, row in table.items():
        cells = [_names(row["variables"][v]) for v in model.variable_names]
        cells += [
            "always" if row["ends"][n] == "always" else _names(row["ends"][n]) for n in END_NODES
        ]
        add(f"| `{a}` | " + " | ".join(cells) + " |")
    dbn = model.dbn
    notes = []
    if not dbn.declares("terminal"):
        notes.append(
            "no episode end declared: every variable may decide it (`[dbn] terminal`, "
            "`[dbn.ends.ACTION] terminal`)"
        )
    if not dbn.declares("failure"):
        notes.append(
            "no failure node declared: every end counts as a possible failure, with the episode "
            "end's parents (`[dbn] failure`, `[dbn.ends.ACTION] failure`; `failure = []` when no "
            "end under that action is one the user does not want)"
        )
    if notes:
        add("")
        for n in notes:
            add(f"- Conservative default: {n}.")


def _markdown(r: ModelReport) -> str:
    m = r.model
    L: list[str] = []
    add = L.append
    add(f"# Model check: {m.name}")
    add("")
    size = f", {m.n_states} ground states" if m.is_discrete else ""
    add(
        f"Model `{m.source}` is valid: {m.n_variables} variables "
        f"({'; '.join(v.describe() for v in m.variables)}), {m.n_actions} actions{size}."
    )
    always = m.dbn.always_ending() if m.dbn is not None else ()
    add(
        "No data: every action counts as relevant to every abstraction"
        + (
            f" except {', '.join(f'`{a}`' for a in always)}, which always ends the episode"
            if always
            else ""
        )
        + " (with `--data`, only the actions that move the abstract state in the data do, and "
        "the data-driven checks are added)."
    )
    add("")
    add(f"A failure is {_failure_words(m)}.")
    add("")
    add("## Declared DBN")
    add("")
    if m.dbn is None:
        add(
            "None: the model file has no `[dbn]` tables, so nothing structural can be checked and "
            "nothing suggested. Learn the DBN from transitions: `factored-reco learn-dbn "
            f"{m.source} --data DATA -o learned.toml` (see docs/learning-the-dbn.md)."
        )
    else:
        dbn_markdown(m, add)
    add("")
    add("## Abstractions")
    add("")
    if not r.checks:
        add("The model declares no abstraction and none was requested; see the suggestions.")
        add("")
    else:
        add(
            "| abstraction | variables | abstract states | transitions violated under | "
            "failure depends on a dropped variable under | safe under | verdict |"
        )
        add("|---|---|---:|---|---|---|---|")
        for c in r.checks.values():
            t_acts = sorted({v.action for v in c.structural_violations}, key=m.actions.index)
            e_acts = [v.action for v in c.terminal_violations]
            verdict = "**structurally safe**" if c.safe else c.verdict
            if not c.dbn_declared:
                add(
                    f"| `{c.name}` | {', '.join(c.variables)} | {c.abstract_states or '-'} | "
                    "unknown (no DBN) | unknown (no DBN) | - | no DBN |"
                )
                continue
            add(
                f"| `{c.name}` | {', '.join(c.variables)} | {c.abstract_states or '-'} | "
                f"{_names(t_acts)} | {_names(e_acts)} | {_names(c.safe_actions)} | {verdict} |"
            )
        add("")
        for c in r.checks.values():
            if c.safe or not c.dbn_declared:
                continue
            add(f"### `{c.name}` ({', '.join(c.variables)})")
            add("")
            for v in c.structural_violations:
                add(f"- {v.describe()}.")
            for v in c.terminal_violations:
                add(f"- {v.describe()}.")
            add("")
            add(
                "Recovery with it is safe only if the data never uses these actions to move its "
                "abstract state (they are then not relevant); `check --data` decides."
            )
            add("")
    add("## Suggested abstractions")
    add("")
    if r.suggestions:
        add(
            "Variable sets closed under the DBN's parents for every action (structurally consistent "
            "for transitions), failure-safe first, then larger `|S_bar|`:"
        )
        add("")
        add("| rank | variables | abstract states | failures |")
        add("|---:|---|---:|---|")
        for i, s in enumerate(r.suggestions, 1):
            end = (
                "kept under every action"
                if s.terminal_consistent
                else "depends on dropped variables under "
                + ", ".join(v.action for v in s.terminal_violations)
            )
            add(f"| {i} | {', '.join(s.variables)} | {s.abstract_states or '-'} | {end} |")
    elif m.dbn is None:
        add("None: the suggestions are the variable sets closed under the DBN's parents (no DBN).")
    else:
        add("No proper variable set is closed under the DBN's parents for every action.")
    add("")
    return "\n".join(L)
