"""A scalable taxi: a ``width x height`` grid with walls, many locations, optional slips.

:class:`GridTaxi` generalizes gymnasium's ``Taxi-v4`` to any size. The taxi
drives on a grid whose neighbouring cells may be separated by walls; a
passenger waits at one of ``n_locations`` locations (or rides in the taxi) and
wants to go to one of the first ``n_destinations`` locations. The state is
``(y, x, passenger, destination)`` (row 0 at the top), the actions are
``south, north, east, west, pickup, dropoff`` and the rewards are Taxi's: -1 a
step, -10 for a pickup or drop-off in the wrong place, +20 (and the end of the
episode) for the drop-off at the destination; a drop-off at another location
leaves the passenger there. With ``slip > 0`` a move that is not blocked goes
the intended way with probability ``1 - slip`` and slips to either side with
``slip / 2`` (gymnasium's ``is_rainy``, whose ``slip`` is 0.2).

:meth:`GridTaxi.standard` is gymnasium's own map (its R, G, Y, B locations
and walls); its transitions equal gymnasium's ``P`` table exactly.
:meth:`GridTaxi.random` draws seeded walls that keep the grid connected (the
walls lie off a random spanning tree), so every state can deliver its
passenger. Everything is vectorized: :meth:`GridTaxi.step` moves many states
at once, so :class:`~factored_reco.experts.ShortestPathExpert` acts on
millions of states from one BFS per location
(:attr:`GridTaxi.location_distances`) and
:func:`~factored_reco.data.collection.collect_grid_taxi` rolls out thousands of
episodes in parallel without enumerating the state space. For sizes where tables fit,
:meth:`GridTaxi.dynamics` gives a
:class:`~factored_reco.envs.tabular.TabularDynamics`. :meth:`GridTaxi.model`
is the matching :class:`~factored_reco.model.factored_model.FactoredModel` (DBN and the
abstractions ``xy = {y, x}`` and ``xyp = {y, x, passenger}``);
:func:`factored_reco.data.generators.write_grid_taxi` writes it (and optionally
expert data) to disk, and the registered gymnasium environment
``factored_reco/GridTaxi-v0`` rebuilds the domain from the model file's
``env_kwargs`` (:func:`grid_taxi_from_kwargs`).

Examples
--------
>>> taxi = GridTaxi.random(width=8, height=6, n_locations=5, n_destinations=3, seed=1)
>>> taxi.n_states, taxi.model().sizes.tolist()
(864, [6, 8, 6, 3])
>>> big = GridTaxi.random(width=100, height=100, n_locations=39, n_destinations=25, seed=0)
>>> big.n_states
10000000
>>> nxt, reward, done = big.step([[0, 0, 39, 3]], [5])   # drop-off away from a location
>>> nxt.tolist(), reward.tolist(), done.tolist()
([[0, 0, 39, 3]], [-10.0], [False])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from factored_reco._memory import available_memory, format_bytes
from factored_reco._validation import as_rng
from factored_reco.exceptions import CapacityError, ConfigError
from factored_reco.model.factored_model import FactoredModel
from factored_reco.model.space import FactoredSpace

__all__ = [
    "GridTaxi",
    "grid_taxi_from_kwargs",
    "GridTaxiEnv",
    "GRID_TAXI_ID",
    "ACTIONS",
]

#: The gymnasium id registered for :class:`GridTaxiEnv` (``gym.make`` imports this module
#: when given the ``module:id`` form the generated model files use).
GRID_TAXI_ID = "factored_reco/GridTaxi-v0"

#: Action names, Taxi-v4's order.
ACTIONS = ("south", "north", "east", "west", "pickup", "dropoff")
SOUTH, NORTH, EAST, WEST, PICKUP, DROPOFF = range(6)

# (drow, dcol) of the four moves, and the lateral moves of gymnasium's is_rainy:
# south: left=east, right=west; north: left=west, right=east;
# east: left=north, right=south; west: left=south, right=north
_DELTA = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
_LEFT = np.array([EAST, WEST, NORTH, SOUTH])
_RIGHT = np.array([WEST, EAST, SOUTH, NORTH])

# gymnasium's Taxi map: "|" between two cells of a row is a wall
_STANDARD_MAP = (
    "+---------+",
    "|R: | : :G|",
    "| : | : : |",
    "| : : : : |",
    "| | : | : |",
    "|Y| : |B: |",
    "+---------+",
)
_STANDARD_LOCATIONS = ((0, 0), (0, 4), (4, 0), (4, 3))
_STANDARD_NAMES = ("R", "G", "Y", "B")

#: Largest state count :meth:`GridTaxi.dynamics` builds tables for by default.
MAX_TABLE_STATES = 1_000_000


#: Peak memory of generating a layout, per cell (measured: 1.2 GB at 2000 x 2000).
_LAYOUT_BYTES_PER_CELL = 300


@dataclass(frozen=True, eq=False)
class GridTaxi:
    """A taxi domain on a grid with walls (see the module docstring).

    Build one with :meth:`standard` or :meth:`random` (or
    :func:`factored_reco.data.generators.grid_taxi_from_model` from a model file).

    Parameters
    ----------
    width, height : int
        Grid size; cell ``(y, x)`` has row ``y`` (0 at the top) and column ``x``.
    locations : tuple of (row, col)
        Distinct cells where passengers wait; the passenger variable takes
        the values ``0 .. n_locations - 1`` (at that location) and
        ``n_locations`` (in the taxi).
    n_destinations : int
        Destinations are the first ``n_destinations`` locations.
    wall_east : bool array (height, width)
        ``wall_east[y, x]``: a wall between ``(y, x)`` and ``(y, x + 1)``.
    wall_south : bool array (height, width)
        ``wall_south[y, x]``: a wall between ``(y, x)`` and ``(y + 1, x)``.
    slip : float
        Probability that an unblocked move slips sideways (half to each side).
    location_names : tuple of str
    name : str
        Name of the generated model.
    env_kwargs : dict
        Arguments that rebuild this domain through :func:`grid_taxi_from_kwargs`
        (recorded in the model file).
    """

    width: int
    height: int
    locations: tuple
    n_destinations: int
    wall_east: np.ndarray
    wall_south: np.ndarray
    slip: float = 0.0
    location_names: tuple = ()
    name: str = "grid_taxi"
    env_kwargs: dict | None = None

    def __post_init__(self):
        W, H = int(self.width), int(self.height)
        if W < 1 or H < 1:
            raise ConfigError(
                f"width and height must be >= 1; got width={self.width}, height={self.height}"
            )
        locs = tuple((int(r), int(c)) for r, c in self.locations)
        if len(locs) < 2:
            raise ConfigError(
                f"n_locations must be >= 2 (a passenger needs somewhere to go); got {len(locs)}"
            )
        for r, c in locs:
            if not (0 <= r < H and 0 <= c < W):
                raise ConfigError(f"location ({r}, {c}) lies outside the {W}x{H} grid")
        if len(set(locs)) != len(locs):
            raise ConfigError(f"locations must be distinct cells; got {list(locs)}")
        if not 1 <= int(self.n_destinations) <= len(locs):
            raise ConfigError(
                f"n_destinations must be in 1..n_locations ({len(locs)}); got {self.n_destinations}"
            )
        if not 0.0 <= float(self.slip) < 1.0:
            raise ConfigError(f"slip must satisfy 0 <= slip < 1; got {self.slip}")
        for nm in ("wall_east", "wall_south"):
            arr = np.asarray(getattr(self, nm), dtype=bool)
            if arr.shape != (H, W):
                raise ConfigError(
                    f"{nm} must have shape (height, width) = ({H}, {W}); got {arr.shape}"
                )
            arr = arr.copy()
            arr.flags.writeable = False
            object.__setattr__(self, nm, arr)
        names = tuple(self.location_names) or tuple(f"L{i}" for i in range(len(locs)))
        if len(names) != len(locs) or len(set(names)) != len(names) or "taxi" in names:
            raise ConfigError(
                f"location_names must be {len(locs)} distinct names other than 'taxi'; got {list(names)}"
            )
        object.__setattr__(self, "width", W)
        object.__setattr__(self, "height", H)
        object.__setattr__(self, "locations", locs)
        object.__setattr__(self, "n_destinations", int(self.n_destinations))
        object.__setattr__(self, "slip", float(self.slip))
        object.__setattr__(self, "location_names", names)

    # ------------------------------------------------------------ layouts
    @classmethod
    def standard(cls, slip: float = 0.0) -> GridTaxi:
        """gymnasium's 5x5 Taxi map with locations R, G, Y, B (``slip=0.2`` is ``is_rainy``).

        Examples
        --------
        >>> t = GridTaxi.standard()
        >>> t.n_states, int(t.wall_east.sum())
        (500, 11)
        """
        desc = np.array([list(row) for row in _STANDARD_MAP])
        wall_east = desc[1:6, 2:12:2] != ":"  # includes the border column (always a wall)
        return cls(
            width=5,
            height=5,
            locations=_STANDARD_LOCATIONS,
            n_destinations=4,
            wall_east=wall_east,
            wall_south=np.zeros((5, 5), dtype=bool),
            slip=slip,
            location_names=_STANDARD_NAMES,
            name="grid_taxi_standard" if slip == 0 else "grid_taxi_standard_slip",
            env_kwargs={"layout": "standard", "slip": float(slip)},
        )

    @classmethod
    def random(
        cls,
        width: int,
        height: int,
        n_locations: int = 4,
        n_destinations: int | None = None,
        *,
        wall_density: float = 0.3,
        slip: float = 0.0,
        seed: int = 0,
        name: str | None = None,
    ) -> GridTaxi:
        """A random layout: walls on ``wall_density`` of the edges off a random spanning tree.

        The spanning tree keeps every cell reachable from every other, so the
        expert can always deliver. Same arguments, same layout.

        Parameters
        ----------
        width, height : int
        n_locations : int
            Passenger locations (distinct random cells), at least 2.
        n_destinations : int, optional
            The first ``n_destinations`` locations are destinations (default: all).
        wall_density : float
            Fraction of the non-tree edges between neighbouring cells that get a wall.
        slip : float
            Probability of slipping sideways on a move (0: deterministic).
        seed : int
        name : str, optional
            Model name (default ``grid_taxi_{width}x{height}_{n_locations}_{n_destinations}``).
        """
        import scipy.sparse as sp
        from scipy.sparse.csgraph import minimum_spanning_tree

        W, H = int(width), int(height)
        n_dest = n_locations if n_destinations is None else n_destinations
        if not 0.0 <= wall_density <= 1.0:
            raise ConfigError(f"wall_density must be in [0, 1]; got {wall_density}")
        if not 2 <= n_locations <= W * H:
            raise ConfigError(
                f"n_locations must be in 2..width*height ({W * H}); got {n_locations}"
            )
        need, room = W * H * _LAYOUT_BYTES_PER_CELL, available_memory()
        if room is not None and need > room:
            raise CapacityError(
                f"a {W} x {H} grid-taxi layout needs about {format_bytes(need)} to generate "
                f"({_LAYOUT_BYTES_PER_CELL} bytes a cell), but {format_bytes(room)} of memory is "
                "available; choose a smaller grid"
            )
        rng = np.random.default_rng(seed)
        cells = np.arange(W * H).reshape(H, W)
        # undirected edges: horizontal (cell, east neighbour), then vertical (cell, south neighbour)
        eh = np.stack([cells[:, :-1].ravel(), cells[:, 1:].ravel()], axis=1)
        ev = np.stack([cells[:-1, :].ravel(), cells[1:, :].ravel()], axis=1)
        edges = np.concatenate([eh, ev])
        weight = rng.random(len(edges)) + 1.0  # > 0, so every edge is stored
        g = sp.csr_matrix((weight, (edges[:, 0], edges[:, 1])), shape=(W * H, W * H))
        tree = minimum_spanning_tree(g).tocoo()
        key = np.minimum(tree.row, tree.col).astype(np.int64) * (W * H) + np.maximum(
            tree.row, tree.col
        )
        edge_key = edges[:, 0].astype(np.int64) * (W * H) + edges[:, 1]
        wall = ~np.isin(edge_key, key) & (rng.random(len(edges)) < wall_density)
        wall_east = np.ones((H, W), dtype=bool)  # the border column counts as a wall
        wall_east[:, :-1] = wall[: len(eh)].reshape(H, W - 1)
        wall_south = np.ones((H, W), dtype=bool)
        wall_south[:-1, :] = wall[len(eh) :].reshape(H - 1, W)
        loc_cells = rng.choice(W * H, size=n_locations, replace=False)
        locations = tuple((int(c // W), int(c % W)) for c in loc_cells)
        kwargs = {
            "width": W,
            "height": H,
            "n_locations": int(n_locations),
            "n_destinations": int(n_dest),
            "wall_density": float(wall_density),
            "slip": float(slip),
            "seed": int(seed),
        }
        return cls(
            width=W,
            height=H,
            locations=locations,
            n_destinations=n_dest,
            wall_east=wall_east,
            wall_south=wall_south,
            slip=slip,
            name=name or f"grid_taxi_{W}x{H}_{n_locations}_{n_dest}" + ("_slip" if slip else ""),
            env_kwargs=kwargs,
        )

    # ------------------------------------------------------------ sizes
    @property
    def n_cells(self) -> int:
        return self.width * self.height

    @property
    def n_locations(self) -> int:
        return len(self.locations)

    @property
    def in_taxi(self) -> int:
        """The passenger value meaning "in the taxi" (``n_locations``)."""
        return len(self.locations)

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        """Domain sizes of ``(y, x, passenger, destination)``."""
        return (self.height, self.width, self.n_locations + 1, self.n_destinations)

    @property
    def n_states(self) -> int:
        return math.prod(self.sizes)

    @property
    def n_outcomes(self) -> int:
        """Outcomes per (state, action): 3 with slips (intended, left, right), else 1."""
        return 3 if self.slip > 0 else 1

    @cached_property
    def space(self) -> FactoredSpace:
        return FactoredSpace(self.sizes)

    @cached_property
    def location_cells(self) -> np.ndarray:
        """Flat cell id (``y * width + x``) of every location."""
        return np.array([r * self.width + c for r, c in self.locations], dtype=np.int64)

    @cached_property
    def location_at_cell(self) -> np.ndarray:
        """Location index of every cell, -1 where there is none."""
        out = np.full(self.n_cells, -1, dtype=np.int64)
        out[self.location_cells] = np.arange(self.n_locations)
        return out

    @cached_property
    def blocked(self) -> np.ndarray:
        """``blocked[a, cell]``: move ``a`` (0..3) hits the border or a wall."""
        H, W = self.height, self.width
        y, x = np.divmod(np.arange(self.n_cells), W)
        we, ws = self.wall_east.ravel(), self.wall_south.ravel()
        b = np.empty((4, self.n_cells), dtype=bool)
        b[SOUTH] = (y == H - 1) | ws
        b[NORTH] = (y == 0) | ws[np.maximum(y - 1, 0) * W + x]
        b[EAST] = (x == W - 1) | we
        b[WEST] = (x == 0) | we[y * W + np.maximum(x - 1, 0)]
        b.flags.writeable = False
        return b

    @cached_property
    def next_cell(self) -> np.ndarray:
        """``next_cell[a, cell]``: where move ``a`` leads (the same cell when blocked)."""
        cells = np.arange(self.n_cells)
        step = _DELTA[:, 0] * self.width + _DELTA[:, 1]
        out = np.where(self.blocked, cells[None, :], cells[None, :] + step[:, None])
        out.flags.writeable = False
        return out

    # ------------------------------------------------------------ dynamics
    def outcomes(self, states, actions):
        """Every outcome of taking ``actions`` in ``states``, vectorized.

        Parameters
        ----------
        states : int array (n, 4)
            ``(y, x, passenger, destination)`` value indices.
        actions : int array (n,)

        Returns
        -------
        probs : float64 (n, K)
            Outcome probabilities (``K = n_outcomes``; the outcomes of pickup and
            drop-off beyond the first have probability 0, as in
            :class:`~factored_reco.envs.tabular.TabularDynamics`).
        next_states : int64 (n, K, 4)
        rewards : float64 (n, K)
        terminated : bool (n, K)
        """
        s = np.asarray(states, dtype=np.int64)
        if s.ndim == 1:
            s = s[None, :]
        a = np.broadcast_to(np.asarray(actions, dtype=np.int64), s.shape[:1])
        W, P, K = self.width, self.in_taxi, self.n_outcomes
        cell = s[:, 0] * W + s[:, 1]
        p, d = s[:, 2], s[:, 3]
        is_move = a < 4
        am = np.where(is_move, a, 0)
        nc = self.next_cell
        # moves: the intended cell, and the lateral cells of a slip (only when the
        # intended move is not blocked; otherwise every outcome stays put)
        cells = np.empty((len(s), K), dtype=np.int64)
        cells[:, 0] = np.where(is_move, nc[am, cell], cell)
        if K == 3:
            free = is_move & ~self.blocked[am, cell]
            cells[:, 1] = np.where(free, nc[_LEFT[am], cell], cells[:, 0])
            cells[:, 2] = np.where(free, nc[_RIGHT[am], cell], cells[:, 0])
        # pickup: the passenger's location -> in the taxi
        at_pass = (p < P) & (cell == self.location_cells[np.minimum(p, P - 1)])
        # dropoff: at the destination (success), at another location (left there)
        riding = p == P
        at_dest = riding & (cell == self.location_cells[d])
        here = self.location_at_cell[cell]
        left_at_loc = riding & (here >= 0) & ~at_dest
        p2 = p.copy()
        p2[(a == PICKUP) & at_pass] = P
        drop_dest = (a == DROPOFF) & at_dest
        drop_loc = (a == DROPOFF) & left_at_loc
        p2[drop_dest] = d[drop_dest]
        p2[drop_loc] = here[drop_loc]
        reward = np.full(len(s), -1.0)
        reward[(a == PICKUP) & ~at_pass] = -10.0
        reward[(a == DROPOFF) & ~at_dest & ~left_at_loc] = -10.0
        reward[drop_dest] = 20.0
        probs = np.zeros((len(s), K))
        if K == 1:
            probs[:, 0] = 1.0
        else:
            intended = 1.0 - self.slip
            lateral = (1.0 - intended) / 2.0  # gymnasium's arithmetic, bit for bit
            probs[:, 0] = np.where(is_move, intended, 1.0)
            probs[:, 1] = probs[:, 2] = np.where(is_move, lateral, 0.0)
        nxt = np.empty((len(s), K, 4), dtype=np.int64)
        nxt[:, :, 0], nxt[:, :, 1] = np.divmod(cells, W)
        nxt[:, :, 2] = p2[:, None]
        nxt[:, :, 3] = d[:, None]
        return (
            probs,
            nxt,
            np.repeat(reward[:, None], K, axis=1),
            np.repeat(drop_dest[:, None], K, axis=1),
        )

    def step(self, states, actions, rng: int | np.random.Generator | None = None):
        """Step many states at once: ``(next_states (n, 4), rewards (n,), terminated (n,))``."""
        probs, nxt, rew, term = self.outcomes(states, actions)
        n = len(probs)
        if self.n_outcomes == 1:
            k = np.zeros(n, dtype=np.int64)
        else:
            if rng is None:
                raise ConfigError("a slippery GridTaxi needs rng (a seed or Generator) to step")
            u = as_rng(rng).random(n)[:, None]
            k = np.minimum((u >= np.cumsum(probs, axis=1)).sum(axis=1), self.n_outcomes - 1)
        rows = np.arange(n)
        return nxt[rows, k], rew[rows, k], term[rows, k]

    def sample_initial(self, n: int, rng: int | np.random.Generator | None = None) -> np.ndarray:
        """``n`` start states like Taxi's reset: any cell, passenger at a location other than the destination."""
        rng = as_rng(rng)
        cell = rng.integers(0, self.n_cells, size=n)
        d = rng.integers(0, self.n_destinations, size=n)
        p = rng.integers(0, self.n_locations - 1, size=n)
        p += p >= d
        return np.stack([cell // self.width, cell % self.width, p, d], axis=1)

    def initial_distribution(self) -> np.ndarray:
        """The reset distribution over flat state ids (enumerates the states)."""
        s = self.space.all_states()
        ok = (s[:, 2] < self.in_taxi) & (s[:, 2] != s[:, 3])
        return ok / ok.sum()

    def dynamics(self, max_states: int = MAX_TABLE_STATES):
        """The full tables as :class:`~factored_reco.envs.tabular.TabularDynamics`.

        Raises
        ------
        ConfigError
            More than ``max_states`` states (the tables take about 450 bytes a state).
        """
        from factored_reco.envs.tabular import TabularDynamics

        if self.n_states > max_states:
            raise ConfigError(
                f"{self.name} has {self.n_states} states; dynamics() builds tables up to max_states={max_states} "
                "(pass a larger max_states, or use step()/outcomes() which need no tables)"
            )
        S, A, K = self.n_states, len(ACTIONS), self.n_outcomes
        states = np.repeat(self.space.all_states(), A, axis=0)
        actions = np.tile(np.arange(A), S)
        probs, nxt, rew, term = self.outcomes(states, actions)
        return TabularDynamics(
            probs=probs.reshape(S, A, K),
            next_states=self.space.encode(nxt, check_input=False).reshape(S, A, K),
            rewards=rew.reshape(S, A, K),
            terminated=term.reshape(S, A, K),
            initial=self.initial_distribution(),
        )

    @cached_property
    def location_distances(self) -> np.ndarray:
        """``dist[l, cell]``: fewest moves between location ``l`` and every cell (int32)."""
        import scipy.sparse as sp
        from scipy.sparse.csgraph import shortest_path

        cells = np.arange(self.n_cells)
        src = np.repeat(cells, 4)
        dst = self.next_cell.T.ravel()
        keep = src != dst
        g = sp.csr_matrix(
            (np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(self.n_cells,) * 2
        )
        # walls block both ways, so distances from a location equal distances to it
        d = shortest_path(g, method="D", unweighted=True, indices=self.location_cells)
        out = np.where(np.isfinite(d), d, -1).astype(np.int32)
        out.flags.writeable = False
        return out

    @property
    def default_max_steps(self) -> int:
        """Episode cap: 200, or four times the longest delivery when that is longer."""
        longest = int(self.location_distances.max())
        return max(200, 4 * (2 * longest + 2))

    # ------------------------------------------------------------ model
    def to_dict(self) -> dict:
        """The model file structure (see :meth:`model`)."""
        vertical = bool(self.wall_south[:-1].any())
        horizontal = bool(self.wall_east[:, :-1].any())
        dbn_action: dict = {}
        if self.slip > 0:
            for a in ACTIONS[:4]:
                dbn_action[a] = {"y": ["y", "x"], "x": ["y", "x"]}
        else:
            if vertical:
                dbn_action["south"] = {"y": ["y", "x"]}
                dbn_action["north"] = {"y": ["y", "x"]}
            if horizontal:
                dbn_action["east"] = {"x": ["y", "x"]}
                dbn_action["west"] = {"x": ["y", "x"]}
        dbn_action["pickup"] = {"passenger": ["y", "x", "passenger"]}
        dbn_action["dropoff"] = {"passenger": ["y", "x", "passenger"]}
        all_vars = ["y", "x", "passenger", "destination"]
        kwargs = dict(self.env_kwargs) if self.env_kwargs else {}
        model = {
            "name": self.name,
            "description": (
                f"grid taxi {self.width}x{self.height}, {self.n_locations} locations, "
                f"{self.n_destinations} destinations, slip {self.slip}"
            ),
            "grid": ["y", "x"],
        }
        if kwargs:
            model["env"] = f"{__name__}:{GRID_TAXI_ID}"
            model["env_kwargs"] = kwargs
        return {
            "model": model,
            "variables": {
                "y": {"size": self.height},
                "x": {"size": self.width},
                "passenger": {"values": list(self.location_names) + ["taxi"]},
                "destination": {"values": list(self.location_names[: self.n_destinations])},
            },
            "actions": {"names": list(ACTIONS)},
            "failure": {},  # no step is a failure: the one end is the delivery
            "dbn": {
                "reward": all_vars,
                "terminal": all_vars,
                "default": {v: [v] for v in all_vars},
                "action": dbn_action,
            },
            "abstractions": {"xy": ["y", "x"], "xyp": ["y", "x", "passenger"]},
        }

    def model(self) -> FactoredModel:
        """The generated :class:`~factored_reco.model.factored_model.FactoredModel` (cached).

        Examples
        --------
        >>> m = GridTaxi.standard().model()
        >>> m.abstractions["xyp"], m.dbn.parents("x", "east")
        (('y', 'x', 'passenger'), ('y', 'x'))
        """
        cached = self.__dict__.get("_model")
        if cached is None:
            cached = FactoredModel.from_dict(self.to_dict(), source=f"<{self.name}>")
            self.__dict__["_model"] = cached
        return cached

    def __repr__(self) -> str:
        return (
            f"GridTaxi({self.width}x{self.height}, locations={self.n_locations}, "
            f"destinations={self.n_destinations}, slip={self.slip}, states={self.n_states})"
        )


def grid_taxi_from_kwargs(layout: str = "random", **kwargs) -> GridTaxi:
    """Rebuild a domain from the ``env_kwargs`` of its model file.

    ``layout="standard"`` takes ``slip``; ``layout="random"`` takes the
    arguments of :meth:`GridTaxi.random`.
    """
    if layout == "standard":
        return GridTaxi.standard(slip=float(kwargs.get("slip", 0.0)))
    if layout != "random":
        raise ConfigError(f"layout must be 'standard' or 'random'; got {layout!r}")
    return GridTaxi.random(**kwargs)


# ---------------------------------------------------------------------------
# gymnasium environment (for tools that take a gymnasium id, e.g. `collect`)
# ---------------------------------------------------------------------------

import gymnasium as gym  # noqa: E402  (kept beside the class that needs it)


class GridTaxiEnv(gym.Env):
    """:class:`GridTaxi` as a gymnasium toy-text environment (``Discrete`` state ids).

    ``P`` and ``initial_state_distrib`` are built on first access, for sizes
    up to :data:`MAX_TABLE_STATES`; ``reset``/``step`` work at any size.

    Parameters
    ----------
    layout : {"random", "standard"}
    **kwargs
        Arguments of :meth:`GridTaxi.random` (or ``slip`` for ``"standard"``).
    """

    metadata = {"render_modes": []}

    def __init__(self, layout: str = "random", **kwargs):
        self.taxi = grid_taxi_from_kwargs(layout, **kwargs)
        self.observation_space = gym.spaces.Discrete(self.taxi.n_states)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.s = 0

    @cached_property
    def _dynamics(self):
        return self.taxi.dynamics()

    @property
    def P(self) -> dict:
        """gymnasium's ``P[s][a] = [(p, s', r, terminated), ...]``."""
        dyn = self._dynamics
        S, A, K = dyn.probs.shape
        out = {}
        probs, nxt, rew, term = (
            dyn.probs.tolist(),
            dyn.next_states.tolist(),
            dyn.rewards.tolist(),
            dyn.terminated.tolist(),
        )
        for s in range(S):
            out[s] = {
                a: [
                    (probs[s][a][k], nxt[s][a][k], rew[s][a][k], term[s][a][k])
                    for k in range(K)
                    if probs[s][a][k] > 0
                ]
                for a in range(A)
            }
        return out

    @property
    def initial_state_distrib(self) -> np.ndarray:
        return self._dynamics.initial

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = int(
            self.taxi.space.encode(self.taxi.sample_initial(1, self.np_random), check_input=False)[
                0
            ]
        )
        return self.s, {"prob": 1.0}

    def step(self, action):
        s = self.taxi.space.decode(np.array([self.s]), check_input=False)
        s2, r, term = self.taxi.step(s, np.array([int(action)]), self.np_random)
        self.s = int(self.taxi.space.encode(s2, check_input=False)[0])
        return self.s, float(r[0]), bool(term[0]), False, {}


if GRID_TAXI_ID not in gym.registry:
    gym.register(id=GRID_TAXI_ID, entry_point=f"{__name__}:GridTaxiEnv")
