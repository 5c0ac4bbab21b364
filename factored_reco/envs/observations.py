"""Observations of a discrete environment mapped onto a tabular model's variables.

A tabular model's state is a vector of value indices, one per variable in
the model file's order. gymnasium environments observe a discrete state in
one of these forms, each mapped automatically:

- ``Discrete(n)``: a state id, the mixed-radix code of the variables (the
  first most significant), ``n`` the product of the domain sizes; the id is
  ``observation - start``;
- ``Tuple`` of ``Discrete`` and ``MultiDiscrete`` spaces, a ``MultiDiscrete``
  or a ``MultiBinary``: one component per variable, in the model's order,
  each with as many values as its variable; the value index is
  ``component - start`` (a ``MultiDiscrete`` contributes its components in
  row-major order, a ``MultiBinary`` components of size 2).

Anything else (a count or a size that differs, a ``Box``, a ``Dict``) is one
:class:`~factored_reco.exceptions.ModelFileError` naming the space and the
model's variables. :meth:`ObservationMap.check` is the ``check_env``-style
test ``collect`` runs before collecting: observations sampled from the space
decode into the model's domain and encode back to themselves.

Examples
--------
>>> import gymnasium as gym
>>> from factored_reco import FactoredModel
>>> cards = FactoredModel.from_dict({
...     "model": {"name": "cards"},
...     "variables": {"total": {"size": 32}, "shown": {"size": 11}, "ace": {"size": 2}},
...     "actions": {"names": ["stick", "hit"]},
... })
>>> omap = observation_map(cards, gym.make("Blackjack-v1").observation_space)
>>> omap.decode((13, 10, 0)).tolist(), omap.encode([13, 10, 0])
([13, 10, 0], (13, 10, 0))
>>> observation_map(cards, gym.spaces.Discrete(704)).decode(443).tolist()
[20, 1, 1]
>>> observation_map(cards, gym.spaces.Tuple((gym.spaces.Discrete(32), gym.spaces.Discrete(11))))
Traceback (most recent call last):
...
factored_reco.exceptions.ModelFileError: <dict>: the observation space Tuple(Discrete(32), Discrete(11)) has 2 components; the model has 3 variables (total, shown, ace): one component per variable, in the model's order
"""

from __future__ import annotations

import numpy as np

from factored_reco.exceptions import DatasetError, ModelFileError
from factored_reco.model.factored_model import FactoredModel, load_model
from factored_reco.model.space import FactoredSpace

__all__ = ["ObservationMap", "observation_map"]


class ObservationMap:
    """How one observation space maps onto a tabular model's value indices (see the module notes).

    Build it with :func:`observation_map`, which checks the space.

    Attributes
    ----------
    model : FactoredModel
    space : gymnasium.spaces.Space
    kind : {"id", "components"}
        A state id (``Discrete``) or one component per variable.
    start : int or int64 array (k,)
        The id's ``start`` (``kind == "id"``), or each component's.
    """

    def __init__(self, model: FactoredModel, space, kind: str, start, parts=None, where=""):
        self.model = model
        self.space = space
        self.kind = kind
        self.start = start
        self.where = where
        self._parts = parts  # components: [(kind, count, shape)] per subspace of a Tuple, else None
        self._flat = parts is not None and all(p[0] == "discrete" for p in parts)
        self._space = FactoredSpace(model.sizes)
        self._sizes = np.asarray(model.sizes, dtype=np.int64)

    # ------------------------------------------------------------------ decode
    def _values(self, obs) -> np.ndarray:
        if self.kind == "id":
            v = np.asarray(obs)
            if v.ndim != 0 or v.dtype.kind not in "iu":
                raise self._shape_error(obs)
            return np.array([int(v) - self.start], dtype=np.int64)
        if self._parts is None:  # MultiDiscrete / MultiBinary: one array
            v = np.asarray(obs)
        else:
            if not isinstance(obs, tuple) or len(obs) != len(self._parts):
                raise self._shape_error(obs)
            if self._flat:  # a Tuple of Discrete: one number per component
                try:
                    v = np.array(obs)
                except (TypeError, ValueError):
                    raise self._shape_error(obs) from None
                if v.dtype.kind not in "iub" or v.shape != (len(self._parts),):
                    raise self._shape_error(obs)
                return v.astype(np.int64) - self.start
            v = np.concatenate([np.asarray(x).reshape(-1) for x in obs])
        if v.dtype.kind not in "iub" or v.size != self.model.n_variables:
            raise self._shape_error(obs)
        return v.reshape(-1).astype(np.int64) - self.start

    def _shape_error(self, obs) -> DatasetError:
        return DatasetError(
            f"{self.where}observation {obs!r} does not belong to the observation space {self.space}"
        )

    def decode(self, obs) -> np.ndarray:
        """The value indices ``(k,)`` of one observation.

        Raises
        ------
        DatasetError
            An observation that is not of the space, or whose values lie
            outside the model's domain (the message names the variable).
        """
        v = self._values(obs)
        if self.kind == "id":
            n = self._space.n
            if not 0 <= v[0] < n:
                raise DatasetError(
                    f"{self.where}observation {obs!r} is outside the state ids "
                    f"{self.start}..{self.start + n - 1} of the model's {n} states"
                )
            return self._space.decode(v)[0]
        if v.min() < 0 or (v >= self._sizes).any():
            bad = (v < 0) | (v >= self._sizes)
            c = int(np.flatnonzero(bad)[0])
            var = self.model.variables[c]
            raise DatasetError(
                f"{self.where}observation {obs!r}: component {c} ({var.name}) = "
                f"{int(v[c] + np.broadcast_to(self.start, v.shape)[c])} is outside the domain of "
                f"{var.name} ({var.size} values)"
            )
        return v

    def encode(self, state):
        """The observation of one state of value indices (as the space would give it)."""
        s = np.asarray(state, dtype=np.int64).reshape(-1)
        if self.kind == "id":
            return int(self._space.encode(s[None, :])[0]) + self.start
        values = s + self.start
        if self._parts is None:
            return values.reshape(self.space.shape).astype(self.space.dtype)
        out, at = [], 0
        for kind, count, shape in self._parts:
            chunk = values[at : at + count]
            out.append(int(chunk[0]) if kind == "discrete" else chunk.reshape(shape))
            at += count
        return tuple(out)

    def check(self, n: int = 64, seed: int = 0) -> None:
        """``check_env``-style: ``n`` observations sampled from the space decode and encode back.

        Raises
        ------
        DatasetError
            A sampled observation that does not decode into the model's domain.
        """
        space = self.space
        space.seed(int(seed))
        for _ in range(int(n)):
            obs = space.sample()
            state = self.decode(obs)
            back = self.encode(state)
            if not _same(back, obs):
                raise DatasetError(
                    f"{self.where}observation {obs!r} of {space} decodes to "
                    f"({self.model.format_state(state)}), which encodes to {back!r}"
                )


def _same(a, b) -> bool:
    if isinstance(a, tuple) or isinstance(b, tuple):
        return (
            isinstance(a, tuple)
            and isinstance(b, tuple)
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b))
        )
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


def _variables(model: FactoredModel) -> str:
    return ", ".join(f"{v.name}" for v in model.variables)


def observation_map(model: FactoredModel | str, space, where: str | None = None) -> ObservationMap:
    """The :class:`ObservationMap` of ``space`` onto ``model``'s variables, checked.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model.
    space : gymnasium.spaces.Space
        The environment's ``observation_space``.
    where : str, optional
        What messages name first (default: the model file).

    Raises
    ------
    ModelFileError
        A space of another form or another size than the model's variables
        (the message names the space and the variables).
    """
    import gymnasium as gym

    model = load_model(model)
    model.require_discrete("mapping observations onto variables")
    where = f"{model.source}: " if where is None else (f"{where}: " if where else "")
    sp = gym.spaces
    k = model.n_variables
    sizes = list(model.sizes)
    names = _variables(model)
    if isinstance(space, sp.Discrete):
        n = int(np.prod(sizes, dtype=object))
        if int(space.n) != n:
            raise ModelFileError(
                f"{where}the observation space {space} has {int(space.n)} states; the model's "
                f"variables ({', '.join(f'{v.name} {v.size}' for v in model.variables)}) make {n}: "
                "a Discrete observation is the mixed-radix code of the variables, the first most "
                "significant"
            )
        return ObservationMap(model, space, "id", int(space.start), where=where)
    parts = None
    if isinstance(space, sp.Tuple):
        comps, parts = [], []
        for i, sub in enumerate(space.spaces):
            if isinstance(sub, sp.Discrete):
                comps.append((int(sub.n), int(sub.start), f"component {i} ({sub})"))
                parts.append(("discrete", 1, ()))
            elif isinstance(sub, sp.MultiDiscrete):
                nv, st = np.asarray(sub.nvec).reshape(-1), np.asarray(sub.start).reshape(-1)
                comps += [(int(a), int(b), f"component {i} ({sub})") for a, b in zip(nv, st)]
                parts.append(("multi", len(nv), tuple(np.shape(sub.nvec))))
            else:
                raise _unsupported(where, space, model, f"its component {i} is {sub}")
    elif isinstance(space, sp.MultiDiscrete):
        nv, st = np.asarray(space.nvec).reshape(-1), np.asarray(space.start).reshape(-1)
        comps = [(int(a), int(b), f"component {j}") for j, (a, b) in enumerate(zip(nv, st))]
    elif isinstance(space, sp.MultiBinary):
        comps = [(2, 0, f"component {j}") for j in range(int(np.prod(space.shape)))]
    else:
        raise _unsupported(where, space, model, None)
    if len(comps) != k:
        raise ModelFileError(
            f"{where}the observation space {space} has {len(comps)} components; the model has "
            f"{k} variables ({names}): one component per variable, in the model's order"
        )
    for var, (count, _, label) in zip(model.variables, comps):
        if count != var.size:
            raise ModelFileError(
                f"{where}the observation space {space}: {label} has {count} values, but variable "
                f"{var.name} has {var.size}; give {var.name} size = {count} (one component per "
                f"variable, in the model's order: {names})"
            )
    start = np.array([s for _, s, _ in comps], dtype=np.int64)
    return ObservationMap(model, space, "components", start, parts, where=where)


def _unsupported(where: str, space, model: FactoredModel, why: str | None) -> ModelFileError:
    return ModelFileError(
        f"{where}the observation space {space} cannot be mapped onto the model's variables "
        f"({_variables(model)})" + (f": {why}" if why else "") + "; a tabular model takes "
        "Discrete(n) (the mixed-radix state id), a MultiDiscrete or MultiBinary, or a Tuple of "
        "Discrete and MultiDiscrete spaces with one component per variable"
    )
