"""The continuous imitation policy ``pi_D``: a classifier of the expert's actions.

As in the paper, a network with one hidden layer of 100 units maps a state
(scaled to ``[-1, 1]`` by the model's bounds) to the expert's action. Unlike
the tabular :class:`~factored_reco.agents.imitation.ImitationPolicy`, it answers in
every state; whether the answer can be trusted is the distance measures' job
(:mod:`factored_reco.continuous.distances`).

Examples
--------
>>> from factored_reco.data.collection import collect_navigation
>>> from factored_reco.experts import NavigationExpert
>>> data = collect_navigation(NavigationExpert(), n_trajectories=20, seed=0)
>>> pi = ContinuousImitation(epochs=300, seed=0).fit(data)
>>> bool(np.mean(pi.act_batch(data.states) == data.actions) > 0.8)
True
"""

from __future__ import annotations

import numpy as np

from factored_reco.base import BasePolicy
from factored_reco.continuous._archive import ArchivedPart
from factored_reco.continuous._mlp import (
    fit_network,
    mlp_forward,
    read_training,
    scale_to_unit,
    training_meta,
)
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import DatasetError

__all__ = ["ContinuousImitation"]


class ContinuousImitation(ArchivedPart, BasePolicy):
    """A one-hidden-layer classifier of the expert's action (the paper's ``pi_D``).

    Parameters
    ----------
    hidden : int
        Hidden units (paper: 100).
    epochs : int
        Full-batch Adam steps.
    lr : float
        Adam learning rate.
    weight_decay : float
        L2 penalty of Adam.
    seed : int
        Initialization of the network.

    Attributes
    ----------
    weights_ : dict of ndarray
        The fitted network (``w1, b1, w2, b2``).
    lows_, highs_ : ndarray
        The model's bounds, used to scale the inputs.
    n_actions_ : int
    """

    ARCHIVE_KIND = "continuous_imitation"

    def __init__(
        self,
        hidden: int = 100,
        epochs: int = 500,
        lr: float = 1e-2,
        weight_decay: float = 0.0,
        seed: int = 0,
    ):
        self.hidden = hidden
        self.epochs = epochs
        self.lr = lr
        self.weight_decay = weight_decay
        self.seed = seed

    def fit(self, data: Dataset) -> ContinuousImitation:
        """Fit on the data set's ``(s, a)`` pairs; returns self."""
        if len(data) == 0:
            raise DatasetError(f"{data.source}: no transitions to fit the imitation policy on")
        model = data.model
        self.lows_, self.highs_ = model.lows, model.highs
        self.n_actions_ = model.n_actions
        x = scale_to_unit(data.states, self.lows_, self.highs_)
        self.weights_ = fit_network(
            self, x, data.actions, task="classify", n_outputs=self.n_actions_
        )
        return self

    def logits(self, states) -> np.ndarray:
        """Unnormalized action scores ``(n, n_actions)``."""
        self._check_fitted("weights_")
        s = np.asarray(states, dtype=np.float64)
        s = s[None, :] if s.ndim == 1 else s
        return mlp_forward(self.weights_, scale_to_unit(s, self.lows_, self.highs_))

    def act_batch(self, states) -> np.ndarray:
        """The most likely expert action of every state (ties: lowest index)."""
        return np.argmax(self.logits(states), axis=1).astype(np.int64)

    # ----------------------------------------------------------- persistence
    def to_archive(self, prefix: str = "") -> tuple[dict, dict]:
        """The fitted network as JSON metadata and arrays (see :mod:`factored_reco.continuous._archive`)."""
        self._check_fitted("weights_")
        meta = {
            "kind": "ContinuousImitation",
            **training_meta(self),
            "n_actions": int(self.n_actions_),
            "n_variables": len(self.lows_),
        }
        arrays = {f"{prefix}{k}": v for k, v in self.weights_.items()}
        arrays[f"{prefix}lows"] = np.asarray(self.lows_, dtype=np.float64)
        arrays[f"{prefix}highs"] = np.asarray(self.highs_, dtype=np.float64)
        return meta, arrays

    @classmethod
    def from_archive(cls, reader, meta, prefix: str = "", where: str = "imitation"):
        """Inverse of :meth:`to_archive`; every array is checked against the metadata."""
        if not isinstance(meta, dict) or meta.get("kind") != "ContinuousImitation":
            raise reader.fail(f"metadata {where} is not a ContinuousImitation table")
        h = reader.positive_int("hidden", meta, where)
        a = reader.positive_int("n_actions", meta, where)
        k = reader.positive_int("n_variables", meta, where)
        obj = cls(h, *read_training(reader, meta, where))
        obj.weights_ = reader.mlp_weights(prefix, k, h, a)
        obj.lows_, obj.highs_ = reader.bounds(prefix, k)
        obj.n_actions_ = a
        return obj
