"""The Nearest Neighbor baseline of the paper's tabular experiment.

In a state of the data (``S_D``) the agent acts as the imitation policy
(count-weighted sampling of the expert's actions). Elsewhere it projects the
state onto an abstraction (the paper uses ``{x, y}``, "the nearest abstract
Cartesian state") and samples the expert action of the nearest projected
state of ``D``. It never requests.

Distances are L1 over the value indices of the projected variables (weighted
by the model's variable weights, 1 for discrete variables). Ties are broken
at random, in two stages:

1. uniformly among the nearest abstract states of ``D`` (the projections of
   ``S_D`` at the smallest distance),
2. then count-weighted among the actions the expert took from the chosen
   abstract state, ``N(s_bar, a) / N(s_bar)``, counts pooled over every state
   of ``D`` that projects onto it.

So outside ``S_D``,
``P(a | s) = (1 / |N(s)|) * sum_{s_bar in N(s)} N(s_bar, a) / N(s_bar)``, with
``N(s)`` the nearest abstract states; :meth:`NearestNeighborPolicy.action_probabilities`
returns exactly these probabilities, and ``act_batch`` samples from them. For a
tabular model the table is computed once per abstract state at ``fit``.

Examples
--------
>>> from factored_reco import load_model, Dataset
>>> model = load_model("taxi")
>>> data = Dataset(model, states=[[0, 0, 0, 1], [2, 2, 0, 1]], actions=[0, 2],
...                next_states=[[1, 0, 0, 1], [2, 3, 0, 1]])
>>> nn = NearestNeighborPolicy(model, "xy", seed=0).fit(data)
>>> nn.act([0, 0, 0, 1])          # in S_D: the imitation policy (south)
0
>>> nn.act([0, 1, 3, 2])          # (y, x) = (0, 1) is nearest to (0, 0): south
0
>>> nn.act([3, 3, 3, 2])          # nearest to (2, 2): east
2
>>> nn.action_probabilities([[1, 1, 3, 2]])   # (1, 1) is 2 away from both; last: REQUEST
array([[0.5, 0. , 0.5, 0. , 0. , 0. , 0. ]])

References
----------
Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from Expert
Demonstrations." ICAPS 2021 (Section "Tabular Experiments").
"""

from __future__ import annotations

import numpy as np

from factored_reco._validation import as_rng, as_states
from factored_reco.base import BasePolicy
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import DatasetError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = ["NearestNeighborPolicy"]

# rows of the abstract-state x data-state distance matrix computed at once
_CHUNK_ELEMENTS = 4_000_000


class NearestNeighborPolicy(BasePolicy):
    """Imitation in ``S_D``; the nearest projected data state's expert action elsewhere.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model.
    abstraction : str or sequence of str, optional
        A declared abstraction name or the variables to project on. Default:
        every variable of the model (nearest neighbour on the full state).
        The paper projects taxi on ``"xy"`` (``("y", "x")``).
    seed : int, Generator or None
        Randomness of the sampling (imitation and tie-breaking).

    Attributes
    ----------
    variables_ : tuple of str
        The abstraction's variables, in model order.
    abstract_probabilities_ : ndarray (n_abstract, n_actions)
        Action probabilities outside ``S_D``, per abstract state.
    nearest_distance_ : ndarray (n_abstract,)
        L1 distance from each abstract state to the nearest projection of ``S_D``.

    Raises
    ------
    DatasetError
        ``fit`` on a data set without transitions (no state to be near to).
    """

    def __init__(
        self,
        model: FactoredModel | str,
        abstraction=None,
        seed: int | np.random.Generator | None = None,
    ):
        self.model = load_model(model)
        self.model.require_discrete("NearestNeighborPolicy")
        self.abstraction = abstraction
        self.seed = seed
        self._resolve(abstraction)  # a bad abstraction fails here, at construction

    @property
    def variables(self) -> tuple[str, ...]:
        """The variables the data is projected on (every variable for ``abstraction=None``)."""
        return self._resolve(self.abstraction)

    def _resolve(self, abstraction) -> tuple[str, ...]:
        """The variables of the ``abstraction`` parameter (every variable for None)."""
        if abstraction is None:
            return tuple(self.model.variable_names)
        return self.model.abstraction(
            abstraction if isinstance(abstraction, str) else list(abstraction)
        )

    def fit(self, data: Dataset) -> NearestNeighborPolicy:
        """Count the data and precompute the action probabilities of every abstract state.

        Only the expert's steps count (:meth:`~factored_reco.Dataset.expert_steps`).
        """
        data = data.expert_steps()
        if len(data) == 0:
            raise DatasetError(
                f"{data.source}: NearestNeighborPolicy needs at least one transition to fit"
            )
        variables = self.variables  # as set now (set_params)
        model = self.model
        index = model.abstraction_index(list(variables))
        n_abs, n_act = index.n_abstract, model.n_actions
        # pooled counts N(s_bar, a) over the transitions of D (their states are S_D)
        sbar = index.split_ids(data.state_ids)[0]
        counts = np.zeros((n_abs, n_act), dtype=np.float64)
        np.add.at(counts, (sbar, data.actions), 1.0)
        seen = np.flatnonzero(counts.sum(axis=1) > 0)
        per_state = counts[seen] / counts[seen].sum(axis=1, keepdims=True)
        # L1 distance of every abstract state to every seen one, in chunks
        w = model.weights[index.keep]
        all_vals = index.abstract_space.all_states().astype(np.float64) * w
        seen_vals = all_vals[seen]
        probs = np.empty((n_abs, n_act))
        nearest = np.empty(n_abs)
        step = max(1, _CHUNK_ELEMENTS // max(len(seen) * len(w), 1))
        for lo in range(0, n_abs, step):
            d = np.abs(all_vals[lo : lo + step, None, :] - seen_vals[None, :, :]).sum(axis=2)
            dmin = d.min(axis=1)
            tie = np.isclose(d, dmin[:, None], rtol=0.0, atol=1e-9)
            probs[lo : lo + step] = (tie @ per_state) / tie.sum(axis=1, keepdims=True)
            nearest[lo : lo + step] = dmin
        self.index_ = index
        self.variables_ = variables
        self.abstract_probabilities_ = probs
        self.abstract_cumulative_ = np.cumsum(probs, axis=1)
        self.nearest_distance_ = nearest
        self.data_ = data
        self.rng_ = as_rng(self.seed)
        return self

    #: ``act`` samples from :meth:`action_probabilities`.
    stochastic = True

    def action_probabilities(self, states=None, *, ids=None) -> np.ndarray:
        """The ``(n, n_actions + 1)`` action distribution of states (or flat ``ids``).

        The last column is :data:`~factored_reco.base.REQUEST`, always 0: the
        policy never asks.
        """
        self._check_fitted("data_")
        if ids is None:
            ids = self.data_.space.encode(as_states(self.model, states), check_input=False)
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        out = np.zeros((len(ids), self.model.n_actions + 1))
        out[:, :-1] = self.abstract_probabilities_[self.index_.split_ids(ids)[0]]
        sd = self.data_.visited_ids
        pos = np.searchsorted(sd, ids).clip(max=len(sd) - 1)
        hit = np.flatnonzero(sd[pos] == ids)
        counts = self.data_.action_counts[pos[hit]].astype(np.float64)
        out[hit, :-1] = counts / counts.sum(axis=1, keepdims=True)
        return out

    def act_ids(self, ids) -> np.ndarray:
        """Sampled actions for flat ground ids (never REQUEST)."""
        self._check_fitted("data_")
        ids = np.asarray(ids, dtype=np.int64)
        cum = np.cumsum(self.action_probabilities(ids=ids.ravel())[:, :-1], axis=1)
        u = self.rng_.random(len(cum)) * cum[:, -1]
        return np.argmax(cum > u[:, None], axis=1).astype(np.int64).reshape(ids.shape)

    def _state_model(self):
        return self.model

    def act_batch(self, states) -> np.ndarray:
        self._check_fitted("data_")
        return self.act_ids(
            self.data_.space.encode(as_states(self.model, states), check_input=False)
        )

    def __repr__(self) -> str:
        return (
            f"NearestNeighborPolicy(model={self.model.name!r}, abstraction={list(self.variables)})"
        )
