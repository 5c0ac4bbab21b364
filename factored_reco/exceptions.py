"""The exception family of factored_reco.

Every error the toolkit raises on bad input is a :class:`FactoredRecoError`;
each narrow subclass also inherits the builtin that fits (``ValueError`` or
``TypeError``), so ``except ValueError`` in user code keeps working.

Examples
--------
>>> from factored_reco.exceptions import ModelFileError, FactoredRecoError
>>> issubclass(ModelFileError, ValueError) and issubclass(ModelFileError, FactoredRecoError)
True
"""

from __future__ import annotations

__all__ = [
    "FactoredRecoError",
    "ModelFileError",
    "DatasetError",
    "AbstractionError",
    "NotFittedError",
    "PersistenceError",
    "ConfigError",
]


class FactoredRecoError(Exception):
    """Base class of every error raised by factored_reco on bad input or misuse."""


class ModelFileError(FactoredRecoError, ValueError):
    """A model file (TOML) is malformed: syntax, schema, or references.

    The message names the file, the TOML key path, what was found and what is
    allowed, e.g. ``models/taxi.toml: [dbn.default] x: parent 'z' is not a
    variable (variables: y, x, passenger, destination)``.
    """


class DatasetError(FactoredRecoError, ValueError):
    """A data set does not match its model: keys, shapes, dtypes, domains, NaN.

    The message names the file (when there is one), the array, and the row and
    column of the first offending entry.
    """


class AbstractionError(FactoredRecoError, ValueError):
    """An abstraction names unknown variables, is empty, or is not declared."""


class NotFittedError(FactoredRecoError, ValueError):
    """A learner or agent was used before ``fit`` was called."""


class PersistenceError(FactoredRecoError, ValueError):
    """A saved file cannot be loaded: wrong format, version or model."""


class ConfigError(FactoredRecoError, ValueError):
    """An experiment configuration or CLI argument is out of range."""
