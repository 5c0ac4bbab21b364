"""The imitation policy ``pi_D``: the expert's action frequencies in the states of the data, a request elsewhere.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1]], actions=[2], next_states=[[0, 1, 0, 1]])
>>> policy = ImitationPolicy().fit(data)
>>> policy.act([0, 0, 0, 1]), policy.act([4, 4, 0, 1]) == REQUEST
(2, True)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from factored_reco._validation import as_rng, as_states
from factored_reco.agents.archive import read_agent, write_agent
from factored_reco.base import REQUEST, BasePolicy
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import DatasetError, ParameterError
from factored_reco.model.factored_model import require_same_model

__all__ = ["ImitationPolicy"]


def _same_model_data(data: Dataset, transitions) -> Dataset:
    """``transitions`` checked to be a Dataset of ``data``'s model."""

    if not isinstance(transitions, Dataset):
        raise DatasetError(
            f"transitions must be a Dataset of model {data.model.name!r}; got {type(transitions).__name__}"
        )
    require_same_model(
        transitions.model,
        data.model,
        where=transitions.source,
        what="the transitions",
        verb="belong to",
        fix="the agent was fitted on data of the second",
    )
    return transitions


def _merge_counts(ids, counts, new_ids, new_actions) -> tuple[np.ndarray, np.ndarray]:
    """``(visited ids, N(s, a))`` of a count table with transitions ``(new_ids, new_actions)`` added."""
    merged = np.union1d(ids, new_ids)
    out = np.zeros((len(merged), counts.shape[1]), dtype=np.int64)
    out[np.searchsorted(merged, ids)] = counts
    np.add.at(out, (np.searchsorted(merged, new_ids), np.asarray(new_actions)), 1)
    return merged, out


def _check_data(data) -> Dataset:
    if not isinstance(data, Dataset):
        raise ParameterError(
            f"data must be a Dataset (Dataset.load(path, model) reads a file); got "
            f"{type(data).__name__}"
        )
    return data


class ImitationPolicy(BasePolicy):
    """The tabular imitation policy ``pi_D`` on ``S_D``.

    In a state of the data it samples action ``a`` with probability
    ``N(s, a) / N(s)`` (or, with ``greedy=True``, takes the most frequent
    action, ties to the lowest index); elsewhere it returns :data:`REQUEST`.

    Parameters
    ----------
    greedy : bool
        Most frequent action instead of count-weighted sampling.
    seed : int, Generator or None
        Randomness of the sampling.

    Examples
    --------
    >>> from factored_reco import load_model, Dataset
    >>> data = Dataset("taxi", states=[[0, 0, 0, 1]] * 3, actions=[2, 2, 0],
    ...                next_states=[[0, 1, 0, 1]] * 2 + [[1, 0, 0, 1]])
    >>> pi = ImitationPolicy(greedy=True).fit(data)
    >>> pi.act([0, 0, 0, 1]), pi.act([3, 3, 0, 1])
    (2, -1)
    >>> samples = ImitationPolicy(seed=0).fit(data).act_batch([[0, 0, 0, 1]] * 3000)
    >>> round(float(np.mean(samples == 2)), 1)
    0.7
    """

    def __init__(self, greedy: bool = False, seed: int | np.random.Generator | None = None):
        self.greedy = greedy
        self.seed = seed

    def fit(self, data: Dataset) -> ImitationPolicy:
        """Count ``N(s, a)`` on the expert's steps of ``data`` (explored ones left out); returns self."""
        _check_data(data)
        data = data.expert_steps()
        self.data_ = data
        self.space_ = data.space
        counts = data.action_counts
        self.cumulative_ = np.cumsum(counts, axis=1)
        self.greedy_actions_ = (
            np.argmax(counts, axis=1) if len(counts) else np.zeros(0, dtype=np.int64)
        )
        self.rng_ = as_rng(self.seed)
        return self

    def update(self, transitions: Dataset) -> ImitationPolicy:
        """Add transitions (a supervisor's answers) to the data; returns self.

        Equals :meth:`fit` on the union of the data and ``transitions``
        (:meth:`Dataset.concatenate`), except that the sampling randomness
        goes on where it was. Only the counts of the states in
        ``transitions`` change; they are merged into the table, not counted
        again.

        Examples
        --------
        >>> from factored_reco import Dataset
        >>> pi = ImitationPolicy(greedy=True).fit(
        ...     Dataset("taxi", states=[[0, 0, 0, 1]], actions=[2], next_states=[[0, 1, 0, 1]]))
        >>> pi.act([3, 3, 0, 1])
        -1
        >>> answer = Dataset("taxi", states=[[3, 3, 0, 1]], actions=[1], next_states=[[2, 3, 0, 1]])
        >>> pi.update(answer).act([3, 3, 0, 1])
        1
        """
        self._check_fitted("data_")
        transitions = _same_model_data(self.data_, transitions)
        if len(transitions) == 0:
            return self
        old = self.data_
        data = Dataset.concatenate([old, transitions])
        ids, counts = _merge_counts(
            old.visited_ids, old.action_counts, transitions.state_ids, transitions.actions
        )
        # the merged tables are what the union data set would count
        data.__dict__["visited_ids"] = ids
        data.__dict__["action_counts"] = counts
        self.data_ = data
        self.cumulative_ = np.cumsum(counts, axis=1)
        self.greedy_actions_ = np.argmax(counts, axis=1)
        return self

    def save(self, path) -> Path:
        """Write the fitted policy (data, counts, random state) to one archive; returns the path.

        The one file format of :mod:`factored_reco.data.archive` (``.npz``, no
        pickle); :meth:`load` gives a policy that acts as this one would from
        now on (same random stream).
        """
        self._check_fitted("data_")
        return write_agent(self, path, "imitation_policy")

    @classmethod
    def load(cls, path, model) -> ImitationPolicy:
        """Read a policy :meth:`save` wrote, for ``model`` (its content hash must match)."""
        classes = {"ImitationPolicy": cls}
        return read_agent(path, model, classes, ("imitation_policy",), f"{cls.__name__}.load")

    def explain(self, state) -> str:
        """Why the policy acts as it does in ``state``, in words."""
        if bool(self.covers(state).ravel()[0]):
            return "imitation (the state is in the data)"
        return "request: the state is not in the data (imitation has no recovery)"

    def _state_model(self):
        return self.data_.model if hasattr(self, "data_") else None

    def covers(self, states) -> np.ndarray:
        """Whether states are in ``S_D``."""
        self._check_fitted("data_")
        return self.data_.contains(states)

    @property
    def stochastic(self) -> bool:
        """Whether ``act`` samples (count-weighted imitation) rather than picks (greedy)."""
        return not self.greedy

    def probabilities_ids(self, ids) -> np.ndarray:
        """The ``(n, n_actions + 1)`` distribution of flat ground ids; the last column is REQUEST.

        In ``S_D``: ``N(s, a) / N(s)`` (greedy: all on the most frequent
        action); elsewhere all on REQUEST.
        """
        self._check_fitted("data_")
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n_act = self.data_.model.n_actions
        out = np.zeros((len(ids), n_act + 1))
        out[:, n_act] = 1.0
        sd = self.data_.visited_ids
        if len(sd) == 0:
            return out
        pos = np.searchsorted(sd, ids).clip(max=len(sd) - 1)
        hit = np.flatnonzero(sd[pos] == ids)
        rows = pos[hit]
        out[hit, n_act] = 0.0
        if self.greedy:
            out[hit, self.greedy_actions_[rows]] = 1.0
        else:
            cum = self.cumulative_[rows]
            out[hit, :n_act] = np.diff(cum, axis=1, prepend=0) / cum[:, -1:]
        return out

    def action_probabilities(self, states) -> np.ndarray:
        """The ``(n, n_actions + 1)`` distribution ``act`` samples; the last column is REQUEST.

        Examples
        --------
        >>> from factored_reco import Dataset
        >>> data = Dataset("taxi", states=[[0, 0, 0, 1]] * 2, actions=[2, 0],
        ...                next_states=[[0, 1, 0, 1], [1, 0, 0, 1]])
        >>> ImitationPolicy().fit(data).action_probabilities([[0, 0, 0, 1], [3, 3, 0, 1]])
        array([[0.5, 0. , 0.5, 0. , 0. , 0. , 0. ],
               [0. , 0. , 0. , 0. , 0. , 0. , 1. ]])
        """
        self._check_fitted("data_")
        return self.probabilities_ids(
            self.space_.encode(as_states(self.data_.model, states), check_input=False)
        )

    def act_ids(self, ids) -> np.ndarray:
        """Actions for flat ground ids (REQUEST outside ``S_D``)."""
        self._check_fitted("data_")
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full(ids.shape, REQUEST, dtype=np.int64)
        sd = self.data_.visited_ids
        if len(sd) == 0:
            return out
        pos = np.searchsorted(sd, ids).clip(max=len(sd) - 1)
        hit = sd[pos] == ids
        rows = pos[hit]
        if self.greedy:
            out[hit] = self.greedy_actions_[rows]
        else:
            cum = self.cumulative_[rows]
            u = self.rng_.random(len(rows)) * cum[:, -1]
            out[hit] = np.argmax(cum > u[:, None], axis=1)
        return out

    def act_batch(self, states) -> np.ndarray:
        self._check_fitted("data_")
        return self.act_ids(
            self.space_.encode(as_states(self.data_.model, states), check_input=False)
        )

    def _act_checked(self, states) -> np.ndarray:
        return self.act_ids(self.space_.encode(states, check_input=False))
