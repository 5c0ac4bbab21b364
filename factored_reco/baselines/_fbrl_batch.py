"""Factored Batch RL fitted on many data sets at once: :meth:`FactoredBatchRL.fit_many`.

The experiments fit the baseline on every trial's data; one fit pays a few
hundred small array operations for counts and tables that are the same
operations for every data set. :func:`fit_batch` makes them once for all:
the counts of every variable in one table with a leading data-set axis, the
normalization (elementwise, so each data set's numbers are its own), and
one expansion of the ground tables over every ``(data set, action, state)``
row, in the order each fit would expand its own. Each copy then holds the
attributes :meth:`~factored_reco.baselines.factored_batch_rl.FactoredBatchRL.fit`
would give it, bit for bit, and plans on its own. The reward and terminal
nodes are fitted per data set (their values differ between data sets).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from factored_reco.baselines._fbrl_structure import _cpd_views, _normalize, _structure
from factored_reco.exceptions import ConfigError

__all__ = ["fit_batch"]


def _copy(template):
    """An unfitted learner with ``template``'s parameters."""
    return type(template)(**template.get_params())


def fit_batch(template, datasets: list, max_entries: float) -> list:
    """``[copy of template fitted on d for d in datasets]``, the counts and tables made together.

    ``max_entries``: the ground matrices' limit (``MAX_TRANSITION_ENTRIES``);
    a data set past it gets its own fit's error.
    """
    if template.estimator != "counts" or len(datasets) < 2:
        return [_copy(template).fit(d) for d in datasets]
    model = template.model
    st = _structure(model)
    fitted = [_copy(template) for _ in datasets]
    for f, d in zip(fitted, datasets):
        f._check_data(d)
        f.data_ = d
    B = len(datasets)
    which = np.repeat(np.arange(B), [len(d) for d in datasets])
    acts = np.concatenate([d.actions for d in datasets])
    sid = np.concatenate([d.state_ids for d in datasets])
    nxt = np.concatenate([d.next_states for d in datasets])
    prior = template.prior if template.unseen == "prior" else 0.0
    tables, totals = [], []
    for v, var in enumerate(model.variables):
        n_rows = int(st.offsets[v][-1])
        row = st.rows[v][acts, sid] + which * n_rows  # (data set, stacked row) as one index
        counts = np.bincount(row * var.size + nxt[:, v], minlength=B * n_rows * var.size)
        counts = counts.reshape(B, n_rows, var.size)
        total = np.bincount(row, minlength=B * n_rows).reshape(B, n_rows)
        tables.append(_normalize(counts, prior, total))
        totals.append(total)
    for b, (f, d) in enumerate(zip(fitted, datasets)):
        f._tables = [t[b] for t in tables]
        f._var_totals = [t[b] for t in totals]
        f.cpds_ = _cpd_views(model, st, f._tables)
        f._fit_ends(d, st)
    _build_tables(fitted, st, max_entries)
    for f in fitted:
        f._plan()
    return fitted


def _build_tables(fitted: list, st, max_entries: float) -> None:
    """Every copy's ground matrices and rewards (its ``_build_tables``), expanded together."""
    first = fitted[0]
    model, B = first.model, len(fitted)
    S, A = st.space.n, model.n_actions
    pessimistic = first.unseen == "pessimistic"
    mult = st.space.multipliers
    r_cfg = st.parent_sets[st.reward_set].state_configs
    t_cfg = st.parent_sets[st.terminal_set].state_configs
    unseen = np.zeros((B, A, S), dtype=bool)
    width = np.ones((B, A, S))  # entries per (data set, a, s) row before expansion
    tables = [np.stack([f._tables[v] for f in fitted]) for v in range(model.n_variables)]
    for v in range(model.n_variables):
        at = st.rows[v]
        unseen |= (np.stack([f._var_totals[v] for f in fitted]) == 0)[:, at]
        width *= np.count_nonzero(tables[v] > 0, axis=2)[:, at]
    keep = ~unseen if pessimistic else np.ones((B, A, S), dtype=bool)
    for b in range(B):  # each fit's own refusal, in the order the fits would run
        total_entries = float(width[b][keep[b]].sum())
        if total_entries > max_entries:
            fitted[b]._build_tables(st)  # raises its ConfigError
            raise ConfigError("FactoredBatchRL: the ground matrices do not fit")  # pragma: no cover
    rows = np.flatnonzero(keep)  # (b * A + a) * S + s, sorted
    cols = np.zeros(len(rows), dtype=np.int64)
    p = np.ones(len(rows))
    for v in range(model.n_variables):
        n_rows = tables[v].shape[1]
        flat = tables[v].reshape(B * n_rows, -1)
        block = flat[(rows // (A * S)) * n_rows + st.rows[v].ravel()[rows % (A * S)]]
        i, x = np.nonzero(block)
        p = p[i] * block[i, x]
        rows, cols = rows[i], cols[i] + x * mult[v]
    term = np.stack([f.terminal_ for f in fitted])[:, :, t_cfg]
    r = np.stack([f.reward_ for f in fitted])[:, :, r_cfg]
    if pessimistic:
        r_min = np.array([f.r_min_ for f in fitted])[:, None, None]
        term_seen = np.stack([f._terminal_totals for f in fitted])[:, :, t_cfg] > 0
        term = np.where(term_seen, term, 0.0)
        r = np.where(np.stack([f._reward_totals for f in fitted])[:, :, r_cfg] > 0, r, r_min)
        r = np.where(unseen, r_min / (1.0 - first.gamma), r)
    for a, aname in enumerate(model.actions):
        if model.dbn.ends_always(aname):  # declared: this action always ends the episode
            term[:, a] = 1.0
    p = p * (1.0 - term.ravel()[rows])
    live = p > 0
    rows, cols, p = rows[live], cols[live], p[live]
    bounds = np.searchsorted(rows, np.arange(B + 1) * (A * S))
    for b, f in enumerate(fitted):
        lo, hi = bounds[b], bounds[b + 1]
        indptr = np.zeros(A * S + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows[lo:hi] - b * A * S, minlength=A * S), out=indptr[1:])
        f._stacked = sp.csr_matrix((p[lo:hi], cols[lo:hi], indptr), shape=(A * S, S))
        f._transitions = None
        f.rewards_ = np.ascontiguousarray(r[b], dtype=np.float64)
        f.unseen_ = unseen[b]
        f.space_ = st.space
