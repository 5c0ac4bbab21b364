"""The collectors' arguments, checked by their declared bounds before any work.

Examples
--------
>>> check_collect_arguments(5.0, None, 0)
(5, None, 0.0)
"""

from __future__ import annotations

from factored_reco._memory import available_memory, format_bytes
from factored_reco._validation import FIELDS
from factored_reco.exceptions import CapacityError

__all__ = ["check_collect_arguments", "TRANSITION_BYTES", "TransitionBudget"]

#: Memory one transition takes at least while it is collected (its arrays and the data set's).
TRANSITION_BYTES = 160


def check_collect_arguments(n_trajectories, max_steps=None, epsilon=0.0):
    """``(n_trajectories, max_steps, epsilon)`` checked by their declared bounds, before any work.

    ``n_trajectories`` an integer in 0..10^7, ``max_steps`` None or an integer
    in 1..10^7, ``epsilon`` a number in [0, 1]; even one step per trajectory
    must fit in the memory available (:data:`TRANSITION_BYTES` each).

    Raises
    ------
    ParameterError
        A value of the wrong type or out of its range.
    CapacityError
        The trajectories cannot fit in memory.

    Examples
    --------
    >>> check_collect_arguments(5.0, None, 0)
    (5, None, 0.0)
    >>> check_collect_arguments(10**30)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ParameterError: n_trajectories must be an integer in 0..10000000; got int 1000000000000000000000000000000
    """
    n = FIELDS["trajectories"].replace(low=0).check("n_trajectories", n_trajectories)
    if max_steps is not None:
        max_steps = FIELDS["max_steps"].replace(low=1, note="").check("max_steps", max_steps)
    epsilon = FIELDS["epsilon"].check("epsilon", epsilon)
    room = available_memory()
    if room is not None and n * TRANSITION_BYTES > room:
        raise CapacityError(
            f"{n} trajectories need at least {format_bytes(n * TRANSITION_BYTES)} (one step "
            f"each, {TRANSITION_BYTES} bytes a step), but {format_bytes(room)} of memory is "
            "available; collect fewer"
        )
    return n, max_steps, epsilon


class TransitionBudget:
    """The memory a rollout may fill: refuses the step that would take it past what is available.

    Episodes end when they end, so a collection's size is known only as it
    runs; each step's transitions are counted before they are stored, and
    the step that would need more than the memory available at the start
    raises a ``CapacityError`` instead of running the machine out of memory.
    """

    def __init__(self, who: str, bytes_per_transition: int = TRANSITION_BYTES):
        self.who, self.room, self.logged = who, available_memory(), 0
        self.bytes = int(bytes_per_transition)

    def add(self, n: int, step: int) -> None:
        self.logged += int(n)
        need = self.logged * self.bytes
        if self.room is not None and need > self.room:
            raise CapacityError(
                f"{self.who}: {self.logged} transitions after {step + 1} steps would need about "
                f"{format_bytes(need)}, more than the {format_bytes(self.room)} of memory "
                "available; collect fewer trajectories or cap the steps (--max-steps)"
            )
