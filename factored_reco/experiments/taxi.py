"""The paper's tabular experiment (Figure 4): the tabular experiment on gymnasium's Taxi-v4.

``factored-reco experiment taxi`` is :mod:`factored_reco.experiments.tabular`
on ``models/taxi.toml`` with the paper's settings; nothing in the machinery
knows about taxi. The preset :class:`TaxiConfig` differs from the generic
:class:`~factored_reco.experiments.tabular.TabularConfig` in two defaults:

- ``model = "taxi"``;
- ``nn_abstraction = "xy"``: the paper's Nearest Neighbor measures distances
  in the ``{x, y}`` projection (the generic default is the finest declared
  abstraction, ``xyp``).

Everything else is the generic default, which is the paper's protocol: data
sizes 1-150, 200 trials of 100 test episodes, ``gamma_O = 0.95``, gymnasium's
reset start states, the declared abstractions ``y``, ``xy``, ``xyp``, episodes
capped at Taxi-v4's registered limit (200 steps). So
``factored-reco experiment models/taxi.toml --set nn_abstraction=xy`` writes
the same ``results.csv``.

Examples
--------
>>> cfg = TaxiConfig(trajectories=(5,), trials=2, episodes=10,
...                  agents=("expert", "imitation", "reco_dynamic"))
>>> rows = run(cfg, progress=False)
>>> [(r["agent"], r["trial"]) for r in rows[:3]]
[('expert', 0), ('imitation', 0), ('reco_dynamic', 0)]
>>> rows[0]["frac_episodes_with_request"]
0.0
>>> TaxiConfig().validate().agents[4:]
('reco_y', 'reco_xy', 'reco_xyp', 'reco_dynamic', 'reco_safe')
"""

from __future__ import annotations

from dataclasses import dataclass

from factored_reco.experiments.tabular import (
    BASELINES,
    COLUMNS,
    QUICK,
    TabularConfig,
    agent_seed,
    apply_overrides,
    cell_inputs,
    config_tag,
    run,
    run_cell_tables,
    write_outputs,
)

__all__ = [
    "TaxiConfig",
    "BASELINES",
    "COLUMNS",
    "run",
    "run_cell_tables",
    "cell_inputs",
    "agent_seed",
    "quick_config",
    "write_outputs",
    "apply_overrides",
    "config_tag",
]


@dataclass
class TaxiConfig(TabularConfig):
    """:class:`~factored_reco.experiments.tabular.TabularConfig` with the paper's taxi settings."""

    model: str = "taxi"
    """Model name or file (the rainy variant: ``taxi_rainy``)."""
    nn_abstraction: str = "xy"
    """Abstraction in which Nearest Neighbor measures distances (the paper's {x, y})."""


def quick_config(**overrides) -> TaxiConfig:
    """The reduced grid of ``--quick`` and ``make demo``: 6 sizes x 30 trials."""
    return TaxiConfig(**(QUICK | overrides))
