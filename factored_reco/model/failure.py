"""What a failure is: the ``[failure]`` table of a model file, and the default rule.

A *failure* is an event of a step that the user does not want: an episode
end (a hole, a loss, a crash) or a step that does not end the episode (a
cliff that costs -100 and teleports the agent to the start). The model file
declares it with an optional ``[failure]`` table whose rules combine with
"or" (:class:`FailureRule`):

- ``reward_below = R``: a step whose reward is below ``R`` is a failure,
  whether or not the episode ends;
- ``end_reward_below = R``: an episode end (terminated, not truncated) whose
  reward is below ``R``;
- ``every_end = true``: every termination is a failure.

An empty ``[failure]`` table declares that no step is a failure. Without the
table, the *default rule* applies (:func:`default_failures`): an end whose
reward is below the best end's in the data. A data set's ``failed`` column
overrides both (:func:`factored_reco.data.failures.failure_steps`, the one
definition every part of the toolkit uses).

Examples
--------
>>> import numpy as np
>>> rule = FailureRule(reward_below=-50.0)
>>> rule.flags(np.array([-1.0, -100.0, 10.0]), np.array([False, False, True])).tolist()
[False, True, False]
>>> FailureRule(end_reward_below=0.0).flags(np.array([-1.0, 0.0, -1.0]),
...                                         np.array([True, True, False])).tolist()
[True, False, False]
>>> print(FailureRule(reward_below=-50.0, every_end=True).describe())
a step whose reward is below -50, or every episode end
>>> default_failures(np.array([1.0, 0.0, -1.0]), np.array([True, True, False])).tolist()
[False, True, False]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from factored_reco.exceptions import ParameterError

__all__ = ["FailureRule", "default_failures", "DEFAULT_RULE_TEXT", "FAILURE_KEYS"]

#: Keys of the ``[failure]`` table.
FAILURE_KEYS = ("reward_below", "end_reward_below", "every_end")

#: The default rule in words (no ``[failure]`` table, no ``failed`` column).
DEFAULT_RULE_TEXT = "an episode end whose reward is below the best end's in the data (default)"


@dataclass(frozen=True)
class FailureRule:
    """The declared failures of a model (``[failure]``); rules combine with "or".

    Parameters
    ----------
    reward_below : float or None
        A step whose reward is below this is a failure (the episode may go on).
    end_reward_below : float or None
        An episode end (``terminated``) whose reward is below this is a failure.
    every_end : bool
        Every termination is a failure.

    Notes
    -----
    A rule with nothing set declares that no step is a failure. Truncation
    (an episode cut by a time limit) is never an end here: ``terminated`` is
    the environment's own end of the task.
    """

    reward_below: float | None = None
    end_reward_below: float | None = None
    every_end: bool = False

    def __post_init__(self):
        for name in ("reward_below", "end_reward_below"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                raise ParameterError(
                    f"{name} must be a finite number or None; got {type(v).__name__} {v!r}"
                )
            if not math.isfinite(float(v)):
                raise ParameterError(f"{name} must be a finite number or None; got {v!r}")
            object.__setattr__(self, name, float(v))
        if not isinstance(self.every_end, (bool, np.bool_)):
            raise ParameterError(
                f"every_end must be True or False; got {type(self.every_end).__name__} "
                f"{self.every_end!r}"
            )
        object.__setattr__(self, "every_end", bool(self.every_end))

    @property
    def fires_on_steps(self) -> bool:
        """Whether a step that does not end the episode can be a failure (``reward_below``)."""
        return self.reward_below is not None

    @property
    def is_empty(self) -> bool:
        """No rule set: no step is a failure."""
        return self.reward_below is None and self.end_reward_below is None and not self.every_end

    @property
    def needs_rewards(self) -> bool:
        """The rule reads rewards (``reward_below`` or ``end_reward_below``)."""
        return self.reward_below is not None or self.end_reward_below is not None

    @property
    def needs_ends(self) -> bool:
        """The rule reads the ``terminated`` flags (``end_reward_below`` or ``every_end``)."""
        return self.end_reward_below is not None or self.every_end

    def flags(self, rewards, terminated) -> np.ndarray:
        """Which steps are failures, from their rewards and end flags (either may be None).

        A rule that needs a column the data lacks cannot fire: without rewards
        neither reward threshold applies, without ``terminated`` no end rule does.
        Works elementwise on arrays of any shape (e.g. a transition table).
        """
        r = None if rewards is None else np.asarray(rewards, dtype=np.float64)
        t = None if terminated is None else np.asarray(terminated, dtype=bool)
        shape = r.shape if r is not None else t.shape if t is not None else (0,)
        out = np.zeros(shape, dtype=bool)
        if r is not None and self.reward_below is not None:
            out |= r < self.reward_below
        if t is not None:
            if self.every_end:
                out |= t
            if r is not None and self.end_reward_below is not None:
                out |= t & (r < self.end_reward_below)
        return out

    def describe(self) -> str:
        """The rule in words, for reports and summaries."""
        parts = []
        if self.reward_below is not None:
            parts.append(f"a step whose reward is below {self.reward_below:g}")
        if self.end_reward_below is not None:
            parts.append(f"an episode end whose reward is below {self.end_reward_below:g}")
        if self.every_end:
            parts.append("every episode end")
        return ", or ".join(parts) if parts else "no step (the model declares no failure)"

    def to_dict(self) -> dict:
        """The ``[failure]`` table of the model file."""
        out: dict = {}
        if self.reward_below is not None:
            out["reward_below"] = float(self.reward_below)
        if self.end_reward_below is not None:
            out["end_reward_below"] = float(self.end_reward_below)
        if self.every_end:
            out["every_end"] = True
        return out

    @classmethod
    def from_table(cls, table: dict) -> FailureRule:
        """From a checked ``[failure]`` table (:func:`factored_reco.model.schema.validate` checks it)."""
        return cls(
            reward_below=None if "reward_below" not in table else float(table["reward_below"]),
            end_reward_below=None
            if "end_reward_below" not in table
            else float(table["end_reward_below"]),
            every_end=bool(table.get("every_end", False)),
        )


def default_failures(rewards, terminated, best_end: float | None = None) -> np.ndarray:
    """The default rule: an end whose reward is below the best end's.

    ``best_end`` is the reward of the best end of the reference data (default:
    of these rewards and ends themselves). Without rewards every end counts;
    without ``terminated`` no step does.

    >>> default_failures(np.array([5.0, 20.0]), np.array([True, True]), best_end=20.0).tolist()
    [True, False]
    >>> default_failures(None, np.array([True, False])).tolist()
    [True, False]
    """
    if terminated is None:
        n = 0 if rewards is None else len(np.asarray(rewards))
        return np.zeros(n, dtype=bool)
    ends = np.asarray(terminated, dtype=bool)
    if rewards is None:
        return ends.copy()
    r = np.asarray(rewards, dtype=np.float64)
    if best_end is None:
        if not ends.any():
            return np.zeros(ends.shape, dtype=bool)
        best_end = float(r[ends].max())
    if best_end is None or math.isnan(best_end):
        return np.zeros(ends.shape, dtype=bool)
    return ends & (r < best_end)
