"""Names of variables, actions, abstractions and values: every accepted name round-trips
through the TOML and CSV the tool writes; the others are refused with the rule."""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel, load_model
from factored_reco.exceptions import (
    DatasetError,
    ModelFileError,
)
from tests.clitools import in_process, one_error_line


def _lake(actions) -> FactoredModel:
    """gymnasium's FrozenLake-v1 (4x4, not slippery) as a model with the given action names."""
    return FactoredModel.from_dict(
        {
            "model": {"name": "lake", "env": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}},
            "variables": {"row": {"size": 4}, "col": {"size": 4}},
            "actions": {"names": list(actions)},
            "dbn": {"default": {"row": ["row", "col"], "col": ["row", "col"]}},
            "abstractions": {"rc": ["row", "col"]},
        },
        source="lake.toml",
    )


def test_names_action_named_like_an_index_round_trips_through_csv(tmp_path):
    """with an action named "1", a CSV written by collect read back with actions
    silently changed (index vs name). Written as names (column action_name), it reads back
    exactly; an old ``action`` column where an entry is one action's name and another's
    index is refused as ambiguous."""
    from factored_reco import collect

    model = _lake(["1", "0", "3", "2"])  # FrozenLake: left, down, right, up
    data = collect(model, 30, seed=1, start="uniform")
    again = Dataset.load(data.save(tmp_path / "d.csv"), model)
    assert np.array_equal(again.actions, data.actions) and data.n_visited > 3
    assert (tmp_path / "d.csv").read_text().splitlines()[0].split(",")[2] == "action_name"
    old = (tmp_path / "d.csv").read_text().replace("action_name", "action", 1)
    with pytest.raises(DatasetError, match=r"line 2, column action: '.' is the name of action"):
        Dataset.from_csv(old, model)
    indices = old.split("\n")
    # an unambiguous old file (indices where no name is an index) still reads
    plain = _lake(["left", "down", "right", "up"])
    body = [
        ",".join(r.split(",")[:2] + [str(plain.actions.index("left"))] + r.split(",")[3:])
        for r in indices[1:]
        if r
    ]
    Dataset.from_csv("\n".join([indices[0]] + body) + "\n", plain)


ACCEPTED_NAMES = [
    "größe",
    "taxi row",
    "x-1",
    "1",
    "_",
    "é",
    "日本",
    "a.b",
    'a"b',
    "a\\b",
    "a'b",
    "x#y",
    "[x]",
    "a b c",
    "ü-ß",
    "naïve",
    "🚕",
    "a:b",
    "a/b",
    "x.y.z",
    "O'Neil",
    "tab_x",
    "π",
    "a{b}",
    "mañana",
    "x+y",
    "-x",
    "0x1f",
    "true",
    "inf",
    "nan",
    "A",
    "Ⅻ",
    "z\u00a0" + "z",
]


def test_names_every_accepted_name_round_trips_through_toml_and_csv(tmp_path):
    """model.save() wrote TOML that load_model rejected for 18 of 50 accepted
    names (non-ASCII bare keys, control characters). Every accepted name now reads back,
    from the TOML and from the CSV the tool writes."""
    from factored_reco._names import name_problem

    accepted = [n for n in ACCEPTED_NAMES if name_problem(n) is None]
    assert len(accepted) >= 30
    for i, name in enumerate(accepted):
        doc = {
            "model": {"name": f"m{i}", "description": 'two\nlines\t\x07 and a "quote"'},
            "variables": {name: {"values": [name, "v"]}, "other": {"size": 2}},
            "actions": {"names": [name, "go"]},
            "dbn": {
                "default": {name: [name], "other": ["other"]},
                "action": {name: {"other": [name, "other"]}},
            },
            "abstractions": {name + "!": [name]},
        }
        model = FactoredModel.from_dict(doc)
        back = load_model(model.save(tmp_path / f"m{i}.toml"))
        assert back.content_hash == model.content_hash, name
        data = Dataset(back, [[0, 1]], [0], [[1, 1]])
        again = Dataset.load(data.save(tmp_path / f"d{i}.csv"), back)
        assert np.array_equal(again.states, data.states) and again.actions.tolist() == [0], name


@pytest.mark.parametrize(
    "name,problem",
    [
        (" x", "leading or trailing whitespace"),
        ("x ", "leading or trailing whitespace"),
        ("a\nb", "control or non-printable"),
        ("red\x1b[31m", "control or non-printable"),
        ("a,b", "contains ','"),
        ("a=b", "contains '='"),
        ("action_name", "reserved"),
    ],
)
def test_names_that_cannot_round_trip_are_refused(name, problem):
    """names with leading/trailing spaces or control characters could not be read
    back from the CSV the tool wrote; now they are refused with the rule."""
    doc = {
        "variables": {name: {"size": 2}},
        "actions": {"names": ["go"]},
        "dbn": {"default": {name: [name]}},
    }
    with pytest.raises(ModelFileError, match=problem) as info:
        FactoredModel.from_dict(doc, source="m.toml")
    assert str(info.value).isprintable()


def test_names_abstraction_named_like_a_variable_is_refused():
    """``x = ["y"]`` was accepted and ``solve --abstraction x`` silently solved
    ``["y"]``."""
    doc = {
        "variables": {"x": {"size": 2}, "y": {"size": 2}},
        "actions": {"names": ["go"]},
        "dbn": {"default": {"x": ["x"], "y": ["y"]}},
        "abstractions": {"x": ["y"]},
    }
    with pytest.raises(
        ModelFileError, match=r"\[abstractions\] x: is named like the variable 'x' but keeps y"
    ):
        FactoredModel.from_dict(doc, source="m.toml")
    doc["abstractions"] = {"x": ["x"]}  # harmless: the same set
    assert FactoredModel.from_dict(doc).abstraction("x") == ("x",)


def test_names_errors_print_no_terminal_control_codes(tmp_path, capsys):
    """names with newlines or escape sequences printed raw control codes."""
    path = tmp_path / "m.toml"
    path.write_text(
        '[variables]\n"bad\\u001b[2J\\nname" = { size = 2 }\n[actions]\nnames = ["go"]\n'
        '[dbn.default]\n"bad\\u001b[2J\\nname" = []\n'
    )
    code, _, err = in_process(capsys, "check", str(path))
    line = one_error_line(err, "check")
    assert code == 2 and "\x1b" not in err and "\\x1b[2J\\nname" in line
    weird = tmp_path / "new\nline\x1b[31m.npz"
    code, _, err = in_process(
        capsys, "solve", "taxi", "--data", str(weird), "--abstraction", "xy", "-o", "x.npz"
    )
    assert code == 2 and "\\nline\\x1b[31m.npz: no such data set file" in one_error_line(
        err, "solve"
    )
