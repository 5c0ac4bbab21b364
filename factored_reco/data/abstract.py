"""The abstract data set ``D_bar = {(mu(s), a, mu(s'))}`` of one abstraction, as flat ids.

:meth:`Dataset.abstract <factored_reco.data.dataset.Dataset.abstract>` builds it;
the recovery MDP and the consistency tests read its transition counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factored_reco._unique import unique
from factored_reco.model.space import AbstractionIndex

__all__ = ["AbstractData"]


@dataclass(frozen=True)
class AbstractData:
    """The abstract data set of one abstraction, as flat ids.

    Attributes
    ----------
    variables : tuple of str
        The abstraction's variables (model order).
    index : AbstractionIndex
        Splits ground states into (abstract id, context id).
    states, actions, next_states : ndarray of int64, shape (T,)
        ``mu(s)``, ``a`` and ``mu(s')`` of every transition.
    contexts : ndarray of int64, shape (T,)
        Context id (the non-abstracted variables) of every ``s``.
    failed : ndarray of bool, shape (T,), or None
        Which transitions are failures
        (:func:`~factored_reco.data.failures.failure_steps`); None: none is.
    """

    variables: tuple[str, ...]
    index: AbstractionIndex
    n_actions: int
    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    contexts: np.ndarray
    failed: np.ndarray | None = None

    @property
    def n_abstract(self) -> int:
        return self.index.n_abstract

    def transition_counts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distinct ``(s_bar, a, s_bar')`` triples and their counts.

        Returns ``(s_bar, a, s_bar_next, count)``, sorted by ``(a, s_bar, s_bar')``.
        """
        n = self.n_abstract
        if self.n_actions * n * n < 2**62:  # one int64 key per transition
            key = (self.actions * n + self.states) * n + self.next_states
            uniq, counts = unique(key, return_counts=True)
            nxt = uniq % n
            sa = uniq // n
            return sa % n, sa // n, nxt, counts
        # the key would overflow int64: sort the triples instead
        order = np.lexsort((self.next_states, self.states, self.actions))
        a, s, s2 = self.actions[order], self.states[order], self.next_states[order]
        new = np.ones(len(order), dtype=bool)
        new[1:] = (a[1:] != a[:-1]) | (s[1:] != s[:-1]) | (s2[1:] != s2[:-1])
        first = np.flatnonzero(new)
        counts = np.diff(np.append(first, len(order)))
        return s[first], a[first], s2[first], counts

    def recovery_transitions(self, exclude=()) -> tuple[np.ndarray, ...]:
        """The recovery MDP's maximum-likelihood moves, failures absorbing (Definition 1).

        ``P(s_bar' | s_bar, a) = N(s_bar, a, s_bar', not failed) / N(s_bar, a)``:
        a transition that is a failure in the data counts in ``N(s_bar, a)`` but
        leads nowhere, so its probability is the move to the value-0 sink (a
        row's missing mass). Returns ``(s_bar, a, s_bar_next, prob, deterministic)``
        sorted by ``(a, s_bar, s_bar')``, with ``deterministic`` True when every
        seen ``(s_bar, a)`` has one outcome (one ``s_bar'`` always, or always a
        failure). The actions in ``exclude`` (those that always end the
        episode: a move to the sink) are left out.

        >>> import numpy as np
        >>> from factored_reco.model.space import AbstractionIndex, FactoredSpace
        >>> index = AbstractionIndex(FactoredSpace([3]), [0])
        >>> ab = AbstractData(("cell",), index, 1, np.array([0, 0, 1]), np.array([0, 0, 0]),
        ...                   np.array([1, 2, 2]), np.zeros(3, dtype=np.int64),
        ...                   failed=np.array([False, True, True]))
        >>> s, a, s2, p, det = ab.recovery_transitions()
        >>> s.tolist(), s2.tolist(), p.tolist(), det     # (1, a) always fails: no move at all
        ([0], [1], [0.5], False)
        """
        n = self.n_abstract
        A = self.n_actions
        if len(exclude):
            keep = ~np.isin(self.actions, list(exclude))
            if not keep.all():
                part = AbstractData(
                    self.variables,
                    self.index,
                    A,
                    self.states[keep],
                    self.actions[keep],
                    self.next_states[keep],
                    self.contexts[keep],
                    None if self.failed is None else self.failed[keep],
                )
                return part.recovery_transitions()
        sa_all = np.bincount(self.actions * n + self.states, minlength=n * A)
        if self.failed is None or not self.failed.any():
            s, a, s2, cnt = self.transition_counts()
            prob = cnt / sa_all[a * n + s]
            det = bool(np.all(np.bincount(a * n + s, minlength=n * A) <= 1))
            return s, a, s2, prob, det
        ok = ~np.asarray(self.failed, dtype=bool)
        part = AbstractData(
            self.variables,
            self.index,
            A,
            self.states[ok],
            self.actions[ok],
            self.next_states[ok],
            self.contexts[ok],
        )
        s, a, s2, cnt = part.transition_counts()
        sa = a * n + s
        prob = cnt / sa_all[sa]
        # one outcome per seen (s_bar, a): a single s_bar' with no failure, or failures only
        fails = np.bincount(self.actions[~ok] * n + self.states[~ok], minlength=n * A)
        det = bool(np.all(np.bincount(sa, minlength=n * A) <= 1) and not np.any(fails[sa] > 0))
        return s, a, s2, prob, det

    def action_counts(self) -> np.ndarray:
        """``N(s_bar, a)`` pooled over ground states: an ``(n_abstract, n_actions)`` array."""
        counts = np.zeros((self.n_abstract, self.n_actions), dtype=np.int64)
        np.add.at(counts, (self.states, self.actions), 1)
        return counts
