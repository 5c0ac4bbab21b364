"""The continuous imitation policy ``pi_D``: a classifier of the expert's actions.

As in the paper, a network with one hidden layer of 100 units maps a state
(scaled to ``[-1, 1]`` by the model's bounds) to the expert's action. Unlike
the tabular :class:`~factored_reco.policies.ImitationPolicy`, it answers in
every state; whether the answer can be trusted is the distance measures' job
(:mod:`factored_reco.continuous.distances`).

Examples
--------
>>> from factored_reco.envs.navigation import NavigationExpert, collect_navigation
>>> data = collect_navigation(NavigationExpert(), n_trajectories=20, seed=0)
>>> pi = ContinuousImitation(epochs=300, seed=0).fit(data)
>>> bool(np.mean(pi.act_batch(data.states) == data.actions) > 0.8)
True
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from factored_reco.continuous._mlp import fit_mlp, mlp_forward, scale_to_unit
from factored_reco.dataset import Dataset
from factored_reco.exceptions import DatasetError, PersistenceError
from factored_reco.policies import BasePolicy

__all__ = ["ContinuousImitation"]


class ContinuousImitation(BasePolicy):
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
        self.weights_ = fit_mlp(
            x,
            data.actions,
            task="classify",
            hidden=self.hidden,
            epochs=self.epochs,
            lr=self.lr,
            weight_decay=self.weight_decay,
            seed=self.seed,
            n_outputs=self.n_actions_,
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
    def save(self, path: str | os.PathLike) -> Path:
        """Write the fitted network to ``path`` (``.npz``, no pickle)."""
        from factored_reco._io import atomic_write

        self._check_fitted("weights_")
        meta = {
            "kind": "ContinuousImitation",
            "version": 1,
            "hidden": self.hidden,
            "epochs": self.epochs,
            "lr": self.lr,
            "weight_decay": self.weight_decay,
            "seed": self.seed,
            "n_actions": self.n_actions_,
        }
        arrays = {
            **self.weights_,
            "lows": self.lows_,
            "highs": self.highs_,
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ContinuousImitation:
        """Read a network written by :meth:`save`."""
        meta, arrays = _load_npz(path, "ContinuousImitation")
        obj = cls(meta["hidden"], meta["epochs"], meta["lr"], meta["weight_decay"], meta["seed"])
        obj.weights_ = {k: arrays[k] for k in ("w1", "b1", "w2", "b2")}
        obj.lows_, obj.highs_ = arrays["lows"], arrays["highs"]
        obj.n_actions_ = int(meta["n_actions"])
        return obj


def _load_npz(path, kind: str) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise PersistenceError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (OSError, ValueError, KeyError) as exc:
        raise PersistenceError(f"{path}: not a saved {kind} ({exc})") from None
    if meta.get("kind") != kind:
        raise PersistenceError(f"{path}: holds a {meta.get('kind')!r}, not a {kind}")
    if meta.get("version") != 1:
        raise PersistenceError(
            f"{path}: format version {meta.get('version')} is not supported (supported: 1)"
        )
    return meta, arrays
