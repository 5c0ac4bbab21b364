"""Generated model files: a scalable domain written as a model file, and read back.

:func:`write_grid_taxi` draws a random :class:`~factored_reco.envs.grid_taxi.GridTaxi`,
writes its model file (the DBN, the abstractions ``xy`` and ``xyp``, and the
``[model] env`` ``factored_reco/GridTaxi-v0`` with the layout as
``env_kwargs``) and, optionally, an expert data set beside it;
:func:`grid_taxi_from_model` rebuilds the domain a generated model file
describes, refusing a file edited by hand. ``factored-reco grid-taxi`` runs
:func:`write_grid_taxi`.
"""

from __future__ import annotations

import os
from pathlib import Path

from factored_reco._io import check_output_file
from factored_reco.data.collection import collect_grid_taxi
from factored_reco.envs.grid_taxi import GRID_TAXI_ID, GridTaxi, grid_taxi_from_kwargs
from factored_reco.exceptions import ModelFileError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["write_grid_taxi", "grid_taxi_from_model"]


def write_grid_taxi(
    path: str | os.PathLike,
    width: int,
    height: int,
    n_locations: int = 4,
    n_destinations: int | None = None,
    *,
    wall_density: float = 0.3,
    slip: float = 0.0,
    seed: int = 0,
    name: str | None = None,
    trajectories: int = 0,
    data_path: str | os.PathLike | None = None,
    data_seed: int = 0,
) -> GridTaxi:
    """Generate a random grid taxi and write its model file (and expert data).

    Parameters
    ----------
    path : path-like
        The ``.toml`` model file to write (atomically).
    width, height, n_locations, n_destinations, wall_density, slip, seed, name
        As in :meth:`GridTaxi.random`.
    trajectories : int
        When positive, also collect this many expert episodes ...
    data_path : path-like, optional
        ... into this ``.npz`` or ``.csv`` file (default: ``path`` with suffix ``.npz``).
    data_seed : int
        Seed of the expert rollouts.

    Returns
    -------
    GridTaxi

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from factored_reco import load_model, Dataset
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> taxi = write_grid_taxi(d / "gt.toml", 6, 4, n_locations=3, trajectories=5)
    >>> m = load_model(d / "gt.toml")
    >>> m.n_states == taxi.n_states, len(Dataset.load(d / "gt.npz", m)) > 0
    (True, True)
    >>> grid_taxi_from_model(m).n_states == taxi.n_states
    True
    """
    path = check_output_file(path, what="model file")
    if trajectories:  # both outputs checked before either is written
        check_output_file(
            Path(data_path) if data_path is not None else path.with_suffix(".npz"), what="data set"
        )
    taxi = GridTaxi.random(
        width,
        height,
        n_locations,
        n_destinations,
        wall_density=wall_density,
        slip=slip,
        seed=seed,
        name=name,
    )
    taxi.model().save(path)
    if trajectories:
        data = collect_grid_taxi(taxi, trajectories, data_seed)
        data.save(Path(data_path) if data_path is not None else path.with_suffix(".npz"))
    return taxi


def grid_taxi_from_model(model: FactoredModel | str) -> GridTaxi:
    """The :class:`GridTaxi` a generated model file describes (from ``[model] env_kwargs``).

    Raises
    ------
    ModelFileError
        The model is not a grid taxi, or its tables differ from the domain its
        ``env_kwargs`` rebuild (an edited file).
    """
    model = load_model(model)
    if not model.env.endswith(GRID_TAXI_ID):
        raise ModelFileError(
            f"{model.source}: [model] env is {model.env!r}, not a grid taxi ({GRID_TAXI_ID})"
        )
    kwargs = dict(model.env_kwargs)
    if kwargs.get("layout", "random") == "random":
        kwargs["name"] = model.name
    taxi = grid_taxi_from_kwargs(**kwargs)
    if taxi.model().content_hash != model.content_hash:
        raise ModelFileError(
            f"{model.source}: the grid taxi rebuilt from [model] env_kwargs differs from the model file "
            "(edited by hand?); regenerate it with write_grid_taxi"
        )
    return taxi
