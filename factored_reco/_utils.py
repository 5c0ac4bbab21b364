"""Small helpers shared by every layer: seeds to random generators.

Examples
--------
>>> rng = as_rng(0)
>>> as_rng(rng) is rng
True
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_rng"]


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
