"""The old home of the consistency figures: :mod:`factored_reco.consistency.plots`, re-exported.

``from factored_reco.plots import write_figures`` keeps working; new code
imports from :mod:`factored_reco.consistency.plots`.
"""

from __future__ import annotations

from factored_reco.consistency.plots import (
    FIGURE_NAMES,
    action_displacements,
    coverage_grid,
    default_context,
    parse_context,
    plot_coverage,
    plot_relevant_actions,
    relevant_action_grid,
    require_grid,
    write_figures,
)

__all__ = [
    "require_grid",
    "parse_context",
    "default_context",
    "action_displacements",
    "coverage_grid",
    "relevant_action_grid",
    "plot_coverage",
    "plot_relevant_actions",
    "write_figures",
    "FIGURE_NAMES",
]
