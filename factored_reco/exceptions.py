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

from factored_reco._names import one_line

__all__ = [
    "FactoredRecoError",
    "ModelFileError",
    "DatasetError",
    "ModelMismatchError",
    "UnknownNameError",
    "AbstractionError",
    "NotFittedError",
    "PersistenceError",
    "ConfigError",
    "ExpertError",
    "PathError",
    "ParameterError",
    "CapacityError",
    "PolicyCheckError",
    "ConvergenceWarning",
]


class FactoredRecoError(Exception):
    r"""Base class of every error raised by factored_reco on bad input or misuse.

    A message is one line: control characters and line breaks in it (from a
    name or a path) are escaped as ``repr`` would, so printing an error never
    sends terminal control codes.

    Examples
    --------
    >>> print(FactoredRecoError("bad name " + repr("a") + chr(10) + chr(27) + "[2J"))
    bad name 'a'\n\x1b[2J
    """

    def __init__(self, *args):
        if len(args) == 1 and isinstance(args[0], str):
            args = (one_line(args[0]),)
        super().__init__(*args)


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


class UnknownNameError(FactoredRecoError, KeyError):
    """A lookup by name found nothing: an action or variable of a DBN, an end node, a report entry.

    Also a ``KeyError`` (``except KeyError`` keeps working), whose message reads
    as the others (not quoted as a key): it names what was looked up and
    what is known, e.g. ``unknown end node 'done' (nodes: reward, terminal, failure)``.

    Examples
    --------
    >>> print(UnknownNameError("unknown action 'fly' (actions: go, stay)"))
    unknown action 'fly' (actions: go, stay)
    """

    def __str__(self) -> str:
        return Exception.__str__(self)


class AbstractionError(FactoredRecoError, ValueError):
    """An abstraction names unknown variables, is empty, or is not declared."""


class NotFittedError(FactoredRecoError, ValueError):
    """A learner or agent was used before ``fit`` was called."""


class PersistenceError(FactoredRecoError, ValueError):
    """A saved file cannot be loaded: wrong format, version or model."""


class ModelMismatchError(DatasetError, PersistenceError):
    """Data, transitions or a saved file belong to another model (another content hash).

    The one error of the one check, :func:`factored_reco.model.factored_model.require_same_model`;
    a :class:`DatasetError` (data in memory) and a :class:`PersistenceError`
    (a saved file) at once. The message names where, what, the model it belongs
    to and the model it was given to, e.g. ``d.npz: the data set belongs to model
    'taxi_rainy', not 'taxi'; load it with Dataset.load(path, model)``.
    """


class ConfigError(FactoredRecoError, ValueError):
    """An experiment configuration or CLI argument is out of range."""


class ExpertError(ConfigError):
    """A user's expert (``--expert MODULE:FUNCTION``) cannot be loaded, raised, or answered badly.

    The message names the expert, the state it was asked about and what was
    wrong (an answer that is not one action per state, or the exception it
    raised). An exception raised by the user's code is chained as
    ``__cause__``: its traceback is the user's, which the command line shows
    with ``--debug``.
    """


class PathError(FactoredRecoError, OSError):
    """A file or folder cannot be read or written.

    Raised for an output path that is not a regular file (a directory, a
    symbolic link, a FIFO, a device), a parent that is not a directory, a
    missing permission, a name too long, a full disk, and every other
    ``OSError`` on input or output. The message names the path and the reason,
    e.g. ``out/xy.npz: cannot write: Permission denied``.
    """


class ParameterError(ConfigError, TypeError):
    """A function argument has the wrong type or value (a state, ``gamma``, ``max_iter``).

    Also a ``TypeError``, like scikit-learn's ``InvalidParameterError``: a
    string where a number belongs and a number out of range are both caught by
    ``except ValueError`` and by ``except TypeError``. The message names the
    argument and what is allowed.
    """


class CapacityError(FactoredRecoError, MemoryError):
    """A computation would need more memory than is available.

    Raised before allocating (a recovery MDP over more ground states than fit,
    say); the message states the size, the memory available and what would fit.
    """


class PolicyCheckError(FactoredRecoError, AssertionError):
    """A policy breaks a clause of the policy protocol (:func:`~factored_reco.agents.checks.check_policy`)."""


class ConvergenceWarning(RuntimeWarning):
    """An iterative solver stopped at its iteration cap before converging."""
