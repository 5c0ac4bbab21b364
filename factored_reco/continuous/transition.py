"""The abstract transition model ``phi_T(s_bar, a) -> s_bar'`` of continuous RECO.

A network with one hidden layer (paper: 100 units) is fit on the abstract
data ``D_bar``: input the abstract state scaled to ``[-1, 1]`` by its
variables' bounds and a one-hot action, target the scaled change
``s_bar' - s_bar``. Predictions are clipped to the bounds.

Examples
--------
>>> from factored_reco.data.collection import collect_navigation
>>> from factored_reco.experts import NavigationExpert
>>> data = collect_navigation(NavigationExpert(), n_trajectories=20, seed=0)
>>> phi = AbstractTransition(["x", "y", "dx", "dy"], seed=0).fit(data)
>>> err = np.abs(phi.predict(data.states[:, :4], data.actions) - data.next_states[:, :4])
>>> bool(np.median(err) < 0.5)
True
"""

from __future__ import annotations

import numpy as np

from factored_reco.base import BaseEstimator
from factored_reco.continuous._archive import ArchivedPart
from factored_reco.continuous._mlp import (
    fit_network,
    mlp_forward,
    read_training,
    scale_to_unit,
    training_meta,
)
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import DatasetError, NotFittedError

__all__ = ["AbstractTransition"]


class AbstractTransition(ArchivedPart, BaseEstimator):
    """A regressor of the abstract next state (the paper's ``phi_T``).

    Parameters
    ----------
    abstraction : str or list of str
        Declared abstraction name or variable names (resolved by the data's model).
    hidden, epochs, lr, weight_decay, seed
        Network and training (full-batch Adam).

    Attributes
    ----------
    variables_ : tuple of str
    columns_ : ndarray of int
        Positions of the abstraction's variables in the state vector.
    lows_, highs_ : ndarray
        Bounds of the abstract variables.
    weights_ : dict of ndarray
    """

    ARCHIVE_KIND = "abstract_transition"

    def __init__(
        self,
        abstraction,
        hidden: int = 100,
        epochs: int = 1000,
        lr: float = 1e-2,
        weight_decay: float = 0.0,
        seed: int = 0,
    ):
        self.abstraction = abstraction
        self.hidden = hidden
        self.epochs = epochs
        self.lr = lr
        self.weight_decay = weight_decay
        self.seed = seed

    def fit(self, data: Dataset) -> AbstractTransition:
        """Fit on ``D_bar``; returns self."""
        if len(data) == 0:
            raise DatasetError(f"{data.source}: no transitions to fit the transition model on")
        model = data.model
        self.variables_ = model.abstraction(self.abstraction)
        self.columns_ = np.array([model.variable_index(v) for v in self.variables_], dtype=np.int64)
        self.lows_, self.highs_ = model.lows[self.columns_], model.highs[self.columns_]
        self.n_actions_ = model.n_actions
        s = data.states[:, self.columns_]
        nxt = data.next_states[:, self.columns_]
        x = self._inputs(s, data.actions)
        y = scale_to_unit(nxt, self.lows_, self.highs_) - scale_to_unit(s, self.lows_, self.highs_)
        self.target_scale_ = np.maximum(np.abs(y).std(axis=0), 1e-6)
        self.weights_ = fit_network(self, x, y / self.target_scale_, task="regress")
        return self

    def _inputs(self, s: np.ndarray, actions) -> np.ndarray:
        onehot = np.eye(self.n_actions_)[np.asarray(actions, dtype=np.int64)]
        return np.hstack([scale_to_unit(s, self.lows_, self.highs_), onehot])

    def predict(self, abstract_states, actions) -> np.ndarray:
        """``phi_T``: abstract next states ``(n, len(variables_))``, clipped to the bounds."""
        if not hasattr(self, "weights_"):
            raise NotFittedError("this AbstractTransition is not fitted yet; call fit(data) first")
        s = np.asarray(abstract_states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (len(s),))
        delta = mlp_forward(self.weights_, self._inputs(s, acts)) * self.target_scale_
        z = scale_to_unit(s, self.lows_, self.highs_) + delta
        out = self.lows_ + (np.clip(z, -1.0, 1.0) + 1.0) / 2.0 * (self.highs_ - self.lows_)
        return out

    def step(self, states, actions) -> np.ndarray:
        """Full states with only the abstract variables moved by ``phi_T``."""
        s = np.array(states, dtype=np.float64, copy=True)
        s = s[None, :] if s.ndim == 1 else s
        s[:, self.columns_] = self.predict(s[:, self.columns_], actions)
        return s

    # ----------------------------------------------------------- persistence
    def to_archive(self, prefix: str = "") -> tuple[dict, dict]:
        """The fitted model as JSON metadata and arrays (see :mod:`factored_reco.continuous._archive`)."""
        if not hasattr(self, "weights_"):
            raise NotFittedError("this AbstractTransition is not fitted yet; call fit(data) first")
        meta = {
            "kind": "AbstractTransition",
            "variables": list(self.variables_),
            **training_meta(self),
            "n_actions": int(self.n_actions_),
        }
        arrays = {f"{prefix}{k}": v for k, v in self.weights_.items()}
        arrays[f"{prefix}columns"] = self.columns_
        arrays[f"{prefix}lows"] = self.lows_
        arrays[f"{prefix}highs"] = self.highs_
        arrays[f"{prefix}target_scale"] = self.target_scale_
        return meta, arrays

    @classmethod
    def from_archive(
        cls, reader, meta, prefix: str = "", where: str = "transition", n_columns=None
    ):
        """Inverse of :meth:`to_archive`; every array is checked against the metadata."""
        if not isinstance(meta, dict) or meta.get("kind") != "AbstractTransition":
            raise reader.fail(f"metadata {where} is not an AbstractTransition table")
        variables = reader.get("variables", list, meta, where)
        if not variables or not all(isinstance(v, str) for v in variables):
            raise reader.fail(f"metadata {where}.variables must be a non-empty list of names")
        h = reader.positive_int("hidden", meta, where)
        a = reader.positive_int("n_actions", meta, where)
        d = len(variables)
        obj = cls(list(variables), h, *read_training(reader, meta, where))
        obj.variables_ = tuple(variables)
        obj.n_actions_ = a
        high = (n_columns - 1) if n_columns is not None else 2**31
        obj.columns_ = reader.ints(prefix + "columns", 0, high, shape=(d,))
        obj.lows_, obj.highs_ = reader.bounds(prefix, d)
        obj.target_scale_ = reader.floats(prefix + "target_scale", shape=(d,)).astype(np.float64)
        if not np.all(obj.target_scale_ > 0):
            raise reader.fail(f"array {prefix}target_scale must be positive")
        obj.weights_ = reader.mlp_weights(prefix, d + a, h, d)
        return obj
