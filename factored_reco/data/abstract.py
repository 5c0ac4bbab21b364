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
    """

    variables: tuple[str, ...]
    index: AbstractionIndex
    n_actions: int
    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    contexts: np.ndarray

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

    def action_counts(self) -> np.ndarray:
        """``N(s_bar, a)`` pooled over ground states: an ``(n_abstract, n_actions)`` array."""
        counts = np.zeros((self.n_abstract, self.n_actions), dtype=np.int64)
        np.add.at(counts, (self.states, self.actions), 1)
        return counts
