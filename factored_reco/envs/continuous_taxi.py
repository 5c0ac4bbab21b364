"""Continuous Taxi: gymnasium's Taxi map driven by a point with inertia.

The 5 x 5 map of gymnasium's ``Taxi-v4`` (the paper's tabular domain), with
its walls and its four stands R, G, Y and B, becomes a continuous arena of
``cell`` units per cell (default 20: a 100 x 100 arena, walls 4 thick). The taxi carries its
passenger and must drive to the destination stand; the state is
``(x, y, dx, dy, dest_x, dest_y)``. The dynamics are the navigation task's
(:func:`~factored_reco.envs.navigation.navigation_step`): the actions
``north, south, west, east`` add an acceleration of 2 in their direction and
the displacement decays by half each step, so ``|dx|, |dy| < 4``. A step
costs 1; reaching the destination (the move passes within 2 of the stand)
gives +100, hitting one of the map's walls or the border gives -100, and both
end the episode; the 100-step limit gives -100.

Where episodes start is the point of the task: demonstrations start on the
destination's half of the map (``start="goal_half_y"``: R and G are in the
north half, ``y > 50``, Y and B in the south half), so no demonstration for
R ever leaves B's bay and no demonstration for Y ever drives round the
northern wall. Test episodes start anywhere (``reset(options={"start":
"anywhere"})``), and half of them start where no demonstration for their
destination went.

Importing :mod:`factored_reco.envs` registers the environment as
``factored_reco/ContinuousTaxi-v0`` (``models/continuous_taxi.toml``);
:class:`~factored_reco.experts.ContinuousTaxiExpert` drives it.

Examples
--------
>>> layout = taxi_layout()
>>> layout.width, layout.goals               # R, G, Y, B as in Taxi-v4
(100.0, ((10.0, 90.0), (90.0, 90.0), (10.0, 10.0), (70.0, 10.0)))
>>> layout.walls                             # the map's three walls, 4 units thick
((38.0, 60.0, 42.0, 100.0), (18.0, 0.0, 22.0, 40.0), (58.0, 0.0, 62.0, 40.0))
>>> import gymnasium as gym
>>> import factored_reco.envs
>>> env = gym.make(CONTINUOUS_TAXI_ID)
>>> obs, _ = env.reset(seed=0)
>>> obs.shape, env.spec.max_episode_steps, bool(obs[1] < 50) == bool(obs[5] < 50)
((6,), 100, True)
"""

from __future__ import annotations

from factored_reco.envs.navigation import NavigationEnv, NavigationLayout, NavigationParams

__all__ = [
    "CONTINUOUS_TAXI_ID",
    "STANDS",
    "taxi_layout",
    "taxi_params",
    "ContinuousTaxiEnv",
]

#: The gymnasium id registered by :mod:`factored_reco.envs`.
CONTINUOUS_TAXI_ID = "factored_reco/ContinuousTaxi-v0"
#: The stands, in the order of gymnasium's Taxi (``locs``).
STANDS = ("R", "G", "Y", "B")


def taxi_layout(cell: float = 20.0, wall: float = 4.0, goal_radius: float = 2.0):
    """The arena of gymnasium's Taxi map: its walls as bars ``wall`` thick, its stands as goals.

    The map is read from ``gymnasium.envs.toy_text.taxi.MAP``: a ``|``
    between two cells of a row is a wall on their shared edge (consecutive
    rows merge into one bar); the letters are the stands.

    Parameters
    ----------
    cell : float
        Side of a map cell.
    wall : float
        Thickness of a wall.
    goal_radius : float
        A move that passes within this distance of the destination reaches it.

    Returns
    -------
    NavigationLayout
    """
    from gymnasium.envs.toy_text.taxi import MAP

    rows = [line[1:-1] for line in MAP[1:-1]]
    n_rows, n_cols = len(rows), (len(rows[0]) + 1) // 2
    runs: dict[int, list[list[int]]] = {}
    for r, line in enumerate(rows):
        for j in range(n_cols - 1):
            if line[2 * j + 1] == "|":
                xs = runs.setdefault(j + 1, [])
                if xs and xs[-1][1] == r:
                    xs[-1][1] = r + 1
                else:
                    xs.append([r, r + 1])
    walls = []
    half = wall / 2.0
    for x_edge, spans in runs.items():
        for r0, r1 in spans:
            x = x_edge * cell
            walls.append((x - half, (n_rows - r1) * cell, x + half, (n_rows - r0) * cell))
    found = {}
    for r, line in enumerate(rows):
        for j in range(n_cols):
            ch = line[2 * j]
            if ch in STANDS:
                found[ch] = ((j + 0.5) * cell, (n_rows - 1 - r + 0.5) * cell)
    return NavigationLayout(
        width=n_cols * cell,
        height=n_rows * cell,
        walls=tuple(walls),
        goals=tuple(found[s] for s in STANDS),
        goal_radius=goal_radius,
    )


def taxi_params(**changes) -> NavigationParams:
    """The task's dynamics and rewards: the navigation task's, on :func:`taxi_layout`."""
    changes.setdefault("layout", taxi_layout())
    return NavigationParams(**changes)


class ContinuousTaxiEnv(NavigationEnv):
    """Continuous Taxi as a gymnasium environment (see the module notes).

    Parameters
    ----------
    params : NavigationParams, optional
        Default :func:`taxi_params`.
    start : {"goal_half_y", "goal_half", "anywhere"}
        Start distribution of :meth:`reset` (see
        :func:`~factored_reco.envs.navigation.sample_starts`);
        ``reset(options={"start": ...})`` overrides it for one episode,
        ``options={"state": s}`` starts from ``s``.
    render_mode : None
    """

    def __init__(
        self, params: NavigationParams | None = None, start: str = "goal_half_y", render_mode=None
    ):
        super().__init__(params if params is not None else taxi_params(), start, render_mode)
