"""Small helpers shared by every layer: seeds to random generators, forwarding the names a module moved.

Examples
--------
>>> rng = as_rng(0)
>>> as_rng(rng) is rng
True
"""

from __future__ import annotations

import importlib
import warnings

import numpy as np

__all__ = ["as_rng", "moved_attribute"]


def as_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """Turn a seed argument into a ``numpy.random.Generator``.

    A ``Generator`` is returned as it is (so that a caller's stream goes on);
    an int or ``None`` seeds a new one (``numpy.random.default_rng``).

    Examples
    --------
    >>> int(as_rng(1).integers(10)) == int(as_rng(1).integers(10))
    True
    """
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def moved_attribute(module: str, name: str, moved: dict[str, str]):
    """``getattr`` for a name that moved from ``module`` to ``moved[name]`` (a module ``__getattr__``).

    The name is imported from its new module when first asked for, with a
    :class:`DeprecationWarning` naming the new import path; a name that never
    lived in ``module`` is an ``AttributeError`` as usual.

    Examples
    --------
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     f = moved_attribute("old.place", "as_rng", {"as_rng": "factored_reco._utils"})
    >>> f is as_rng, str(caught[0].message)
    (True, 'old.place.as_rng moved to factored_reco._utils.as_rng; import it from there')
    """
    target = moved.get(name)
    if target is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    warnings.warn(
        f"{module}.{name} moved to {target}.{name}; import it from there",
        DeprecationWarning,
        stacklevel=3,
    )
    return getattr(importlib.import_module(target), name)
