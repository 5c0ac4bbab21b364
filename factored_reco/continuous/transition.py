"""The abstract transition model ``phi_T(s_bar, a) -> s_bar'`` of continuous RECO.

A network with one hidden layer (paper: 100 units) is fit on the abstract
data ``D_bar``: input the abstract state scaled to ``[-1, 1]`` by its
variables' bounds and a one-hot action, target the scaled change
``s_bar' - s_bar``. Predictions are clipped to the bounds.

Examples
--------
>>> from factored_reco.envs.navigation import NavigationExpert, collect_navigation
>>> data = collect_navigation(NavigationExpert(), n_trajectories=20, seed=0)
>>> phi = AbstractTransition(["x", "y", "dx", "dy"], seed=0).fit(data)
>>> err = np.abs(phi.predict(data.states[:, :4], data.actions) - data.next_states[:, :4])
>>> bool(np.median(err) < 0.5)
True
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from factored_reco.continuous._mlp import fit_mlp, mlp_forward, scale_to_unit
from factored_reco.dataset import Dataset
from factored_reco.exceptions import DatasetError, NotFittedError

__all__ = ["AbstractTransition"]


class AbstractTransition:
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
        self.weights_ = fit_mlp(
            x,
            y / self.target_scale_,
            task="regress",
            hidden=self.hidden,
            epochs=self.epochs,
            lr=self.lr,
            weight_decay=self.weight_decay,
            seed=self.seed,
        )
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
    def to_arrays(self) -> dict:
        """The fitted model as numpy arrays plus JSON metadata (for ``.npz``)."""
        if not hasattr(self, "weights_"):
            raise NotFittedError("this AbstractTransition is not fitted yet; call fit(data) first")
        meta = {
            "kind": "AbstractTransition",
            "version": 1,
            "variables": list(self.variables_),
            "hidden": self.hidden,
            "epochs": self.epochs,
            "lr": self.lr,
            "weight_decay": self.weight_decay,
            "seed": self.seed,
            "n_actions": self.n_actions_,
        }
        return {
            **{f"phi_{k}": v for k, v in self.weights_.items()},
            "phi_columns": self.columns_,
            "phi_lows": self.lows_,
            "phi_highs": self.highs_,
            "phi_target_scale": self.target_scale_,
            "phi_meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        }

    @classmethod
    def from_arrays(cls, arrays: dict) -> AbstractTransition:
        """Inverse of :meth:`to_arrays`."""
        meta = json.loads(arrays["phi_meta"].tobytes().decode())
        obj = cls(
            meta["variables"],
            meta["hidden"],
            meta["epochs"],
            meta["lr"],
            meta["weight_decay"],
            meta["seed"],
        )
        obj.variables_ = tuple(meta["variables"])
        obj.n_actions_ = int(meta["n_actions"])
        obj.columns_ = arrays["phi_columns"].astype(np.int64)
        obj.lows_, obj.highs_ = arrays["phi_lows"], arrays["phi_highs"]
        obj.target_scale_ = arrays["phi_target_scale"]
        obj.weights_ = {k: arrays[f"phi_{k}"] for k in ("w1", "b1", "w2", "b2")}
        return obj

    def save(self, path: str | os.PathLike) -> Path:
        """Write to ``.npz`` (no pickle)."""
        from factored_reco._io import atomic_write

        arrays = self.to_arrays()

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> AbstractTransition:
        """Read a model written by :meth:`save`."""
        from factored_reco.exceptions import PersistenceError

        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
            return cls.from_arrays(arrays)
        except (OSError, KeyError, ValueError) as exc:
            raise PersistenceError(f"{path}: not a saved AbstractTransition ({exc})") from None
