"""``factored-reco experiment NAME``: which experiment a name means.

0. ``deployment MODEL``: the deployment experiment on a tabular model
   (:mod:`factored_reco.experiments.deployment`); a file named
   ``deployment`` is reached as ``./deployment``.
1. The paper's experiments by name: ``taxi`` and ``taxi-rainy`` (the tabular
   experiment with the paper's settings, :mod:`factored_reco.experiments.taxi`)
   and ``navigation`` (continuous RECO, :mod:`factored_reco.experiments.navigation`).
   These names win over a bundled model of the same name, so the bundled
   continuous model ``navigation`` still means the navigation experiment; a
   file of one of these names is reached as ``./NAME``.
2. Anything else is a model file or a bundled model name (:func:`~factored_reco.model.factored_model.load_model`):
   a tabular model runs the generic tabular experiment
   (:mod:`factored_reco.experiments.tabular`); a model with a continuous
   variable runs the generic continuous experiment
   (:mod:`factored_reco.experiments.continuous`, with ``--set expert=MODULE:FUNCTION``).

Examples
--------
>>> experiment_for("taxi-rainy")
('preset', 'factored_reco.experiments.taxi_rainy')
>>> experiment_for("navigation")
('preset', 'factored_reco.experiments.navigation')
>>> experiment_for("hazard_grid")
('tabular', 'hazard_grid')
>>> experiment_for("mountain_car")
('continuous', 'mountain_car')
"""

from __future__ import annotations

from pathlib import Path

from factored_reco.exceptions import ConfigError
from factored_reco.model.factored_model import bundled_models, load_model

__all__ = ["PRESETS", "experiment_for"]

#: The paper's experiments: name -> the module of its configuration (the CLI runs it).
PRESETS = {
    "taxi": "factored_reco.experiments.taxi",
    "taxi-rainy": "factored_reco.experiments.taxi_rainy",
    "navigation": "factored_reco.experiments.navigation",
}


def experiment_for(name: str, presets: bool = True) -> tuple[str, str]:
    """``("preset", module)`` for the paper's experiments, ``("tabular" | "continuous", name)`` for a model.

    With ``presets=False`` the name is always a model (``taxi`` is the bundled model).

    Raises
    ------
    ConfigError
        ``name`` is neither an experiment, nor a file, nor a bundled model; or
        the model has a continuous variable.
    ModelFileError
        The model file is invalid.
    """
    if presets and name in PRESETS:
        return "preset", PRESETS[name]

    if not Path(name).is_file() and name not in bundled_models():
        raise ConfigError(
            f"{name!r} is not one of the paper's experiments ({', '.join(PRESETS)}), a model "
            f"file, or a bundled model (bundled: {', '.join(bundled_models())})"
        )
    model = load_model(name)
    if not model.is_discrete:
        return "continuous", name
    return "tabular", name
