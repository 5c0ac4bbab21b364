"""Grid pictures of a consistency report: the paper's Figures 2 and 3.

For a model that declares two discrete variables as grid axes
(``[model] grid = [row, column]``), :func:`plot_coverage` colours every cell
of the grid by ``S_D`` (in the data), ``S_P`` (recoverable) or neither, for one
assignment of the other variables (the *context*), with the recovery action
of each recoverable cell; :func:`plot_relevant_actions` draws, per cell, the
recovery-relevant actions the abstract data offers there.

Nothing here knows any domain's action names: each action's arrow is its mean
displacement on the grid axes in the data; actions that do not move the grid
variables (taxi's pickup and dropoff) are drawn as markers. matplotlib is
imported lazily and only its Agg canvas is used, so no display is needed and
the global pyplot state is left alone.

Examples
--------
>>> from factored_reco.data.collection import collect
>>> from factored_reco.consistency import check_consistency
>>> report = check_consistency("taxi", collect("taxi", 20, seed=0), warn=False)
>>> d = action_displacements(report.model, report.data)
>>> d[report.model.action_index("east")].round(2).tolist()          # (row, column)
[0.0, 1.0]
>>> fig = plot_relevant_actions(report, abstractions=["y", "xy"])
>>> len(fig.axes) >= 2
True
"""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

import numpy as np

from factored_reco._io import atomic_write
from factored_reco.exceptions import ConfigError

__all__ = [
    "require_grid",
    "parse_context",
    "default_context",
    "action_displacements",
    "coverage_grid",
    "relevant_action_grid",
    "plot_coverage",
    "plot_relevant_actions",
    "write_figures",
    "FIGURE_NAMES",
]

#: File names written by :func:`write_figures`.
FIGURE_NAMES = ("consistency_coverage.png", "consistency_relevant_actions.png")

#: Colours of the coverage classes: not recoverable (request), ``S_D``, ``S_P``.
COVERAGE_COLOURS = ("#e6e6e6", "#43a047", "#e53935")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
_STILL = 0.1  # mean displacement below which an action "does not move" the grid


def require_grid(model) -> tuple[int, int]:
    """State-vector positions ``(row, column)`` of the model's grid axes.

    Raises
    ------
    ConfigError
        The model declares no ``[model] grid``.
    """
    if not model.grid:
        discrete = [v.name for v in model.variables if v.is_discrete]
        raise ConfigError(
            f"{model.source}: plots need [model] grid = [row, column], two discrete variables drawn as "
            f"the grid axes (discrete variables: {', '.join(discrete)})"
        )
    return model.variable_index(model.grid[0]), model.variable_index(model.grid[1])


def _others(model) -> list[int]:
    r, c = require_grid(model)
    return [i for i in range(model.n_variables) if i not in (r, c)]


def parse_context(model, text: str | None) -> dict[str, int]:
    """Parse ``"passenger=R,destination=G"`` into value indices of the non-grid variables.

    Values are labels (or indices). Variables left out are filled by
    :func:`default_context`.

    Raises
    ------
    ConfigError
        Malformed text, a grid axis, an unknown variable or an unknown value.

    Examples
    --------
    >>> from factored_reco import load_model
    >>> parse_context(load_model("taxi"), "passenger=R, destination=G")
    {'passenger': 0, 'destination': 1}
    >>> parse_context(load_model("taxi"), "destination=Q")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --context: destination=Q: unknown value 'Q' (values: R, G, Y, B)
    """
    others = [model.variable_names[i] for i in _others(model)]
    out: dict[str, int] = {}
    if not text or not text.strip():
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ConfigError(
                f"--context: {item!r} is not NAME=VALUE (e.g. {others[0] if others else 'v'}=...)"
            )
        name, value = (p.strip() for p in item.split("=", 1))
        if name in model.grid:
            raise ConfigError(
                f"--context: {name!r} is a grid axis; the context assigns the other variables "
                f"({', '.join(others) or 'none'})"
            )
        if name not in others:
            raise ConfigError(
                f"--context: unknown variable {name!r} (variables besides the grid: {', '.join(others) or 'none'})"
            )
        if name in out:
            raise ConfigError(f"--context: {name!r} is given twice")
        var = model.variables[model.variable_index(name)]
        labels = [str(v) for v in var.values]
        if value in labels:
            out[name] = labels.index(value)
        elif (
            value.isdigit()
            and int(value) < var.size
            and all(not isinstance(v, str) for v in var.values)
        ):
            out[name] = int(value)
        else:
            raise ConfigError(
                f"--context: {name}={value}: unknown value {value!r} (values: {', '.join(labels)})"
            )
    return out


def default_context(model, data, given: dict[str, int] | None = None) -> dict[str, int]:
    """Complete a context: the most frequent assignment of the missing non-grid variables in ``S_D``.

    Only states of the data that agree with ``given`` are counted (all of them
    when none does).
    """
    others = _others(model)
    given = dict(given or {})
    states = data.space.decode(data.visited_ids, check_input=False)
    fixed = [model.variable_index(n) for n in given]
    if fixed:
        match = np.all(
            states[:, fixed] == np.array([given[model.variable_names[i]] for i in fixed]), axis=1
        )
        if match.any():
            states = states[match]
    missing = [i for i in others if model.variable_names[i] not in given]
    if missing:
        vals, counts = np.unique(states[:, missing], axis=0, return_counts=True)
        best = vals[np.argmax(counts)]
        for i, v in zip(missing, best):
            given[model.variable_names[i]] = int(v)
    return {model.variable_names[i]: given[model.variable_names[i]] for i in others}


def action_displacements(model, data) -> np.ndarray:
    """Mean change ``(d_row, d_column)`` of the grid variables under each action in the data.

    Returns an ``(n_actions, 2)`` float array; NaN for actions the data never took.
    """
    r, c = require_grid(model)
    delta = (data.next_states[:, [r, c]] - data.states[:, [r, c]]).astype(np.float64)
    counts = np.bincount(data.actions, minlength=model.n_actions).astype(np.float64)
    sums = np.stack(
        [np.bincount(data.actions, weights=delta[:, i], minlength=model.n_actions) for i in (0, 1)],
        1,
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / counts[:, None]


def _cells(model, context: dict[str, int]) -> np.ndarray:
    """Ground states of every grid cell for one context, shape ``(rows * columns, k)``."""
    r, c = require_grid(model)
    R, C = model.variables[r].size, model.variables[c].size
    states = np.zeros((R * C, model.n_variables), dtype=np.int64)
    states[:, r] = np.repeat(np.arange(R), C)
    states[:, c] = np.tile(np.arange(C), R)
    for name, v in context.items():
        states[:, model.variable_index(name)] = v
    return states


def coverage_grid(report, name: str, context: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per cell: ``0`` neither (request), ``1`` in ``S_D``, ``2`` in ``S_P``; and the recovery action.

    Returns ``(classes, actions)``, both ``(rows, columns)`` int arrays
    (``actions`` is -1 outside ``S_P``).
    """
    model = report.model
    r, c = require_grid(model)
    shape = (model.variables[r].size, model.variables[c].size)
    states = _cells(model, default_context(model, report.data, context))
    sol = report[name].solution
    classes = np.where(report.data.contains(states), 1, np.where(sol.recoverable(states), 2, 0))
    return classes.reshape(shape), sol.policy(states).reshape(shape)


def relevant_action_grid(report, name: str, context: dict[str, int] | None = None) -> np.ndarray:
    """Per cell and action: does the abstract data offer a state-changing move there?

    A cell maps to the abstract states ``mu(s)`` of its ground states; with a
    context, only those of that context, otherwise of every context (as in
    the paper's Figure 3). Returns a ``(rows, columns, n_actions)`` bool array.
    """
    model = report.model
    r, c = require_grid(model)
    R, C = model.variables[r].size, model.variables[c].size
    ab = report[name].solution.mdp.abstract
    moved = ab.states != ab.next_states
    pairs = np.unique(np.stack([ab.states[moved], ab.actions[moved]], 1), axis=0)
    grid = np.zeros((R, C, model.n_actions), dtype=bool)
    if len(pairs) == 0:
        return grid
    keep = [int(i) for i in ab.index.keep]
    vals = ab.index.abstract_space.decode(pairs[:, 0], check_input=False)  # (p, |mu|) in keep order
    ok = np.ones(len(pairs), dtype=bool)
    for name_, v in (context or {}).items():
        i = model.variable_index(name_)
        if i in keep:
            ok &= vals[:, keep.index(i)] == v
    row_match = (
        vals[:, [keep.index(r)]] == np.arange(R)
        if r in keep
        else np.ones((len(pairs), R), dtype=bool)
    )
    col_match = (
        vals[:, [keep.index(c)]] == np.arange(C)
        if c in keep
        else np.ones((len(pairs), C), dtype=bool)
    )
    for a in range(model.n_actions):
        w = ok & (pairs[:, 1] == a)
        if w.any():
            grid[:, :, a] = (row_match[w].T.astype(np.int64) @ col_match[w].astype(np.int64)) > 0
    return grid


# ---------------------------------------------------------------------------
# Drawing
# ---------------------------------------------------------------------------


def _figure(n_panels: int, size: float = 3.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = min(n_panels, 4)
    rows = -(-n_panels // cols)
    fig = Figure(figsize=(size * cols + 0.4, (size + 0.5) * rows + 0.8))
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(rows, cols, i + 1) for i in range(n_panels)]
    return fig, axes


def _setup_axis(ax, model, title: str) -> None:
    r, c = require_grid(model)
    R, C = model.variables[r].size, model.variables[c].size
    rv, cv = model.variables[r], model.variables[c]
    ax.set_xlim(-0.5, C - 0.5)
    ax.set_ylim(R - 0.5, -0.5)  # row 0 at the top
    ax.set_xticks(range(C), [str(v) for v in cv.values], fontsize=7)
    ax.set_yticks(range(R), [str(v) for v in rv.values], fontsize=7)
    ax.set_xlabel(cv.name, fontsize=8)
    ax.set_ylabel(rv.name, fontsize=8)
    ax.set_xticks(np.arange(-0.5, C, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, R, 1), minor=True)
    ax.grid(which="minor", color="white", linewidth=1.5)
    ax.tick_params(which="minor", length=0)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)


def _directions(model, data) -> tuple[np.ndarray, np.ndarray]:
    """Unit arrow vectors (d_column, d_row) of the actions, and which actions move the grid."""
    d = action_displacements(model, data)
    norm = np.hypot(d[:, 0], d[:, 1])
    moves = np.nan_to_num(norm) >= _STILL
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(moves[:, None], d[:, ::-1] / norm[:, None], 0.0)
    return np.nan_to_num(unit), moves


def _action_colours(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _panel_names(report, abstractions) -> list[str]:
    names = (
        list(report.checks)
        if abstractions is None
        else [
            a
            if isinstance(a, str) and a in report.checks
            else report.model.abstraction_name(report.model.abstraction(a))
            for a in abstractions
        ]
    )
    for n in names:
        report[n]  # raises UnknownNameError (a KeyError) naming the checked ones
    if not names:
        raise ConfigError("the report checks no abstraction; nothing to draw")
    return names


def _context_text(model, context: dict[str, int]) -> str:
    return ", ".join(
        f"{n}={model.variables[model.variable_index(n)].values[v]}" for n, v in context.items()
    )


def plot_coverage(report, context: dict[str, int] | None = None, abstractions=None):
    """Figure 2 of the paper: the grid coloured by ``S_D`` and ``S_P``, one panel per abstraction.

    Parameters
    ----------
    report : ConsistencyReport
    context : dict, optional
        Value indices of the non-grid variables (see :func:`parse_context`);
        missing ones come from :func:`default_context`.
    abstractions : list, optional
        Names of checked abstractions; default: all of the report's.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.patches import Patch

    model = report.model
    names = _panel_names(report, abstractions)
    context = default_context(model, report.data, context)
    unit, moves = _directions(model, report.data)
    fig, axes = _figure(len(names))
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(COVERAGE_COLOURS)
    for ax, name in zip(axes, names):
        classes, acts = coverage_grid(report, name, context)
        ax.imshow(classes, cmap=cmap, vmin=0, vmax=2, interpolation="nearest")
        rows, cols = np.nonzero((classes == 2) & (acts >= 0))
        a = acts[rows, cols]
        m = moves[a]
        if m.any():
            ax.quiver(
                cols[m],
                rows[m],
                0.6 * unit[a[m], 0],
                0.6 * unit[a[m], 1],
                angles="xy",
                scale_units="xy",
                scale=1,
                pivot="middle",
                width=0.008,
                headwidth=4,
                headlength=4,
                headaxislength=3.5,
                color="black",
            )
        for j in np.flatnonzero(~m):
            ax.text(cols[j], rows[j], model.actions[a[j]][:2], ha="center", va="center", fontsize=6)
        chk = report[name]
        _setup_axis(
            ax,
            model,
            f"{name} ({', '.join(chk.variables)})\n"
            f"S_D {int((classes == 1).sum())}, S_P {int((classes == 2).sum())}, "
            f"request {int((classes == 0).sum())}",
        )
    handles = [
        Patch(color=COVERAGE_COLOURS[1], label="S_D (in the data)"),
        Patch(color=COVERAGE_COLOURS[2], label="S_P (recoverable; arrow: recovery action)"),
        Patch(color=COVERAGE_COLOURS[0], label="neither (request)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle(
        f"{model.name}: states in the data and recoverable states, {_context_text(model, context)}",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 0.94))
    return fig


def plot_relevant_actions(report, context: dict[str, int] | None = None, abstractions=None):
    """Figure 3 of the paper: the recovery-relevant actions of each abstraction, per grid cell.

    An arrow per action the abstract data offers from the cell's abstract
    state(s), in the action's mean grid displacement; actions that do not move
    the grid variables are markers. Without ``context``, every context counts.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.lines import Line2D

    model = report.model
    names = _panel_names(report, abstractions)
    unit, moves = _directions(model, report.data)
    colours = _action_colours(model.n_actions)
    still = np.flatnonzero(~moves)
    # markers of the still actions sit on a small circle around the cell centre
    offsets = {
        a: 0.3 * np.array([np.cos(t), np.sin(t)])
        for a, t in zip(
            still, np.linspace(np.pi / 4, np.pi / 4 + 2 * np.pi, len(still), endpoint=False)
        )
    }
    fig, axes = _figure(len(names))
    used: set[int] = set()
    for ax, name in zip(axes, names):
        grid = relevant_action_grid(report, name, context)
        ax.imshow(np.ones(grid.shape[:2]), cmap="Greys", vmin=0, vmax=12, interpolation="nearest")
        for a in range(model.n_actions):
            rows, cols = np.nonzero(grid[:, :, a])
            if len(rows) == 0:
                continue
            used.add(a)
            if moves[a]:  # a compass per cell: each arrow starts a little off the centre
                ones = np.ones(len(rows))
                ax.quiver(
                    cols + 0.07 * unit[a, 0],
                    rows + 0.07 * unit[a, 1],
                    0.33 * unit[a, 0] * ones,
                    0.33 * unit[a, 1] * ones,
                    angles="xy",
                    scale_units="xy",
                    scale=1,
                    width=0.007,
                    headwidth=4,
                    headlength=4,
                    headaxislength=3.5,
                    color=colours[a],
                )
            else:
                off = offsets[a]
                ax.scatter(
                    cols + off[0],
                    rows + off[1],
                    marker=_MARKERS[list(still).index(a) % len(_MARKERS)],
                    s=14,
                    color=colours[a],
                    zorder=3,
                )
        chk = report[name]
        rel = textwrap.shorten(", ".join(chk.relevant_actions) or "none", 40, placeholder=" ...")
        _setup_axis(ax, model, f"{name} ({', '.join(chk.variables)})\nrelevant: {rel}")
    handles = []
    for a in sorted(used):
        if moves[a]:
            handles.append(
                Line2D(
                    [],
                    [],
                    color=colours[a],
                    marker=r"$\rightarrow$",
                    linestyle="",
                    markersize=9,
                    label=model.actions[a],
                )
            )
        else:
            handles.append(
                Line2D(
                    [],
                    [],
                    color=colours[a],
                    marker=_MARKERS[list(still).index(a) % len(_MARKERS)],
                    linestyle="",
                    label=f"{model.actions[a]} (does not move {', '.join(model.grid)})",
                )
            )
    if handles:
        fig.legend(
            handles=handles,
            loc="lower center",
            ncol=min(len(handles), 4),
            fontsize=7,
            frameon=False,
        )
    where = _context_text(model, context) if context else "all contexts"
    fig.suptitle(
        f"{model.name}: recovery-relevant actions per cell ({where}); "
        "arrows: mean displacement in the data",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.09, 1, 0.94))
    return fig


def write_figures(
    report,
    out_dir: str | os.PathLike,
    context: dict[str, int] | None = None,
    abstractions=None,
    dpi: int = 100,
) -> list[Path]:
    """Write :data:`FIGURE_NAMES` (Figures 2 and 3) into ``out_dir`` atomically; returns the paths.

    Figure 2 uses ``context`` (completed by :func:`default_context`); Figure 3
    uses it only when given.
    """

    require_grid(report.model)
    out_dir = Path(out_dir)
    figures = (
        plot_coverage(report, context, abstractions),
        plot_relevant_actions(report, context or None, abstractions),
    )
    paths = []
    for fname, fig in zip(FIGURE_NAMES, figures):
        paths.append(
            atomic_write(out_dir / fname, lambda tmp, f=fig: f.savefig(tmp, format="png", dpi=dpi))
        )
    return paths
