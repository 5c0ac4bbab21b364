"""The old home of the consistency figures: :mod:`factored_reco.consistency.plots`, re-exported.

``from factored_reco.plots import write_figures`` keeps working; new code
imports from :mod:`factored_reco.consistency.plots`.
"""

from __future__ import annotations

from factored_reco.consistency.plots import *  # noqa: F403 - the names of its __all__
from factored_reco.consistency.plots import __all__  # noqa: F401 - one list, kept there
