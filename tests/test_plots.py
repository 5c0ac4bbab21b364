"""Tests of factored_reco.consistency.plots: grid data behind Figures 2 and 3, and the PNGs."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, collect, load_model
from factored_reco.consistency import check_consistency
from factored_reco.consistency.plots import (
    FIGURE_NAMES,
    action_displacements,
    coverage_grid,
    default_context,
    parse_context,
    plot_coverage,
    plot_relevant_actions,
    relevant_action_grid,
    require_grid,
    write_figures,
)
from factored_reco.exceptions import ConfigError

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def taxi_report():
    return check_consistency(
        "taxi", collect("taxi", 30, seed=1), ["y", "xy", "xyp", "x"], warn=False
    )


def toy_grid():
    """A 3x4 grid whose actions have made-up names and effects, and a colour variable.

    ``jump`` moves two columns right, ``sink`` one row down, ``paint`` changes
    the colour only: nothing here is taxi.
    """
    model = FactoredModel.from_dict(
        {
            "model": {"name": "toy", "grid": ["row", "col"]},
            "variables": {
                "colour": {"values": ["red", "blue"]},
                "row": {"size": 3},
                "col": {"size": 4},
            },
            "actions": {"names": ["paint", "jump", "sink"]},
            "dbn": {"default": {"colour": ["colour"], "row": ["row"], "col": ["col"]}},
            "abstractions": {
                "grid": ["row", "col"],
                "rows": ["row"],
                "all": ["colour", "row", "col"],
            },
        }
    )
    rng = np.random.default_rng(0)
    T = 80
    s = np.stack([rng.integers(0, 2, T), rng.integers(0, 3, T), rng.integers(0, 4, T)], 1)
    a = rng.integers(0, 3, T)
    s2 = s.copy()
    s2[a == 0, 0] = 1 - s[a == 0, 0]
    s2[a == 1, 2] = np.minimum(s[a == 1, 2] + 2, 3)
    s2[a == 2, 1] = np.minimum(s[a == 2, 1] + 1, 2)
    return model, Dataset(model, s, a, s2)


@pytest.fixture(scope="module")
def toy_report():
    model, data = toy_grid()
    return check_consistency(model, data, warn=False)


def test_displacements_are_the_mean_grid_change(taxi_report, toy_report):
    m = taxi_report.model
    d = action_displacements(m, taxi_report.data)
    expect = {
        "south": (1, 0),
        "north": (-1, 0),
        "east": (0, 1),
        "west": (0, -1),
        "pickup": (0, 0),
        "dropoff": (0, 0),
    }
    for name, (dr, dc) in expect.items():
        np.testing.assert_allclose(d[m.action_index(name)], (dr, dc))
    # brute force on a domain with made-up actions
    model, data = toy_report.model, toy_report.data
    d = action_displacements(model, data)
    r, c = model.variable_index("row"), model.variable_index("col")
    for a in range(model.n_actions):
        rows = [t for t in range(len(data)) if data.actions[t] == a]
        ref = [np.mean([data.next_states[t, i] - data.states[t, i] for t in rows]) for i in (r, c)]
        np.testing.assert_allclose(d[a], ref)
    assert d[model.action_index("paint")].tolist() == [0.0, 0.0]
    assert d[model.action_index("jump")][1] > 1 and d[model.action_index("sink")][0] > 0


def test_unseen_action_has_no_displacement(taxi_report):
    data = taxi_report.data
    keep = data.actions != taxi_report.model.action_index("west")
    d = action_displacements(taxi_report.model, data.select(keep))
    assert np.isnan(d[taxi_report.model.action_index("west")]).all()


@pytest.mark.parametrize("name", ["y", "xy", "xyp", "x"])
@pytest.mark.parametrize(
    "context", [None, {"passenger": 0, "destination": 1}], ids=["all-contexts", "R-G"]
)
def test_relevant_action_grid_matches_brute_force(taxi_report, name, context):
    model, data = taxi_report.model, taxi_report.data
    ab = data.abstract(list(taxi_report[name].variables))
    moves = {(int(s), int(a)) for s, a, s2 in zip(ab.states, ab.actions, ab.next_states) if s != s2}
    grid = relevant_action_grid(taxi_report, name, context)
    space = data.space
    ref = np.zeros_like(grid)
    for state in space.all_states():
        if context and any(state[model.variable_index(k)] != v for k, v in context.items()):
            continue
        s_bar = int(ab.index.abstract_ids(state[None, :])[0])
        for a in range(model.n_actions):
            if (s_bar, a) in moves:
                ref[state[0], state[1], a] = True
    np.testing.assert_array_equal(grid, ref)


def test_relevant_action_grid_of_y_offers_only_vertical_moves(taxi_report):
    grid = relevant_action_grid(taxi_report, "y")
    m = taxi_report.model
    assert not grid[:, :, [m.action_index(a) for a in ("east", "west", "pickup", "dropoff")]].any()
    assert not grid[0, :, m.action_index("north")].any()  # north never changes y in row 0
    assert (
        grid[:, :, m.action_index("south")] == grid[:, :1, m.action_index("south")]
    ).all()  # same in a row


def test_coverage_grid_matches_the_data_and_the_solution(taxi_report):
    data = taxi_report.data
    ctx = {"passenger": 2, "destination": 3}
    for name in ("y", "xy", "x"):
        classes, acts = coverage_grid(taxi_report, name, ctx)
        sol = taxi_report[name].solution
        for r in range(5):
            for c in range(5):
                s = np.array([[r, c, 2, 3]])
                want = 1 if data.contains(s)[0] else (2 if sol.recoverable(s)[0] else 0)
                assert classes[r, c] == want
                assert acts[r, c] == sol.policy(s)[0]


def test_default_context_is_the_most_frequent_in_the_data(taxi_report):
    model, data = taxi_report.model, taxi_report.data
    states = data.space.decode(data.visited_ids)
    (p, d), _ = Counter(map(tuple, states[:, 2:].tolist())).most_common(1)[0]
    counts = Counter(map(tuple, states[:, 2:].tolist()))
    got = default_context(model, data)
    assert counts[(got["passenger"], got["destination"])] == counts[(p, d)]
    assert list(got) == ["passenger", "destination"]
    part = default_context(model, data, {"passenger": 4})
    assert part["passenger"] == 4
    sub = Counter(d for pp, d in map(tuple, states[:, 2:].tolist()) if pp == 4)
    assert sub[part["destination"]] == max(sub.values())


def test_parse_context(taxi_report):
    m = taxi_report.model
    assert parse_context(m, "passenger=taxi,destination=B") == {"passenger": 4, "destination": 3}
    assert parse_context(m, "") == {} and parse_context(m, None) == {}
    for text, msg in [
        ("x=1", "'x' is a grid axis"),
        ("colour=red", "unknown variable 'colour'"),
        ("passenger", "is not NAME=VALUE"),
        ("passenger=R,passenger=G", "given twice"),
        ("destination=9", "unknown value '9'"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            parse_context(m, text)
    model, _ = toy_grid()
    assert parse_context(model, "colour=blue") == {"colour": 1}


def test_require_grid():
    m = load_model("taxi")
    assert require_grid(m) == (0, 1)
    nogrid = FactoredModel.from_dict({**m.to_dict(), "model": {"name": "nogrid"}})
    with pytest.raises(ConfigError, match=r"plots need \[model\] grid"):
        require_grid(nogrid)


def test_figures_have_one_panel_per_abstraction(taxi_report, toy_report):
    fig = plot_coverage(taxi_report, {"passenger": 0, "destination": 1})
    assert len([ax for ax in fig.axes if ax.get_title()]) == 4
    fig = plot_relevant_actions(toy_report, abstractions=["grid", "rows"])
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert len(titles) == 2 and "jump" in titles[0] and "sink" in titles[0]
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "jump" in legend and not any(
        t.startswith("paint") for t in legend
    )  # paint is not relevant here
    fig = plot_relevant_actions(toy_report, abstractions=["all"])
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(t.startswith("paint (does not move row, col)") for t in legend)


def test_write_figures(taxi_report, tmp_path):
    paths = write_figures(taxi_report, tmp_path / "out", {"passenger": 0})
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(data) < 300_000


def test_plots_do_not_touch_pyplot(tmp_path):
    code = (
        "import sys\n"
        "from factored_reco.data.collection import collect\n"
        "from factored_reco.consistency import check_consistency\n"
        "from factored_reco.consistency.plots import write_figures\n"
        "r = check_consistency('taxi', collect('taxi', 5, seed=0), ['xy'], warn=False)\n"
        f"write_figures(r, {str(tmp_path)!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot was imported'\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0, out.stderr


def test_the_old_import_path_gives_the_same_functions():
    import factored_reco.consistency.plots as new
    import factored_reco.consistency.plots as old

    assert old.__all__ == new.__all__
    assert all(getattr(old, name) is getattr(new, name) for name in new.__all__)
