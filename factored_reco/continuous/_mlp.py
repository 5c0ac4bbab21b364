"""One-hidden-layer networks: trained with torch, evaluated with numpy.

The paper's imitation policy and transition model are networks with a
single hidden layer of 100 units. They are trained here with torch (one
thread, full-batch Adam, a seeded initialization) and then kept as numpy
arrays, so that acting needs no torch, is exactly reproducible, and saves to
``.npz`` without pickle.
"""

from __future__ import annotations

import importlib

import numpy as np

from factored_reco._validation import FIELDS, Bound
from factored_reco.exceptions import ConfigError, ParameterError

__all__ = [
    "fit_mlp",
    "fit_network",
    "training_meta",
    "read_training",
    "mlp_forward",
    "scale_to_unit",
    "require",
]


def require(module: str):
    """Import an optional dependency of continuous RECO, or say how to install it."""
    if module.startswith("stable_baselines3"):
        from factored_reco.envs._make import quiet_legacy_gym

        quiet_legacy_gym()
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(
            f"continuous RECO needs {module.split('.')[0]}; install the extra: pip install 'factored_reco[continuous]'"
        ) from None


def scale_to_unit(x: np.ndarray, lows: np.ndarray, highs: np.ndarray) -> np.ndarray:
    """Map values in ``[lows, highs]`` to ``[-1, 1]`` (column by column)."""
    span = np.where(highs > lows, highs - lows, 1.0)
    return 2.0 * (np.asarray(x, dtype=np.float64) - lows) / span - 1.0


def mlp_forward(weights: dict, x: np.ndarray) -> np.ndarray:
    """``relu(x W1 + b1) W2 + b2`` with numpy; ``x`` is ``(n, d_in)``."""
    h = np.maximum(x @ weights["w1"] + weights["b1"], 0.0)
    return h @ weights["w2"] + weights["b2"]


def fit_mlp(
    x: np.ndarray,
    y: np.ndarray,
    *,
    task: str,
    hidden: int = 100,
    epochs: int = 500,
    lr: float = 1e-2,
    weight_decay: float = 0.0,
    seed: int = 0,
    n_outputs: int | None = None,
) -> dict:
    """Fit a one-hidden-layer network with full-batch Adam; returns numpy weights.

    Parameters
    ----------
    x : ndarray (n, d_in)
    y : ndarray
        Class indices ``(n,)`` for ``task="classify"`` (cross-entropy), or
        targets ``(n, d_out)`` for ``task="regress"`` (mean squared error).
    n_outputs : int, optional
        Number of classes (default: ``y.max() + 1``).

    Returns
    -------
    dict with ``w1 (d_in, hidden), b1, w2 (hidden, d_out), b2`` as float64 arrays.
    """
    torch = require("torch")
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(int(seed))
    x_t = torch.as_tensor(np.array(x, dtype=np.float32))
    d_in = x_t.shape[1]
    if task == "classify":
        y_t = torch.as_tensor(np.array(y, dtype=np.int64))
        d_out = int(n_outputs if n_outputs is not None else int(y_t.max()) + 1)
        loss_fn = torch.nn.functional.cross_entropy
    elif task == "regress":
        y_t = torch.as_tensor(np.array(y, dtype=np.float32))
        d_out = y_t.shape[1]
        loss_fn = torch.nn.functional.mse_loss
    else:  # pragma: no cover - internal
        raise ParameterError(f"task must be 'classify' or 'regress'; got {task!r}")
    bound1 = 1.0 / np.sqrt(d_in)
    bound2 = 1.0 / np.sqrt(hidden)
    w1 = ((torch.rand(d_in, hidden, generator=gen) * 2 - 1) * bound1).requires_grad_()
    b1 = ((torch.rand(hidden, generator=gen) * 2 - 1) * bound1).requires_grad_()
    w2 = ((torch.rand(hidden, d_out, generator=gen) * 2 - 1) * bound2).requires_grad_()
    b2 = ((torch.rand(d_out, generator=gen) * 2 - 1) * bound2).requires_grad_()
    params = [w1, b1, w2, b2]
    opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    if len(x_t):
        for _ in range(int(epochs)):
            opt.zero_grad()
            out = torch.relu(x_t @ w1 + b1) @ w2 + b2
            loss = loss_fn(out, y_t)
            loss.backward()
            opt.step()
    return {k: p.detach().double().numpy().copy() for k, p in zip(("w1", "b1", "w2", "b2"), params)}


#: The training parameters of a network estimator (``hidden`` first), as archived.
TRAINING = ("hidden", "epochs", "lr", "weight_decay", "seed")


def fit_network(est, x: np.ndarray, y: np.ndarray, *, task: str, n_outputs: int | None = None):
    """:func:`fit_mlp` with the training parameters of ``est`` (``hidden, epochs, lr, weight_decay, seed``)."""
    return fit_mlp(
        x,
        y,
        task=task,
        hidden=est.hidden,
        epochs=est.epochs,
        lr=est.lr,
        weight_decay=est.weight_decay,
        seed=est.seed,
        n_outputs=n_outputs,
    )


def training_meta(est) -> dict:
    """The training parameters of ``est`` as archive metadata (JSON numbers)."""
    return {
        "hidden": int(est.hidden),
        "epochs": int(est.epochs),
        "lr": float(est.lr),
        "weight_decay": float(est.weight_decay),
        "seed": int(est.seed),
    }


def read_training(reader, meta: dict, where: str) -> tuple[int, float, float, int]:
    """``epochs, lr, weight_decay, seed`` of :func:`training_meta`, checked by ``reader``."""
    values = (
        reader.get("epochs", int, meta, where),
        reader.get("lr", float, meta, where),
        reader.get("weight_decay", float, meta, where),
        reader.get("seed", int, meta, where),
    )
    bounds = (
        FIELDS["imitation_epochs"],
        Bound("float", 0, None, low_open=True),
        Bound("float", 0, None),
        FIELDS["seed"],
    )
    for name, value, bound in zip(("epochs", "lr", "weight_decay", "seed"), values, bounds):
        try:
            bound.check(f"{where}.{name}", value)
        except ParameterError as exc:
            raise reader.fail(f"metadata {exc}") from None
    return values
