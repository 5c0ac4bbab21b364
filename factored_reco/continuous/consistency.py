"""Model-consistency of abstractions of a continuous model (Definition 5 in continuous form).

:func:`check_continuous_consistency` gives, per abstraction ``mu`` and per
recovery-relevant action (an action under which the abstract state changes
in the data):

- **structural** consistency from the declared DBN, as for tabular models:
  under every relevant action the parents of every kept variable lie inside
  ``mu`` (:meth:`~factored_reco.model.dbn.DBN.violations`);
- **context changes**: the recovery simulator keeps the dropped variables
  fixed, so a dropped variable that changes under a relevant action (outside
  the episode's last transition) contradicts it;
- **failure** consistency from the declared DBN, as for tabular models:
  under every relevant action the parents of the *failure* end lie inside
  ``mu`` (:meth:`~factored_reco.model.dbn.DBN.end_violations`; a model without a
  failure node counts every end as a possible failure). ``safe`` is
  consistent and failure-consistent (the data-side failure tests of the
  tabular check are not run on continuous states; every recovery simulator
  treats a failure of the data as absorbing);
- **empirical** consistency, a held-out-residual test: does a dropped
  variable predict the abstract next state beyond what the abstraction
  explains? The change ``s_bar' - s_bar`` (scaled by the variables' ranges)
  is predicted by k-nearest-neighbour regression from ``s_bar`` alone and
  from ``s_bar`` plus the dropped variables, with folds of whole episodes
  (so that a trajectory's own neighbouring steps never predict it). The
  per-episode mean of the squared-error differences is tested with a
  one-sided t-test across episodes (episodes are the independent units);
  the effect size is the relative reduction of the held-out error,
  ``1 - MSE(with) / MSE(without)``. A relevant action is a violation when
  its Holm-adjusted p-value is below ``alpha`` *and* the effect size is at
  least ``min_effect``; the dropped variable with the largest effect alone is
  named.
- **no verdict without power**: a test whose data cannot separate the
  hypotheses says so instead of a verdict. Fewer than ``min_episodes``
  episodes or ``min_transitions`` transitions with the action; or a dropped
  variable that the kept ones predict in this data (an expert that moves link 2
  with link 1, a variable that hardly moves): its held-out k-NN prediction
  from the kept variables leaves less than ``1 - max_r2`` of the variance of
  a variable spread over its declared range (:func:`dropped_r2`), so a
  dependence on it could not show. A test is ``no verdict`` when every
  dropped variable is so predicted (a lower or higher held-out error then
  comes from the k-NN metric, not the dynamics), or when one is and the test
  finds no violation; a significant violation through a variable that does
  vary on its own stands. Such tests are counted per abstraction
  (``tests_without_verdict``). An
  abstraction none of whose tests has a verdict is neither empirically
  consistent nor inconsistent (``empirically_consistent`` is ``None``); the
  structural (DBN) verdict still decides ``consistent`` and ``safe``.

The report has the shape of the tabular one (``to_dict``/``to_json``/
``to_markdown``; keys of docs/consistency-report.md, with ``abstract_states`` and the
recoverable counts ``None``: a continuous state space is not enumerated).

Examples
--------
>>> from factored_reco import load_model
>>> from factored_reco.continuous.collect import collect_continuous
>>> from factored_reco.experts import mountain_car_expert
>>> data, _ = collect_continuous("mountain_car", mountain_car_expert, 30, seed=0, start="uniform")
>>> report = check_continuous_consistency("mountain_car", data, warn=False)
>>> report["velocity"].structurally_consistent, report["velocity"].empirically_consistent
(False, False)
>>> report["velocity"].empirical_violations[0]["dropped_variable"]
'position'
>>> report["state"].consistent
True
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from factored_reco._validation import FIELDS, Bound
from factored_reco.consistency._results import (
    ConsistencyWarning,
    TerminalViolation,
    _ChecksByName,
    _SafetyVerdicts,
)
from factored_reco.consistency._statistics import _holm
from factored_reco.consistency._structural import _variable_sets
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model

__all__ = [
    "check_continuous_consistency",
    "ContinuousConsistencyReport",
    "ContinuousAbstractionCheck",
    "residual_test",
]


@dataclass
class ContinuousAbstractionCheck(_SafetyVerdicts):
    """The verdicts and evidence for one abstraction of a continuous model."""

    name: str
    variables: tuple
    relevant_actions: list
    structural_violations: list
    empirical_violations: list = field(default_factory=list)
    empirical_tests: list = field(default_factory=list)
    context_violations: list = field(default_factory=list)
    has_data: bool = True
    #: Episode-end violations (:class:`~factored_reco.consistency._results.TerminalViolation`,
    #: structural: the failure node's parents the abstraction drops).
    terminal_violations: list = field(default_factory=list)
    #: False for a model without a DBN: the structural verdicts are unknown (hence False).
    dbn_declared: bool = True

    @property
    def structurally_consistent(self) -> bool:
        return self.dbn_declared and not self.structural_violations

    @property
    def tests_without_verdict(self) -> int:
        """Empirical tests that could not decide (too little data, or no power)."""
        return sum(t.get("verdict") == "no verdict" for t in self.empirical_tests)

    @property
    def empirically_consistent(self) -> bool | None:
        """False on a violation; None without data or when no test could decide; else True."""
        if not self.has_data:
            return None
        if self.empirical_violations:
            return False
        if self.empirical_tests and self.tests_without_verdict == len(self.empirical_tests):
            return None
        return True

    @property
    def consistent(self) -> bool:
        return (
            self.structurally_consistent
            and self.empirically_consistent is not False
            and not self.context_violations
        )

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "abstract_states": None,
            "relevant_actions": list(self.relevant_actions),
            "structurally_consistent": self.structurally_consistent if self.dbn_declared else None,
            "structural_violations": [
                {"action": a, "variable": v, "parent": p} for a, v, p in self.structural_violations
            ],
            "empirically_consistent": self.empirically_consistent,
            "empirical_violations": list(self.empirical_violations),
            "empirical_tests": list(self.empirical_tests),
            "tests": len(self.empirical_tests),
            "tests_without_verdict": self.tests_without_verdict,
            "context_violations": list(self.context_violations),
            "structural_context_warnings": [],
            "recoverable_states": None,
            "unrecoverable_states": None,
            "consistent": self.consistent,
            "terminal_consistent": self.terminal_consistent if self.dbn_declared else None,
            "terminal_violations": [v.to_dict() for v in self.terminal_violations],
            "safe": self.safe,
            "verdict": self.verdict,
        }


@dataclass
class ContinuousConsistencyReport(_ChecksByName):
    """The result of :func:`check_continuous_consistency`; index it by abstraction name."""

    model: FactoredModel
    data: Dataset | None
    checks: dict
    suggestions: list
    settings: dict

    @property
    def inconsistent(self) -> list[str]:
        return [c.name for c in self.checks.values() if not c.consistent]

    @property
    def safe(self) -> list[str]:
        """Names of the checked abstractions that are safe (consistent, episode ends included)."""
        return [c.name for c in self.checks.values() if c.safe]

    @property
    def unsafe(self) -> list[str]:
        """Names of the checked abstractions that are not safe."""
        return [c.name for c in self.checks.values() if not c.safe]

    def to_dict(self) -> dict:
        d = self.data
        return {
            "model": self.model.name,
            "model_source": self.model.source,
            "kind": "continuous",
            "data_source": None if d is None else d.source,
            "transitions": 0 if d is None else len(d),
            "episodes": 0 if d is None else d.n_episodes,
            "states_in_data": 0 if d is None else int(len(np.unique(d.states, axis=0))),
            "safe_abstractions": self.safe,
            "abstractions": {n: c.to_dict() for n, c in self.checks.items()},
            "suggested_abstractions": [list(s) for s in self.suggestions],
            "dbn_violations": [],
            "settings": dict(self.settings),
        }

    def to_markdown(self) -> str:
        m, d = self.model, self.data
        lines = [f"# Consistency report: {m.name} (continuous)", ""]
        lines.append(
            f"Model `{m.source}`; "
            + (
                f"data `{d.source}`: {len(d)} transitions in {d.n_episodes} episodes."
                if d is not None
                else "no data: the structural check only."
            )
        )
        lines += [
            "",
            "| abstraction | variables | relevant actions | structural | empirical | context | consistent | episode ends | safe |",
            "|---|---|---|---|---|---|---|---|---|",
        ]

        def yes(v):
            return "n/a" if v is None else ("yes" if v else "**no**")

        def empirical(c):
            if not c.has_data:
                return "n/a"
            v = c.empirically_consistent
            text = "no verdict" if v is None else yes(v)
            n = c.tests_without_verdict
            if n and v is not None:
                text += f" ({n} of {len(c.empirical_tests)} tests without verdict)"
            elif n:
                text += f" ({n} test{'s' if n > 1 else ''})"
            return text

        for c in self.checks.values():
            lines.append(
                f"| {c.name} | {', '.join(c.variables)} | {', '.join(c.relevant_actions) or '-'} | "
                f"{yes(c.structurally_consistent)} | {empirical(c)} | "
                f"{yes(not c.context_violations) if c.has_data else 'n/a'} | {yes(c.consistent)} | "
                f"{yes(c.terminal_consistent if c.dbn_declared else None)} | {yes(c.safe)} |"
            )
        for c in self.checks.values():
            if c.safe and not c.empirical_tests:
                continue
            lines += ["", f"## {c.name}", ""]
            if not c.dbn_declared:
                lines.append(
                    f"- no DBN in `{m.source}`: the structural and failure verdicts are "
                    "unknown, so the abstraction is not called safe (declare `[dbn]`, or learn it "
                    "with `factored-reco learn-dbn`)."
                )
            for v in c.terminal_violations:
                lines.append(f"- episode ends: {v.describe()}.")
            for a, v, p in c.structural_violations:
                lines.append(
                    f"- DBN: `{v}'` under `{a}` has parent `{p}`, outside the abstraction."
                )
            for v in c.context_violations:
                lines.append(
                    f"- data: `{v['variable']}` (dropped) changes under `{v['action']}` in "
                    f"{v['transitions']} of {v['action_transitions']} transitions (largest change "
                    f"{v['max_change']:.3g}); the recovery simulator keeps it fixed."
                )
            for t in c.empirical_tests:
                mark = "**violation**" if t["violation"] else t["verdict"]
                if t["p_value"] is None:
                    lines.append(
                        f"- `{t['action']}`: {t['transitions']} transitions in {t['episodes']} episodes; {t['note']}."
                    )
                    continue
                lines.append(
                    f"- `{t['action']}`: held-out error {t['mse_without']:.3g} without the dropped variables, "
                    f"{t['mse_with']:.3g} with them (effect {t['effect_size']:.2f}, p = {t['p_value']:.2g}, "
                    f"Holm-adjusted {t['p_adjusted']:.2g}, {t['episodes']} episodes): {mark}"
                    + (
                        f"; strongest: `{t['dropped_variable']}` (effect {t['variable_effect']:.2f})"
                        if t["violation"]
                        else ""
                    )
                    + (f": {t['note']}" if t["verdict"] == "no verdict" else "")
                )
        s = self.settings
        lines += [
            "",
            f"Settings: alpha {s['alpha']} (Holm within each abstraction), minimum effect size "
            f"{s['min_effect']}, {s['folds']} folds of whole episodes, k = {s['k']} nearest neighbours, "
            f"at least {s['min_episodes']} episodes and {s['min_transitions']} transitions per "
            f"test; no verdict where the kept variables predict a dropped one (R² >= {s['max_r2']}).",
            "",
        ]
        return "\n".join(lines)


def _scaled(model: FactoredModel, x: np.ndarray, cols) -> np.ndarray:
    lo, hi = model.lows[cols], model.highs[cols]
    return (x - lo) / np.where(hi > lo, hi - lo, 1.0)


def _knn_errors(x, y, folds, k, per_column: bool = False):
    """Held-out squared errors of k-NN regression, fold by fold (summed over ``y``'s columns)."""
    from scipy.spatial import cKDTree

    err = np.empty((len(x), y.shape[1]) if per_column else len(x))
    for f in np.unique(folds):
        test = folds == f
        train = ~test
        kk = int(min(k, train.sum()))
        tree = cKDTree(x[train])
        _, idx = tree.query(x[test], k=kk)
        idx = idx.reshape(int(test.sum()), kk)
        pred = y[train][idx].mean(axis=1)
        sq = (y[test] - pred) ** 2
        err[test] = sq if per_column else sq.sum(axis=1)
    return err


def dropped_r2(x_kept, x_dropped, episodes, *, folds: int = 5, k: int = 10) -> np.ndarray:
    """How well the kept variables predict each dropped one in this data: an R² per dropped column.

    ``1 - e / (1 / 12)``, where ``e`` is the held-out squared error of k-NN
    regression of the dropped variable (scaled to its declared range) on the
    kept ones (folds of whole episodes), and ``1 / 12`` the variance of a
    variable spread uniformly over its range. 1: the data determines the
    dropped variable from the kept ones (or it does not move), so no test can
    tell whether the dynamics depend on it; 0 or less: it varies over its
    range independently of them.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = rng.random((400, 1))
    >>> ep = np.repeat(np.arange(40), 10)
    >>> r2 = dropped_r2(a, np.hstack([a ** 2, rng.random((400, 1))]), ep)
    >>> bool(r2[0] > 0.95), bool(r2[1] < 0.2)
    (True, True)
    """
    x_dropped = np.asarray(x_dropped, dtype=np.float64)
    _, gid = np.unique(episodes, return_inverse=True)
    n_groups = int(gid.max()) + 1 if len(gid) else 0
    if n_groups < 2:
        return np.ones(x_dropped.shape[1])
    fold = gid % min(int(folds), n_groups)
    err = _knn_errors(x_kept, x_dropped, fold, k, per_column=True)
    return 1.0 - err.mean(axis=0) * 12.0


def residual_test(x_kept, x_dropped, y, episodes, *, folds: int = 5, k: int = 10):
    """The held-out-residual test of one relevant action: ``(p_value, effect, mse_without, mse_with, n_episodes)``.

    ``x_kept``: the abstract state, ``x_dropped``: the dropped variables (both
    scaled), ``y``: the scaled abstract change. ``p_value`` is None with
    fewer than two episodes.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a, c = rng.random((400, 1)), rng.random((400, 1))
    >>> ep = np.repeat(np.arange(40), 10)
    >>> p, effect, *_ = residual_test(a, c, 0.1 * a + 0.5 * c, ep)      # c matters
    >>> bool(p < 0.01 and effect > 0.5)
    True
    >>> p, effect, *_ = residual_test(a, c, 0.1 * a, ep)                # it does not
    >>> bool(p > 0.01)
    True
    """
    from scipy import stats

    _, gid = np.unique(episodes, return_inverse=True)
    n_groups = int(gid.max()) + 1 if len(gid) else 0
    if n_groups < 2:
        return None, None, None, None, n_groups
    fold = gid % min(int(folds), n_groups)
    e_without = _knn_errors(x_kept, y, fold, k)
    e_with = _knn_errors(np.hstack([x_kept, x_dropped]), y, fold, k)
    diff = e_without - e_with
    per_episode = np.bincount(gid, weights=diff) / np.bincount(gid)
    mse_without, mse_with = float(e_without.mean()), float(e_with.mean())
    effect = 0.0 if mse_without <= 0 else 1.0 - mse_with / mse_without
    if np.allclose(per_episode, per_episode[0]):
        p = 0.0 if per_episode[0] > 0 else 1.0
    else:
        p = float(stats.ttest_1samp(per_episode, 0.0, alternative="greater").pvalue)
    return p, float(effect), mse_without, mse_with, n_groups


def check_continuous_consistency(
    model: FactoredModel | str,
    data: Dataset | str | None = None,
    abstractions=None,
    *,
    alpha: float = 0.01,
    min_effect: float = 0.05,
    folds: int = 5,
    k: int = 10,
    min_episodes: int = 5,
    max_examples: int = 3,
    warn: bool = True,
    min_transitions: int = 50,
    max_r2: float = 0.95,
) -> ContinuousConsistencyReport:
    """Check abstractions of a continuous model: structurally (DBN) and, with data, empirically.

    Parameters
    ----------
    model : FactoredModel or str
    data : Dataset or str, optional
        Without data, only the structural verdict (every action counts as relevant).
    abstractions : sequence, optional
        Names or variable lists; default: every declared abstraction.
    alpha : float
        Family-wise level of the residual tests (Holm within each abstraction).
    min_effect : float
        Smallest relative reduction of the held-out error that counts as a violation.
    folds, k, min_episodes : int
        Folds of whole episodes, neighbours of the k-NN regressions, fewest
        episodes with the action for a verdict.
    min_transitions : int
        Fewest transitions with the action for a verdict.
    max_r2 : float
        A test without violation gives no verdict when the kept variables
        predict a dropped one with :func:`dropped_r2` at least this (the data
        cannot separate them).
    max_examples : int
        Unused for continuous data (kept for the tabular signature).
    warn : bool
        Issue a :class:`~factored_reco.consistency.ConsistencyWarning` per inconsistent abstraction.
    """
    model = load_model(model)
    if model.is_discrete:
        raise ConfigError(
            f"{model.source}: every variable is discrete; use factored_reco.check_consistency"
        )
    if isinstance(data, str):
        data = Dataset.load(data, model)
    if data is not None:
        if not isinstance(data, Dataset):
            raise DatasetError(f"data must be a Dataset or a path; got {type(data).__name__}")
        require_same_model(
            data.model, model, where=data.source, fix="load it with Dataset.load(path, model)"
        )
        if len(data) == 0:
            raise DatasetError(f"{data.source}: the data set has no transitions; nothing to check")
    alpha = FIELDS["alpha"].check("alpha", alpha)
    min_effect = Bound("float", 0, 1, high_open=True).check("min_effect", min_effect)
    max_r2 = Bound("float", 0, 1, low_open=True).check("max_r2", max_r2)
    folds = Bound("int", 2, 1000).check("folds", folds)
    k = Bound("int", 1, 10**4).check("k", k)
    min_episodes = Bound("int", 2, 10**7).check("min_episodes", min_episodes)
    min_transitions = Bound("int", 1, 10**9).check("min_transitions", min_transitions)
    checks = {}
    for vs in _variable_sets(model, abstractions):
        chk = _check_one(
            model, data, vs, alpha, min_effect, folds, k, (min_episodes, min_transitions, max_r2)
        )
        checks[chk.name] = chk
    all_actions = list(model.actions)
    suggestions = sorted(
        {
            tuple(v for v in model.variable_names if v in s)
            for s in (_closed_sets(model, all_actions) if model.has_dbn else [])
        },
        key=lambda t: (-len(t), t),
    )
    report = ContinuousConsistencyReport(
        model=model,
        data=data,
        checks=checks,
        suggestions=suggestions,
        settings={
            "alpha": float(alpha),
            "min_effect": float(min_effect),
            "folds": int(folds),
            "k": int(k),
            "min_episodes": int(min_episodes),
            "min_transitions": int(min_transitions),
            "max_r2": float(max_r2),
            "correction": "holm",
            "statistic": "held-out squared error of k-NN regression of the scaled abstract change, "
            "without and with the dropped variables; one-sided t-test of per-episode mean differences",
        },
    )
    if warn:
        for c in report.checks.values():
            if c.consistent and not c.safe:
                why = [
                    f"the failure node under {v.action} has parents {', '.join(v.parents_outside)}, "
                    "which it drops"
                    + (
                        ""
                        if model.dbn.declares("failure", v.action)
                        else " (no failure parents declared: every end counts as a possible failure)"
                    )
                    for v in c.terminal_violations[:3]
                ] or ["the model declares no DBN"]
                warnings.warn(
                    f"abstraction {c.name!r} ({', '.join(c.variables)}) is not safe: "
                    + "; ".join(why),
                    ConsistencyWarning,
                    stacklevel=2,
                )
            if not c.consistent:
                why = [f"{v}' under {a} has parent {p}" for a, v, p in c.structural_violations[:3]]
                why += [
                    f"{v['dropped_variable']} predicts the abstract change under {v['action']} "
                    f"(effect {v['effect_size']:.2f}, p = {v['p_adjusted']:.2g})"
                    for v in c.empirical_violations[:3]
                ]
                why += [
                    f"{v['variable']} changes under {v['action']}" for v in c.context_violations[:3]
                ]
                warnings.warn(
                    f"abstraction {c.name!r} ({', '.join(c.variables)}) is not model-consistent: "
                    + "; ".join(why),
                    ConsistencyWarning,
                    stacklevel=2,
                )
    return report


def _closed_sets(model: FactoredModel, actions) -> list[frozenset]:
    out = set()
    for v in model.variable_names:
        out.add(frozenset(model.dbn.parent_closure([v], actions)))
    return sorted(out, key=len)


def _check_one(model, data, vs, alpha, min_effect, folds, k, power) -> ContinuousAbstractionCheck:
    """The verdicts of the abstraction ``vs``; ``power``: (min_episodes, min_transitions, max_r2)."""
    min_episodes, min_transitions, max_r2 = power
    cols = np.array([model.variable_index(v) for v in vs])
    dropped = np.array(
        [i for i in range(model.n_variables) if i not in set(cols.tolist())], dtype=int
    )
    name = model.abstraction_name(vs)
    dbn = model.dbn if model.has_dbn else None

    def structure(rel_names):
        if dbn is None:
            return [], [], False
        ends = [TerminalViolation(a, out) for a, out in dbn.end_violations(vs, rel_names)]
        return [tuple(t) for t in dbn.violations(vs, rel_names)], ends, True

    if data is None:
        rel = list(model.actions)
        structural, ends, declared = structure(rel)
        return ContinuousAbstractionCheck(
            name,
            tuple(vs),
            rel,
            structural,
            has_data=False,
            terminal_violations=ends,
            dbn_declared=declared,
        )
    span = model.highs - model.lows
    delta = data.next_states - data.states
    tol = 1e-9 * span
    changes = np.abs(delta[:, cols]) > tol[cols]
    relevant = [a for a in range(model.n_actions) if np.any(changes[data.actions == a])]
    rel_names = [model.actions[a] for a in relevant]
    structural, ends, declared = structure(rel_names)
    term = data.terminated if data.terminated is not None else np.zeros(len(data), dtype=bool)
    last = np.r_[data.episode[1:] != data.episode[:-1], True] | term
    context = []
    for a in relevant:
        sel = (data.actions == a) & ~last
        for j in dropped:
            moved = np.abs(delta[sel, j]) > tol[j]
            if moved.any():
                context.append(
                    {
                        "action": model.actions[a],
                        "variable": model.variable_names[j],
                        "transitions": int(moved.sum()),
                        "action_transitions": int(sel.sum()),
                        "max_change": float(np.abs(delta[sel, j]).max()),
                    }
                )
    tests = []
    if len(dropped):
        xs = _scaled(model, data.states[:, cols], cols)
        xd = _scaled(model, data.states[:, dropped], dropped)
        y = delta[:, cols] / np.where(span[cols] > 0, span[cols], 1.0)
        for a in relevant:
            sel = data.actions == a
            n_ep = int(len(np.unique(data.episode[sel])))
            entry = {"action": model.actions[a], "transitions": int(sel.sum()), "episodes": n_ep}
            few = (
                f"fewer than {min_episodes} episodes"
                if n_ep < min_episodes
                else f"fewer than {min_transitions} transitions"
                if int(sel.sum()) < min_transitions
                else None
            )
            if few is not None:
                entry.update(
                    p_value=None,
                    note=f"{few}: no verdict",
                    violation=False,
                    verdict="no verdict",
                )
                tests.append(entry)
                continue
            r2 = dropped_r2(xs[sel], xd[sel], data.episode[sel], folds=folds, k=k)
            entry["dropped_r2"] = {
                model.variable_names[j]: float(r) for j, r in zip(dropped.tolist(), r2.tolist())
            }
            p, eff, mw, mf, _ = residual_test(
                xs[sel], xd[sel], y[sel], data.episode[sel], folds=folds, k=k
            )
            best, best_eff = None, -np.inf
            for jj, j in enumerate(dropped):
                _, e1, *_ = residual_test(
                    xs[sel], xd[sel][:, [jj]], y[sel], data.episode[sel], folds=folds, k=k
                )
                if e1 is not None and e1 > best_eff:
                    best, best_eff = model.variable_names[j], e1
            entry.update(
                p_value=p,
                effect_size=eff,
                mse_without=mw,
                mse_with=mf,
                dropped_variable=best,
                variable_effect=float(best_eff),
            )
            tests.append(entry)
        done = [t for t in tests if t["p_value"] is not None]
        for t, adj in zip(done, _holm(np.array([t["p_value"] for t in done])).tolist()):
            t["p_adjusted"] = adj
            t["violation"] = bool(adj < alpha and t["effect_size"] >= min_effect)
            predicted = {v: r for v, r in t["dropped_r2"].items() if r >= max_r2}
            if len(predicted) == len(t["dropped_r2"]):
                # nothing in the data varies apart from the kept variables: a change in the
                # error (either way) comes from the k-NN metric, not from the dynamics
                t["violation"] = False
            t["verdict"] = "violation" if t["violation"] else "no contradiction"
            if predicted and not t["violation"]:
                t["verdict"] = "no verdict"
                t["note"] = (
                    "no verdict: the dropped variables are predicted by the kept ones in this data ("
                    + ", ".join(f"{v}: R² = {r:.3f}" for v, r in predicted.items())
                    + "), so a dependence on them could not show"
                )
    empirical = [t for t in tests if t.get("violation")]
    return ContinuousAbstractionCheck(
        name,
        tuple(vs),
        rel_names,
        structural,
        empirical,
        tests,
        context,
        has_data=True,
        terminal_violations=ends,
        dbn_declared=declared,
    )
