"""The one definition of a failure step, used by the check, the recovery MDP, every experiment and ``play``.

A step of a data set is a *failure* (docs/model-format.md, "Failures"):

1. where the data set has a ``failed`` column: as that column says;
2. else, where the model declares ``[failure]``: by its rule
   (:class:`~factored_reco.model.failure.FailureRule`: ``reward_below``,
   ``end_reward_below``, ``every_end``, combined with "or");
3. else, by the default rule: an episode end whose reward is below the best
   end's in the data (:func:`~factored_reco.model.failure.default_failures`).
   A caller that judges episodes of its own (an experiment's test episodes)
   passes the best end of a fixed reference, never of each trial's data.

An episode *fails* when at least one of its steps is a failure
(:func:`episode_failures`).

Examples
--------
>>> from factored_reco import Dataset, FactoredModel
>>> doc = {"variables": {"cell": {"size": 3}}, "actions": {"names": ["go"]},
...        "failure": {"reward_below": -50}}
>>> cliff = FactoredModel.from_dict(doc)
>>> data = Dataset(cliff, [[0], [1], [0]], [0, 0, 0], [[1], [0], [1]],
...                rewards=[-1.0, -100.0, -1.0], terminated=[False, False, False])
>>> failure_steps(data).tolist(), failure_source(data)
([False, True, False], 'rule')
>>> failure_steps(label_failures(data)).tolist(), label_failures(data).failed is not None
([False, True, False], True)
>>> episode_failures(failure_steps(data), data.episode).tolist()   # one episode, one failure
[1]
"""

from __future__ import annotations

import numpy as np

from factored_reco.exceptions import ParameterError
from factored_reco.model.failure import DEFAULT_RULE_TEXT, default_failures

__all__ = [
    "failure_steps",
    "failure_source",
    "failure_definition",
    "best_end_reward",
    "episode_failures",
    "label_failures",
    "failure_judge",
]


def failure_source(data) -> str:
    """Where the failure flags of ``data`` come from: ``"column"``, ``"rule"`` or ``"default"``."""
    if data.failed is not None:
        return "column"
    return "rule" if data.model.failure is not None else "default"


def failure_definition(model, data=None) -> str:
    """What counts as a failure for ``model`` (and ``data``), in words, for reports and summaries.

    >>> from factored_reco import load_model
    >>> print(failure_definition(load_model("hazard_grid")))
    an episode end whose reward is below 0 ([failure] of the model)
    """
    if data is not None and data.failed is not None:
        if model.failure is not None:
            return (
                f"the data set's failed column (the model's [failure]: {model.failure.describe()})"
            )
        return "the data set's failed column"
    if model.failure is not None:
        return f"{model.failure.describe()} ([failure] of the model)"
    return DEFAULT_RULE_TEXT


def best_end_reward(data) -> float | None:
    """The reward of the best episode end of ``data`` (None without rewards, ends or an end)."""
    if data.rewards is None or data.terminated is None or not data.terminated.any():
        return None
    return float(data.rewards[data.terminated].max())


def failure_steps(data, *, best_end: float | None = None) -> np.ndarray:
    """Which steps of ``data`` are failures: the ``failed`` column, else the model's rule, else the default.

    Parameters
    ----------
    data : Dataset
    best_end : float, optional
        The default rule only: the best end's reward to compare with (a fixed
        reference, such as an experiment's); default: the best end of ``data``.

    Returns
    -------
    ndarray of bool, shape (T,)
    """
    if not (hasattr(data, "model") and hasattr(data, "failed") and hasattr(data, "terminated")):
        raise ParameterError(f"data must be a Dataset; got {type(data).__name__}")
    if best_end is not None and not (
        isinstance(best_end, (int, float, np.integer, np.floating))
        and not isinstance(best_end, (bool, np.bool_))
        and np.isfinite(best_end)
    ):
        raise ParameterError(f"best_end must be None or a finite number; got {best_end!r}")
    if data.failed is not None:
        return np.array(data.failed, dtype=bool)
    rule = data.model.failure
    if rule is not None:
        if data.rewards is None and data.terminated is None:
            return np.zeros(len(data), dtype=bool)  # nothing the rule could read
        return rule.flags(data.rewards, data.terminated)
    if data.terminated is None:
        return np.zeros(len(data), dtype=bool)
    return default_failures(data.rewards, data.terminated, best_end)


def episode_failures(flags, episode) -> np.ndarray:
    """Failure steps per episode, in order of the episode ids (``numpy.unique`` order).

    >>> episode_failures([True, False, True, True], [0, 0, 3, 3]).tolist()
    [1, 2]
    """
    flags = np.asarray(flags, dtype=bool)
    _, inv = np.unique(np.asarray(episode), return_inverse=True)
    return np.bincount(inv.ravel(), weights=flags, minlength=int(inv.max(initial=-1)) + 1).astype(
        np.int64
    )


def label_failures(data):
    """``data`` with a ``failed`` column by the model's ``[failure]`` rule (what collectors write).

    Unchanged when the data has the column already, or when the model declares
    no rule: the default rule is relative to the data it is applied to, so it
    is applied where the data is used, never frozen into a column.
    """
    if data.failed is not None or data.model.failure is None:
        return data
    return data.replace(failed=failure_steps(data))


def failure_judge(model, reference=None):
    """``flags(rewards, terminated)``: the failures of new steps (episodes a data set does not hold).

    The model's ``[failure]`` rule, or the default rule with the best end of
    ``reference`` (a fixed data set: the agent's data, an experiment's
    reference demonstrations; never each trial's own). With the default rule
    and a reference without rewards, every end is a failure; without an end
    in the reference, none is.

    >>> from factored_reco import load_model
    >>> judge = failure_judge(load_model("hazard_grid"))
    >>> judge(np.array([-1.0, -20.0, 20.0]), np.array([False, True, True])).tolist()
    [False, True, False]
    """
    rule = model.failure
    if rule is not None:
        return rule.flags
    if reference is not None and reference.rewards is None:
        return lambda rewards, terminated: np.asarray(terminated, dtype=bool).copy()
    best = None if reference is None else best_end_reward(reference)

    def default(rewards, terminated):
        t = np.asarray(terminated, dtype=bool)
        if best is None:
            return np.zeros(t.shape, dtype=bool)
        return t & (np.asarray(rewards, dtype=np.float64) < best)

    return default
