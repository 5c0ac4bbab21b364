"""The model: factored variables, actions, the two-slice DBN, candidate abstractions.

What a model file declares, read, validated and indexed:

- :mod:`~factored_reco.model.factored_model`: :class:`FactoredModel` and
  :class:`Variable`, :func:`load_model` (a path or a bundled model's name);
- :mod:`~factored_reco.model.schema`: the model file's schema, checked key by key;
- :mod:`~factored_reco.model.toml_writer`: a model written back as TOML;
- :mod:`~factored_reco.model.dbn`: the DBN (parents per action and node);
- :mod:`~factored_reco.model.failure`: what a failure is (``[failure]``,
  :class:`FailureRule`, and the default rule);
- :mod:`~factored_reco.model.space`: mixed-radix state indexing (:class:`FactoredSpace`,
  :class:`AbstractionIndex`).

Imports only the foundations (:mod:`factored_reco.exceptions`, the private
helpers at the top level).

Examples
--------
>>> from factored_reco.model import load_model
>>> load_model("taxi").variable_names
('y', 'x', 'passenger', 'destination')
"""

from __future__ import annotations

from factored_reco.model.dbn import DBN
from factored_reco.model.factored_model import (
    FactoredModel,
    Variable,
    bundled_models,
    load_model,
    require_same_model,
)
from factored_reco.model.failure import FailureRule
from factored_reco.model.space import AbstractionIndex, FactoredSpace

__all__ = [
    "FactoredModel",
    "Variable",
    "load_model",
    "bundled_models",
    "require_same_model",
    "DBN",
    "FailureRule",
    "FactoredSpace",
    "AbstractionIndex",
]
