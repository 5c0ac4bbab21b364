"""Expert data sets: transitions ``(s, a, s')`` with optional rewards, ends and episodes.

A :class:`Dataset` is validated against its :class:`~factored_reco.model.factored_model.FactoredModel`
on construction (shapes, dtypes, domains, NaN); every error is a
:class:`~factored_reco.exceptions.DatasetError` naming the array, the row and
the column. Files are ``.npz`` (read with ``allow_pickle=False``) or ``.csv``
(header: the variable names, ``action``, ``next_<variable>`` ..., then the
optional ``reward``, ``terminated``, ``failed``, ``episode``, ``supervised``,
``explored``).

The optional ``failed`` flags say which steps were failures (a hole, a loss,
a cliff; ``collect`` writes them by the model's ``[failure]`` rule); where
present they override the rule (:func:`~factored_reco.data.failures.failure_steps`).

The optional ``supervised`` flags say which transitions a supervisor labelled
(the answers of ``factored-reco play``, :mod:`factored_reco.agents.deployment`): the
action is the supervisor's, taken where the agent asked. A data set without
the flags is the same as one with every flag false.

A data set may also mark the steps on which its policy explored (``explored``,
as ``collect --epsilon`` records): those transitions are true dynamics, and
inform the DBN (:func:`~factored_reco.learn.learner.learn_dbn`) and the consistency
tests, but they are not the expert's choices, so :meth:`Dataset.expert_steps`
leaves them out of ``S_D`` and the imitation policy.

Examples
--------
>>> import numpy as np
>>> from factored_reco import load_model
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 1, 2], [1, 0, 1, 2]], actions=[0, 0],
...                next_states=[[1, 0, 1, 2], [2, 0, 1, 2]])
>>> len(data), data.n_visited
(2, 2)
>>> data.contains([[0, 0, 1, 2], [2, 0, 1, 2]])      # s' alone is not in S_D
array([ True, False])
>>> Dataset(model, states=[[0, 0, 9, 2]], actions=[0], next_states=[[1, 0, 1, 2]])
Traceback (most recent call last):
...
factored_reco.exceptions.DatasetError: <arrays>: states[0, 2] (passenger) = 9 is outside the domain 0..4
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write, atomic_write_text, check_input_file, read_input_bytes
from factored_reco._unique import unique
from factored_reco._validation import as_states
from factored_reco.data._arrays import ArrayChecker, selection
from factored_reco.data.abstract import AbstractData
from factored_reco.data.csv_format import csv_header, read_csv, write_csv
from factored_reco.data.npz import read_npz
from factored_reco.exceptions import DatasetError, ParameterError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model
from factored_reco.model.space import FactoredSpace

__all__ = ["Dataset", "DATASET_KEYS", "OPTIONAL_KEYS"]


#: Required arrays of a data set file.
DATASET_KEYS = ("states", "actions", "next_states")


#: Optional arrays of a data set file.
OPTIONAL_KEYS = ("rewards", "terminated", "episode", "supervised", "explored", "failed")


class Dataset:
    """Expert transitions of a factored model.

    Parameters
    ----------
    model : FactoredModel or str
        The model the data belongs to (a path or bundled name is loaded).
    states, next_states : array_like, shape (T, k)
        Value indices (tabular models) or values (continuous models), in the
        model's variable order.
    actions : array_like of int, shape (T,)
        Indices into ``model.actions``.
    rewards : array_like of float, shape (T,), optional
    terminated : array_like of bool, shape (T,), optional
    episode : array_like of int, shape (T,), optional
        Episode id of each transition. Without it, every transition forms an
        episode with the ones before it until a ``terminated`` flag (or the data
        is one episode).
    supervised : array_like of bool, shape (T,), optional
        Whether a supervisor labelled the transition (answered a request with
        its action); absent means no transition was.
    explored : array_like of bool, shape (T,), optional
        True where the policy that collected the data explored (took an action
        other than the expert's choice, e.g. an epsilon-greedy random action);
        see :meth:`expert_steps`.
    failed : array_like of bool, shape (T,), optional
        True where the step was a failure (overrides the model's ``[failure]``
        rule; :func:`~factored_reco.data.failures.failure_steps`).
    source : str
        Named in error messages (the file path when loaded).

    Raises
    ------
    DatasetError
        Wrong shapes or dtypes, NaN/inf, values outside a variable's domain,
        action ids out of range, or arrays of different lengths.
    """

    def __init__(
        self,
        model: FactoredModel | str,
        states,
        actions,
        next_states,
        rewards=None,
        terminated=None,
        episode=None,
        supervised=None,
        explored=None,
        failed=None,
        *,
        source: str = "<arrays>",
    ):
        self.model = load_model(model)
        self.source = source
        check = ArrayChecker(self.model, source)
        self.states = check.states("states", states)
        T = len(self.states)
        self.actions = check.int_vector("actions", actions, T)
        bad = np.flatnonzero((self.actions < 0) | (self.actions >= self.model.n_actions))
        if len(bad):
            r = int(bad[0])
            raise DatasetError(
                f"{source}: actions[{r}] = {self.actions[r]} is not an action index "
                f"(0..{self.model.n_actions - 1}: {', '.join(self.model.actions)})"
            )
        self.next_states = check.states("next_states", next_states, T)
        self.rewards = None if rewards is None else check.float_vector("rewards", rewards, T)
        self.terminated = (
            None if terminated is None else check.bool_vector("terminated", terminated, T)
        )
        if episode is None:
            if self.terminated is not None and T:
                ends = np.concatenate([[0], np.cumsum(self.terminated[:-1])])
                episode = ends
            else:
                episode = np.zeros(T, dtype=np.int64)
        self.episode = check.int_vector("episode", episode, T)
        self.supervised = (
            None if supervised is None else check.bool_vector("supervised", supervised, T)
        )
        self.explored = None if explored is None else check.bool_vector("explored", explored, T)
        self.failed = None if failed is None else check.bool_vector("failed", failed, T)
        for name in ("states", "actions", "next_states") + OPTIONAL_KEYS:
            arr = getattr(self, name)
            if arr is not None:
                arr.flags.writeable = False

    # -------------------------------------------------------------- basics
    def __len__(self) -> int:
        return len(self.states)

    def __repr__(self) -> str:
        return f"Dataset(model={self.model.name!r}, transitions={len(self)}, episodes={self.n_episodes})"

    @property
    def n_supervised(self) -> int:
        """Number of transitions a supervisor labelled (``supervised`` flags set)."""
        return 0 if self.supervised is None else int(np.count_nonzero(self.supervised))

    @property
    def n_episodes(self) -> int:
        """Number of distinct episode ids."""
        return int(len(unique(self.episode)))

    def episode_ids(self) -> np.ndarray:
        """Distinct episode ids in order of first appearance."""
        _, first = np.unique(self.episode, return_index=True)
        return self.episode[np.sort(first)]

    def select(self, mask_or_index) -> Dataset:
        """The transitions picked by a boolean mask or an index array.

        Parameters
        ----------
        mask_or_index : array_like
            A boolean mask of ``len(self)`` entries, or integer indices in
            ``-len(self)..len(self)-1`` (any order, repeats allowed).

        Raises
        ------
        ParameterError
            A mask of another length, an index out of range, or anything else
            (floats, strings, a 2-D array).

        Examples
        --------
        >>> d = Dataset("taxi", [[0, 0, 0, 1], [0, 1, 0, 1]], [2, 1], [[0, 1, 0, 1], [0, 0, 0, 1]])
        >>> len(d.select([True, False])), len(d.select([1, 1, 0]))
        (1, 3)
        >>> d.select([True])
        Traceback (most recent call last):
        ...
        factored_reco.exceptions.ParameterError: mask_or_index: a boolean mask needs one entry per transition (2); got 1
        """
        idx = selection(mask_or_index, len(self))
        return Dataset(
            self.model,
            self.states[idx],
            self.actions[idx],
            self.next_states[idx],
            None if self.rewards is None else self.rewards[idx],
            None if self.terminated is None else self.terminated[idx],
            self.episode[idx],
            None if self.supervised is None else self.supervised[idx],
            None if self.explored is None else self.explored[idx],
            None if self.failed is None else self.failed[idx],
            source=self.source,
        )

    def replace(self, *, model: FactoredModel | str | None = None, **columns) -> Dataset:
        """A copy with some columns (or the model) replaced, checked like a new data set.

        Parameters
        ----------
        model : FactoredModel or str, optional
            Bind the same columns to another (equal) model.
        **columns
            New values of ``states``, ``actions``, ``next_states``, any optional
            column (``None`` drops it) or ``source``.

        Examples
        --------
        >>> d = Dataset("taxi", [[0, 0, 0, 1]], [2], [[0, 1, 0, 1]])
        >>> d.replace(failed=[True]).failed.tolist(), d.failed
        ([True], None)
        """
        names = ("states", "actions", "next_states") + OPTIONAL_KEYS
        unknown = sorted(set(columns) - set(names) - {"source"})
        if unknown:
            raise ParameterError(
                f"Dataset.replace: no column {unknown[0]!r} (columns: {', '.join(names)})"
            )
        source = columns.pop("source", self.source)
        values = {k: columns.get(k, getattr(self, k)) for k in names}
        return Dataset(self.model if model is None else model, **values, source=source)

    @property
    def n_explored(self) -> int:
        """Transitions marked ``explored`` (0 without the column)."""
        return 0 if self.explored is None else int(np.count_nonzero(self.explored))

    def expert_steps(self) -> Dataset:
        """The transitions on which the expert chose the action: all but the ``explored`` ones.

        ``S_D``, the imitation policy and the recovery MDP's abstract data come
        from these (the paper's D: the expert's transitions); the explored ones are
        dynamics only. Without an ``explored`` column the data set itself.

        Examples
        --------
        >>> d = Dataset("taxi", [[0, 0, 0, 1], [0, 1, 0, 1]], [2, 1], [[0, 1, 0, 1], [0, 1, 0, 1]],
        ...             explored=[False, True])
        >>> len(d.expert_steps()), d.expert_steps().n_visited, d.n_explored
        (1, 1, 1)
        """
        if self.explored is None or not self.explored.any():
            return self
        return self.select(~self.explored)

    def first_episodes(self, n: int) -> Dataset:
        """The transitions of the first ``n`` episodes (in order of appearance)."""
        keep = self.episode_ids()[: max(int(n), 0)]
        return self.select(np.isin(self.episode, keep))

    @classmethod
    def concatenate(cls, parts: list[Dataset]) -> Dataset:
        """Join data sets of the same model; episode ids are renumbered to stay distinct."""
        if not parts:
            raise DatasetError("concatenate needs at least one data set")
        model = parts[0].model
        for p in parts[1:]:
            require_same_model(
                p.model, model, where=p.source, fix="concatenate data sets of one model"
            )
        episodes, offset = [], 0
        for p in parts:
            _, inv = unique(p.episode, return_inverse=True)
            episodes.append(inv + offset)
            offset += int(inv.max()) + 1 if len(inv) else 0
        has_r = all(p.rewards is not None for p in parts)
        has_t = all(p.terminated is not None for p in parts)
        # supervised flags: kept when any part has them (absent = none labelled)
        sup = None
        if any(p.supervised is not None for p in parts):
            sup = np.concatenate(
                [
                    np.zeros(len(p), dtype=bool) if p.supervised is None else p.supervised
                    for p in parts
                ]
            )
        has_x = any(p.explored is not None for p in parts)
        # failure flags: kept when any part has them; a part without them gets the flags
        # the one definition gives it (failure_steps: the model's rule, or the default)
        failed = None
        if any(p.failed is not None for p in parts):
            from factored_reco.data.failures import failure_steps

            failed = np.concatenate([failure_steps(p) for p in parts])
        return cls(
            model,
            np.concatenate([p.states for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.next_states for p in parts]),
            np.concatenate([p.rewards for p in parts]) if has_r else None,
            np.concatenate([p.terminated for p in parts]) if has_t else None,
            np.concatenate(episodes),
            sup,
            np.concatenate(
                [np.zeros(len(p), bool) if p.explored is None else p.explored for p in parts]
            )
            if has_x
            else None,
            failed,
        )

    # ------------------------------------------------------- tabular views
    @cached_property
    def space(self) -> FactoredSpace:
        """The ground state space of the (tabular) model."""
        self.model.require_discrete("Dataset.space")
        return FactoredSpace(self.model.sizes)

    @cached_property
    def state_ids(self) -> np.ndarray:
        """Flat ids of ``states``."""
        return self.space.encode(self.states, check_input=False)

    @cached_property
    def next_state_ids(self) -> np.ndarray:
        """Flat ids of ``next_states``."""
        return self.space.encode(self.next_states, check_input=False)

    @cached_property
    def visited_ids(self) -> np.ndarray:
        """``S_D``: sorted distinct ids of the states actions were taken from."""
        return unique(self.state_ids)

    @property
    def n_visited(self) -> int:
        """``|S_D|``."""
        return len(self.visited_ids)

    @cached_property
    def action_counts(self) -> np.ndarray:
        """``N(s, a)``: an ``(|S_D|, n_actions)`` int64 array, rows in ``visited_ids`` order."""
        rows = np.searchsorted(self.visited_ids, self.state_ids)
        counts = np.zeros((self.n_visited, self.model.n_actions), dtype=np.int64)
        np.add.at(counts, (rows, self.actions), 1)
        return counts

    def contains_ids(self, ids) -> np.ndarray:
        """Whether flat ground ids are in ``S_D``."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.n_visited == 0:
            return np.zeros(ids.shape, dtype=bool)
        pos = np.searchsorted(self.visited_ids, ids).clip(max=self.n_visited - 1)
        return self.visited_ids[pos] == ids

    def contains(self, states) -> np.ndarray:
        """Whether states (``(n, k)`` value indices) are in ``S_D``."""

        return self.contains_ids(
            self.space.encode(as_states(self.model, states), check_input=False)
        )

    def abstract(self, abstraction) -> AbstractData:
        """The abstract data set ``D_bar = {(mu(s), a, mu(s'))}`` for an abstraction.

        ``abstraction`` is a declared name or a list of variable names. The
        failure flags of the transitions
        (:func:`~factored_reco.data.failures.failure_steps`) come along.
        """
        from factored_reco.data.failures import failure_steps

        names = self.model.abstraction(abstraction)
        index = self.model.abstraction_index(names)
        failed = failure_steps(self)
        return AbstractData(
            variables=names,
            index=index,
            n_actions=self.model.n_actions,
            states=index.abstract_ids(self.states),
            actions=self.actions,
            next_states=index.abstract_ids(self.next_states),
            contexts=index.context_ids(self.states),
            failed=failed if failed.any() else None,
        )

    # -------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the data set atomically as ``.npz`` or ``.csv`` (by extension)."""

        path = Path(path)
        if path.suffix == ".csv":
            return atomic_write_text(path, self.to_csv())
        if path.suffix != ".npz":
            raise DatasetError(
                f"{path}: unknown data set format {path.suffix!r} (allowed: .npz, .csv)"
            )
        arrays = {
            k: getattr(self, k)
            for k in DATASET_KEYS + OPTIONAL_KEYS
            if getattr(self, k) is not None
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike, model: FactoredModel | str) -> Dataset:
        """Read a ``.npz`` (``allow_pickle=False``) or ``.csv`` data set.

        Before any array is read, the ``.npz`` members' declared shapes are
        checked against the bytes the archive holds, against :data:`MAX_ROWS`
        and against the memory available, so a damaged or hostile file fails
        without allocating what it claims.

        Raises
        ------
        DatasetError
            The file is missing, unreadable or damaged, has unknown or missing
            keys, or its arrays do not match the model.
        """

        model = load_model(model)
        path = check_input_file(path, "data set file", DatasetError)
        if path.suffix not in (".csv", ".npz"):
            raise DatasetError(
                f"{path}: unknown data set format {path.suffix!r} (allowed: .npz, .csv)"
            )
        if path.suffix == ".csv":
            raw = read_input_bytes(path, "data set file", DatasetError)
            try:
                # utf-8-sig: spreadsheets put a byte-order mark before the header
                text = raw.decode("utf-8-sig")
            except UnicodeDecodeError as exc:
                raise DatasetError(
                    f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
                    "save the file as UTF-8"
                ) from None
            return cls.from_csv(text, model, source=str(path))
        arrays = _read_npz(path)
        return cls(model, **arrays, source=str(path))

    def csv_header(self) -> list[str]:
        """The CSV columns :meth:`to_csv` writes: ``action_name`` holds action names."""
        return csv_header(self)

    def to_csv(self) -> str:
        """The data set as CSV text: value indices, action names (column ``action_name``).

        Examples
        --------
        >>> data = Dataset("taxi", states=[[0, 0, 1, 2]], actions=[2], next_states=[[0, 1, 1, 2]])
        >>> print(data.to_csv().strip())
        y,x,passenger,destination,action_name,next_y,next_x,next_passenger,next_destination,episode
        0,0,1,2,east,0,1,1,2,0
        """
        return write_csv(self)

    @classmethod
    def from_csv(cls, text: str, model: FactoredModel | str, source: str = "<csv>") -> Dataset:
        """Parse CSV text.

        The action column is one of ``action_name`` (action names),
        ``action_index`` (indices into ``model.actions``) or ``action`` (each
        entry a name or an index; an entry that is the name of one action and
        the index of another is refused as ambiguous). Numbers are ASCII:
        integers are ``[+-]digits``, floats as Python writes them (``1.5``,
        ``-2e-3``, ``inf``).

        Examples
        --------
        >>> text = "y,x,passenger,destination,action,next_y,next_x,next_passenger,next_destination\\n"
        >>> Dataset.from_csv(text + "0,0,1,2,east,0,1,1,2\\n", "taxi").actions
        array([2])
        >>> Dataset.from_csv(text + "0,0,1,2,٣,0,1,1,2\\n", "taxi")
        Traceback (most recent call last):
        ...
        factored_reco.exceptions.DatasetError: <csv>: line 2, column action: '٣' is not an action index or name (south, north, east, west, pickup, dropoff)
        """
        return read_csv(cls, text, load_model(model), source)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a data set ``.npz``, checked before they are read (see :meth:`Dataset.load`)."""

    allowed = DATASET_KEYS + OPTIONAL_KEYS

    def check_keys(keys: list[str]) -> None:
        for key in keys:
            if key not in allowed:
                raise DatasetError(f"{path}: unknown array {key!r} (allowed: {', '.join(allowed)})")
        missing = [k for k in DATASET_KEYS if k not in keys]
        if missing:
            raise DatasetError(
                f"{path}: missing array {missing[0]!r} (required: {', '.join(DATASET_KEYS)})"
            )

    return read_npz(path, DatasetError, "data set file", check_keys)
