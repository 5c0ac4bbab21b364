"""The policy protocol every agent answers: ``REQUEST``, ``Policy``, ``BasePolicy``, ``BaseEstimator``.

A policy maps factored states to actions. It answers three questions, like
stable-baselines3's one ``predict``:

- ``act(state) -> int``: one action for one state;
- ``act_batch(states) -> ndarray (n,)``: one action per row of an ``(n, k)``
  array of states;
- ``action_probabilities(states) -> ndarray (n, n_actions + 1)``: the
  distribution ``act`` samples from (Definition 3 of the paper for RECO).
  Column ``a`` is the probability of action ``a``; the last column, which
  ``probs[:, REQUEST]`` indexes because :data:`REQUEST` is ``-1``, is the
  probability that the policy asks its supervisor. Each row sums to one.

An agent that cannot act returns :data:`REQUEST`. Fitted objects follow
scikit-learn's estimator contract (:class:`BaseEstimator`): ``__init__``
stores the parameters, ``fit(data)`` does the work and returns ``self``,
fitted attributes end in ``_``, and ``get_params`` reads the parameters from
the signature of ``__init__``.

Examples
--------
>>> import numpy as np
>>> from factored_reco import Dataset, ImitationPolicy
>>> data = Dataset("taxi", states=[[0, 0, 0, 1]] * 4, actions=[2, 2, 2, 0],
...                next_states=[[0, 1, 0, 1]] * 3 + [[1, 0, 0, 1]])
>>> pi = ImitationPolicy(seed=0).fit(data)
>>> isinstance(pi, Policy)
True
>>> pi.action_probabilities([[0, 0, 0, 1], [4, 4, 0, 1]])
array([[0.25, 0.  , 0.75, 0.  , 0.  , 0.  , 0.  ],
       [0.  , 0.  , 0.  , 0.  , 0.  , 0.  , 1.  ]])
>>> pi.action_probabilities([[4, 4, 0, 1]])[:, REQUEST]     # outside the data: it asks
array([1.])
>>> pi.get_params()
{'greedy': False, 'seed': 0}
"""

from __future__ import annotations

import inspect
from typing import Protocol, runtime_checkable

import numpy as np

from factored_reco._validation import as_states
from factored_reco.exceptions import NotFittedError, ParameterError

__all__ = [
    "REQUEST",
    "Policy",
    "BaseEstimator",
    "BasePolicy",
    "probabilities_of_actions",
]

#: The action an agent returns when it asks its supervisor (also the column of
#: the request in :meth:`Policy.action_probabilities`: the last one).
REQUEST = -1


@runtime_checkable
class Policy(Protocol):
    """What every agent answers (like stable-baselines3's ``PolicyPredictor``)."""

    def act(self, state) -> int:
        """One action (or :data:`REQUEST`) for one state."""

    def act_batch(self, states) -> np.ndarray:
        """Actions (or :data:`REQUEST`) for an ``(n, k)`` array of states."""

    def action_probabilities(self, states) -> np.ndarray:
        """The ``(n, n_actions + 1)`` distribution ``act`` samples; the last column is REQUEST."""


def probabilities_of_actions(actions, n_actions: int) -> np.ndarray:
    """The ``(n, n_actions + 1)`` distribution of a deterministic choice (REQUEST the last column).

    Examples
    --------
    >>> probabilities_of_actions([1, REQUEST], 3)
    array([[0., 1., 0., 0.],
           [0., 0., 0., 1.]])
    """
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    out = np.zeros((len(actions), n_actions + 1))
    out[np.arange(len(actions)), np.where(actions == REQUEST, n_actions, actions)] = 1.0
    return out


class BaseEstimator:
    """scikit-learn's estimator contract: parameters from ``__init__``, fitted attributes with ``_``.

    ``get_params`` reads the parameter names from the signature of
    ``__init__`` (no list kept by hand; an ``__init__`` that passes
    ``**kwargs`` on adds its parent's) and returns the attributes of those
    names; ``set_params`` sets them (refit afterwards). A constructor may take
    the data as a documented shortcut (``RecoAgent(model, data)`` calls
    ``fit(data)``): such arguments, and a parent's argument that a subclass
    fixes, are listed in ``_not_params``.
    """

    #: Constructor arguments that are not parameters (a ``fit`` shortcut, a fixed parent argument).
    _not_params: tuple[str, ...] = ()

    @classmethod
    def _param_names(cls) -> list[str]:
        names: list[str] = []
        for klass in cls.__mro__:
            init = klass.__dict__.get("__init__")
            if init is None:
                continue
            params = inspect.signature(init).parameters.values()
            for p in params:
                if p.name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                    continue
                if p.name not in names and p.name not in cls._not_params:
                    names.append(p.name)
            if not any(p.kind == p.VAR_KEYWORD for p in params):
                break
        return names

    def get_params(self, deep: bool = False) -> dict:
        """The constructor parameters, by name (``deep`` is accepted for scikit-learn; unused)."""
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params):
        """Set constructor parameters; returns self. Call ``fit`` again for them to count."""
        known = self._param_names()
        for name, value in params.items():
            if name not in known:
                raise ParameterError(
                    f"{type(self).__name__} has no parameter {name!r} (parameters: {', '.join(known)})"
                )
            setattr(self, name, value)
        return self

    def _check_fitted(self, attr: str) -> None:
        if not hasattr(self, attr):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(data) first"
            )


class BasePolicy(BaseEstimator):
    """Implements ``act`` through ``act_batch``; subclasses write ``act_batch``.

    A subclass whose choice is deterministic (``stochastic = False``, the
    default) gets :meth:`action_probabilities` for free: the one-hot rows of
    ``act_batch``. A stochastic one writes it.
    """

    #: Whether ``act_batch`` samples (then the subclass writes ``action_probabilities``).
    stochastic = False

    def act(self, state) -> int:
        model = self._state_model()
        if model is not None:  # validated once, here
            return int(self._act_checked(as_states(model, state, single=True))[0])
        return int(self.act_batch(np.asarray(state)[None, :])[0])

    def _state_model(self):
        """The model whose states this policy takes (for validation), or None."""
        return None

    def _act_checked(self, states) -> np.ndarray:
        """``act_batch`` on states already validated against ``_state_model()``.

        A subclass whose ``act_batch`` validates writes this to skip a second check.
        """
        return self.act_batch(states)

    def _n_actions(self) -> int:
        """The action count: a fitted ``n_actions_``, else the model's (or the fitted imitation's)."""
        for owner in (self, getattr(self, "imitation_", None)):
            n = getattr(owner, "n_actions_", None)
            if n is not None:
                return int(n)
        model = self._state_model()
        if model is None:
            model = getattr(self, "model", None)
        if model is None:
            raise NotFittedError(
                f"this {type(self).__name__} knows no model (its action count); fit or bind it first"
            )
        return model.n_actions

    def act_batch(self, states) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def action_probabilities(self, states) -> np.ndarray:
        """The ``(n, n_actions + 1)`` distribution of the actions; the last column is REQUEST.

        A deterministic policy puts all the mass on what ``act_batch`` returns.
        """
        if self.stochastic:  # pragma: no cover - every stochastic policy writes its own
            raise NotImplementedError(f"{type(self).__name__} writes no action_probabilities")
        model = self._state_model()
        if model is not None:
            states = as_states(model, states)
        else:
            states = np.asarray(states)
            states = states[None, :] if states.ndim == 1 else states
        return probabilities_of_actions(self.act_batch(states), self._n_actions())
