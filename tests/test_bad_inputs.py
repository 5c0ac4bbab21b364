"""The bad-input corpus: every malformed model file and data set under tests/data/.

Each file breaks one rule; its test asserts the exact error class and a message
that names the file, the TOML key path (model files) or the array, row and
column (data sets), what was found and what is allowed. Through the CLI each
gives exit code 2, one line on stderr and no traceback: every file in process
through ``main([...])``, a representative subset in a real subprocess.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from factored_reco import Dataset, load_model
from factored_reco.cli import main
from factored_reco.exceptions import DatasetError, FactoredRecoError, ModelFileError

DATA = Path(__file__).resolve().parent / "data"
MODELS = DATA / "models"
DATASETS = DATA / "datasets"
ROOT = Path(__file__).resolve().parent.parent
CONTINUOUS = MODELS / "ok_continuous.toml"

# file stem -> what the message must say after "<path>: "
MODEL_CASES = {
    # TOML syntax and encoding
    "syntax_unclosed_table": r"not valid TOML: Expected '\]' at the end of a table declaration \(at line 5",
    "syntax_missing_value": r"not valid TOML: Invalid value \(at line 10",
    "syntax_unterminated_string": r"not valid TOML: .*\(at line 3",
    "syntax_duplicate_variable": r"not valid TOML: Cannot overwrite a value \(at line 8",
    "syntax_duplicate_table": r"not valid TOML: Cannot declare \('dbn', 'default'\) twice",
    "not_utf8": r"cannot read the model file \(not UTF-8: byte 0xe9 at offset \d+\); save it as UTF-8",
    "empty_file": r"missing table \[variables\] \(required: variables, actions; optional: model, dbn, failure, abstractions\)",
    # top-level tables
    "missing_variables": r"missing table \[variables\] \(required: variables, actions; optional: model, dbn, failure, abstractions\)",
    "missing_actions": r"missing table \[actions\] \(required: variables, actions; optional: model, dbn, failure, abstractions\)",
    "unknown_table": r"unknown table \[rewards\] \(allowed: model, variables, actions, dbn, failure, abstractions\)",
    "variables_not_table": r"\[variables\] must be a table; got integer 3",
    "variables_empty": r"\[variables\] declares no variables; add one such as y = \{ size = 5 \}",
    "model_not_table": r"\[model\] must be a table; got string 'tiny'",
    # [model]
    "model_unknown_key": r"\[model\] unknown key 'nmae' \(allowed: name, description, env, env_kwargs, grid\)",
    "model_name_not_string": r"\[model\] name must be a string; got integer 3",
    "model_name_empty": r"\[model\] name must be a non-empty string",
    "model_env_not_string": r"\[model\] env must be a string; got boolean True",
    "model_grid_unknown_variable": r"\[model\] grid: 'c' is not a variable \(variables: a, b\)",
    "model_grid_one_variable": r"\[model\] grid must be an array of two variable names \[row, column\]; got \['a'\]",
    "model_grid_same_variable": r"\[model\] grid: needs two different variables; got \['a', 'a'\]",
    "model_grid_not_array": r"\[model\] grid must be an array of two variable names \[row, column\]; got 'a,b'",
    "model_grid_continuous": r"\[model\] grid: 'c' must be a discrete variable",
    "model_env_kwargs_not_table": r"\[model\] env_kwargs must be a table .*; got integer 5",
    "model_env_kwargs_nested": r"\[model\] env_kwargs\.map: must be a string, number or boolean; got array",
    # [variables]
    "var_not_table": r"\[variables\] a: must be a table such as \{ size = 5 \}.*; got integer 3",
    "var_no_domain": r"\[variables\] a: needs a domain: size = N, values = \[\.\.\.\], or low = \.\.\., high = \.\.\.",
    "var_size_zero": r"\[variables\] a: size must be a positive integer; got 0 \(an empty domain\)",
    "var_size_negative": r"\[variables\] a: size must be a positive integer; got -2",
    "var_size_float": r"\[variables\] a: size must be a positive integer; got float 2\.5",
    "var_size_string": r"\[variables\] a: size must be a positive integer; got string '3'",
    "var_size_bool": r"\[variables\] a: size must be a positive integer; got boolean True",
    "var_size_huge": r"\[variables\] a: size must be at most [0-9_,]+.*; got 1000000000000",
    "var_values_empty": r"\[variables\] b: values must not be empty \(an empty domain\)",
    "var_values_duplicate": r"\[variables\] b: values name 'lo' twice",
    "var_values_not_array": r"\[variables\] b: values must be an array of strings or integers; got string 'lo,hi'",
    "var_values_float": r"\[variables\] b: values must be strings or integers; got float 0\.5",
    "var_size_and_values": r"\[variables\] a: give either size or values, not both",
    "var_unknown_key": r"\[variables\] a: unknown key 'kind' \(allowed: size, values for discrete; low, high, weight for continuous\)",
    "var_mixed_discrete_continuous": r"\[variables\] a: mixes discrete \(size\) and continuous \(low\) keys",
    "var_bounds_reversed": r"\[variables\] a: low \(1\.0\) must be < high \(0\.0\)",
    "var_bounds_equal": r"\[variables\] a: low \(2\.0\) must be < high \(2\.0\)",
    "var_low_missing": r"\[variables\] a: a continuous variable needs both low and high; low is missing",
    "var_bound_nan": r"\[variables\] a: low must be a finite number; got float nan",
    "var_bound_inf": r"\[variables\] a: high must be a finite number; got float inf",
    "var_bound_string": r"\[variables\] a: low must be a finite number; got string '0'",
    "var_weight_negative": r"\[variables\] a: weight must be a finite number >= 0; got -1\.0",
    "var_weight_string": r"\[variables\] a: weight must be a finite number >= 0; got 'heavy'",
    "var_name_empty": r"\[variables\] variable names must be non-empty strings; got ''",
    "state_space_too_large": r"\[variables\] .*18446744073709551616 states.*at most 2\*\*62",
    # [actions]
    "actions_missing_names": r"\[actions\] unknown key 'list' \(allowed: names\)",
    "actions_no_names": r"\[actions\] missing key names \(e\.g\. names = \[\"left\", \"right\"\]\)",
    "actions_names_empty": r"\[actions\] must name at least one action; got an empty array",
    "actions_duplicate": r"\[actions\] names action 'left' twice",
    "actions_not_strings": r"\[actions\] must be an array of action names \(strings\); got integer 1",
    "actions_names_string": r"\[actions\] must be an array of action names; got string 'left,right'",
    "actions_name_blank": r"\[actions\] action names must be non-empty strings",
    "actions_not_table": r"\[actions\] must be a table; got array \['left', 'right'\]",
    # [dbn]
    "dbn_missing_default": r"missing table \[dbn\.default\] \(parents of every variable under all actions\)",
    "dbn_unknown_key": r"\[dbn\] unknown key 'defaults' \(allowed: default, action, ends, reward, terminal, failure\)",
    "dbn_default_not_table": r"\[dbn\.default\] must be a table; got array \['a', 'b'\]",
    "dbn_default_missing_variable": r"\[dbn\.default\] variable 'b' has no parents declared; every variable must appear in \[dbn\.default\] \(missing: b\)",
    "dbn_default_unknown_variable": r"\[dbn\.default\] 'c' is not a variable \(variables: a, b\)",
    "dbn_parent_not_variable": r"\[dbn\.default\] a: parent 'z' is not a variable \(variables: a, b\)",
    "dbn_parents_not_array": r"\[dbn\.default\] a: parents must be an array of variable names; got string 'a'",
    "dbn_parent_duplicate": r"\[dbn\.default\] a: parent 'a' is listed twice",
    "dbn_parent_not_string": r"\[dbn\.default\] a: parents must be variable names \(strings\); got integer 1",
    "dbn_action_unknown": r"\[dbn\.action\.jump\] unknown action 'jump' \(actions: left, right\)",
    "dbn_action_unknown_variable": r"\[dbn\.action\.right\] 'c' is not a variable \(variables: a, b\)",
    "dbn_action_parent_not_variable": r"\[dbn\.action\.right\] a: parent 'z' is not a variable \(variables: a, b\)",
    "dbn_action_not_table": r"\[dbn\.action\.right\] must be a table; got integer 3",
    "dbn_reward_not_variable": r"\[dbn\] reward: parent 'z' is not a variable \(variables: a, b\)",
    "dbn_terminal_not_array": r"\[dbn\] terminal: parents must be an array of variable names, or \"always\" \(the action always ends the episode\); got string 'a'",
    "dbn_failure_not_variable": r"\[dbn\] failure: parent 'z' is not a variable \(variables: a, b\)",
    # [dbn.ends.ACTION]: per-action parents of the reward, episode end and failure end
    "dbn_ends_unknown_action": r"\[dbn\.ends\.jump\] unknown action 'jump' \(actions: left, right\)",
    "dbn_ends_unknown_key": r"\[dbn\.ends\.right\] unknown key 'done' \(allowed: reward, terminal, failure\)",
    "dbn_ends_not_table": r"\[dbn\.ends\] must be a table; got integer 3",
    "dbn_ends_action_not_table": r"\[dbn\.ends\.right\] must be a table; got array \['a'\]",
    "dbn_ends_parent_not_variable": r"\[dbn\.ends\.right\] failure: parent 'z' is not a variable \(variables: a, b\)",
    "dbn_ends_parents_not_array": r"\[dbn\.ends\.left\] terminal: parents must be an array of variable names, or \"always\" \(the action always ends the episode\); got string 'a'",
    "dbn_action_end_key": r"\[dbn\.action\.right\] 'terminal' is not a variable \(variables: a, b\); the parents of the episode end under right go in \[dbn\.ends\.right\] terminal",
    "dbn_default_end_key": r"\[dbn\.default\] 'failure' is not a variable \(variables: a, b\); the parents of a failure under every action go in \[dbn\] failure",
    "dbn_ends_failure_never_ends": r"\[dbn\.ends\.right\] failure: \[dbn\.ends\.right\] terminal = \[\] says right never ends an episode, and the model's failures are episode ends \(no \[failure\] reward_below\), so a failure cannot happen under right; declare \[failure\] reward_below = R when a step that does not end the episode can fail, give the parents of right's episode end in \[dbn\.ends\.right\] terminal, or drop failure",
    "dbn_ends_failure_top_never_ends": r"\[dbn\.ends\.left\] failure: \[dbn\] terminal = \[\] says left never ends an episode, and the model's failures are episode ends",
    # [failure]: what a failure is
    "failure_not_table": r"\[failure\] must be a table; got string 'cliff'",
    "failure_unknown_key": r"\[failure\] unknown key 'reward_bellow' \(allowed: reward_below, end_reward_below, every_end\)",
    "failure_reward_below_not_number": r"\[failure\] reward_below must be a finite number \(a step whose reward is below it is a failure\); got string 'low'",
    "failure_end_reward_below_infinite": r"\[failure\] end_reward_below must be a finite number \(an episode end whose reward is below it is a failure\); got float -inf",
    "failure_every_end_not_boolean": r"\[failure\] every_end must be true or false \(true: every episode end is a failure\); got integer 1",
    # [abstractions]
    "abs_unknown_variable": r"\[abstractions\] ac: 'c' is not a variable \(variables: a, b\)",
    "abs_empty": r"\[abstractions\] nothing: must name at least one variable; got an empty array",
    "abs_not_array": r"\[abstractions\] only_a: must be an array of variable names; got string 'a'",
    "abs_duplicate": r"\[abstractions\] aa: names variable 'a' twice",
    "abs_not_strings": r"\[abstractions\] first: must be an array of variable names \(strings\); got integer 0",
    "abs_not_table": r"\[abstractions\] must be a table; got array \['a'\]",
    "abs_name_blank": r"\[abstractions\] abstraction names must be non-empty strings; got ' '",
}

# file name -> (model, what the message must say after "<path>: ")
_T = "taxi"
_C = str(CONTINUOUS)
DATASET_CASES = {
    # keys
    "missing_states.npz": (
        _T,
        r"missing array 'states' \(required: states, actions, next_states\)",
    ),
    "missing_next_states.npz": (
        _T,
        r"missing array 'next_states' \(required: states, actions, next_states\)",
    ),
    "missing_actions.npz": (
        _T,
        r"missing array 'actions' \(required: states, actions, next_states\)",
    ),
    "unknown_key.npz": (
        _T,
        r"unknown array 'reward' \(allowed: states, actions, next_states, rewards, terminated, episode, supervised, explored, failed\)",
    ),
    # shapes
    "states_1d.npz": (
        _T,
        r"states must have shape \(T, 4\) for the variables y, x, passenger, destination; got shape \(3,\)",
    ),
    "states_wrong_k.npz": (
        _T,
        r"states must have shape \(T, 4\) for the variables y, x, passenger, destination; got shape \(3, 3\)",
    ),
    "next_states_wrong_k.npz": (_T, r"next_states must have shape \(T, 4\) .*; got shape \(3, 5\)"),
    "states_3d.npz": (_T, r"states must have shape \(T, 4\) .*; got shape \(3, 4, 1\)"),
    "actions_2d.npz": (
        _T,
        r"actions must have shape \(3,\), one entry per transition; got shape \(3, 1\)",
    ),
    # lengths
    "next_states_fewer_rows.npz": (
        _T,
        r"next_states has 2 rows but states has 3; every array needs one row per transition",
    ),
    "actions_length_mismatch.npz": (
        _T,
        r"actions must have shape \(3,\), one entry per transition; got shape \(2,\)",
    ),
    "rewards_length_mismatch.npz": (
        _T,
        r"rewards must have shape \(3,\), one entry per transition; got shape \(4,\)",
    ),
    "episode_length_mismatch.npz": (
        _T,
        r"episode must have shape \(3,\), one entry per transition; got shape \(2,\)",
    ),
    # dtypes
    "states_float.npz": (
        _T,
        r"states has dtype float64 but every variable of model 'taxi' is discrete; give value indices as integers",
    ),
    "states_bool.npz": (
        _T,
        r"states has dtype bool; expected integers \(value indices\) or floats \(continuous values\)",
    ),
    "states_string.npz": (
        _T,
        r"states has dtype <U\d+; expected integers \(value indices\) or floats",
    ),
    "states_complex.npz": (
        _T,
        r"states has dtype complex128; expected integers \(value indices\) or floats",
    ),
    "actions_float.npz": (_T, r"actions has dtype float64; expected integers"),
    "actions_bool.npz": (_T, r"actions has dtype bool; expected integers"),
    "rewards_string.npz": (_T, r"rewards has dtype <U1; expected floats"),
    "episode_float.npz": (_T, r"episode has dtype float64; expected integers"),
    "terminated_float.npz": (
        _T,
        r"terminated has dtype float64; expected booleans \(or 0/1 integers\)",
    ),
    # values
    "states_out_of_domain.npz": (_T, r"states\[1, 1\] \(x\) = 7 is outside the domain 0\.\.4"),
    "states_negative.npz": (_T, r"states\[2, 2\] \(passenger\) = -1 is outside the domain 0\.\.4"),
    "next_states_out_of_domain.npz": (
        _T,
        r"next_states\[1, 3\] \(destination\) = 4 is outside the domain 0\.\.3",
    ),
    "actions_negative.npz": (
        _T,
        r"actions\[1\] = -1 is not an action index \(0\.\.5: south, north, east, west, pickup, dropoff\)",
    ),
    "actions_out_of_range.npz": (
        _T,
        r"actions\[2\] = 6 is not an action index \(0\.\.5: south, north, east, west, pickup, dropoff\)",
    ),
    "rewards_nan.npz": (_T, r"rewards\[1\] is nan; rewards must be finite"),
    "rewards_inf.npz": (_T, r"rewards\[2\] is inf; rewards must be finite"),
    "terminated_not_boolean.npz": (
        _T,
        r"terminated\[1\] = 2 is not a boolean \(allowed: true/false or 0/1\)",
    ),
    "failed_not_boolean.npz": (
        _T,
        r"failed\[2\] = 3 is not a boolean \(allowed: true/false or 0/1\)",
    ),
    # arrays that would need pickle, and files that are not .npz archives
    "object_states.npz": (
        _T,
        r"holds object arrays, which would need pickle to load; save numeric arrays only",
    ),
    "object_actions.npz": (
        _T,
        r"holds object arrays, which would need pickle to load; save numeric arrays only",
    ),
    "empty.npz": (_T, r"not (a readable|an) \.npz file"),
    "not_a_zip.npz": (_T, r"not an \.npz file \(a zip archive of \.npy arrays"),
    "npy_renamed.npz": (
        _T,
        r"not an \.npz file \(a zip archive of \.npy arrays.*a single \.npy array",
    ),
    "truncated.npz": (_T, r"not a readable \.npz file"),
    "data.txt": (_T, r"unknown data set format '\.txt' \(allowed: \.npz, \.csv\)"),
    # continuous model
    "continuous_nan.npz": (_C, r"states\[1, 0\] \(px\) is nan; values must be finite"),
    "continuous_inf.npz": (_C, r"next_states\[1, 1\] \(py\) is -inf; values must be finite"),
    "continuous_out_of_bounds.npz": (
        _C,
        r"states\[1, 1\] \(py\) = 1\.5 is not within \[-1\.0, 1\.0\]",
    ),
    "continuous_wrong_k.npz": (
        _C,
        r"states must have shape \(T, 2\) for the variables px, py; got shape \(2, 1\)",
    ),
    "continuous_csv_nan.csv": (_C, r"line 3: states\[1, 0\] \(px\) is nan; values must be finite"),
    # CSV
    "csv_empty.csv": (_T, r"empty CSV file; the first line must be the header"),
    "csv_unknown_column.csv": (
        _T,
        r"line 1: unknown column 'row' \(columns: y, x, passenger, destination, action, next_y, .*optional reward, terminated, failed, episode, supervised, explored\)",
    ),
    "csv_missing_column.csv": (
        _T,
        r"line 1: missing column 'next_destination' \(required: y, x, passenger, destination, action, ",
    ),
    "csv_duplicate_column.csv": (_T, r"line 1: column 'episode' appears twice"),
    "csv_not_a_number.csv": (_T, r"line 3, column x: 'abc' is not an integer"),
    "csv_float_in_discrete.csv": (_T, r"line 3, column x: '1\.5' is not an integer"),
    "csv_unknown_action.csv": (
        _T,
        r"line 3, column action: 'jump' is not an action index or name \(south, north, east, west, pickup, dropoff\)",
    ),
    "csv_negative_action.csv": (
        _T,
        r"line 3, column action: '-1' is not an action index or name \(south, north, ",
    ),
    "csv_field_count.csv": (_T, r"line 3: 8 fields, the header has 9"),
    "csv_out_of_domain.csv": (_T, r"line 3: states\[1, 1\] \(x\) = 9 is outside the domain 0\.\.4"),
    "csv_bad_terminated.csv": (_T, r"line 2, column terminated: 'maybe' is not 0/1 or true/false"),
    "csv_bad_failed.csv": (_T, r"line 2, column failed: 'cliff' is not 0/1 or true/false"),
    "csv_bad_reward.csv": (_T, r"line 3, column reward: 'lots' is not a number"),
    "csv_not_utf8.csv": (_T, r"not UTF-8 text .*byte 0xe9.*save the file as UTF-8"),
}

GOOD_MODELS = ["ok_tiny", "ok_continuous", "ok_ends"]
GOOD_DATASETS = {"ok_taxi.npz": _T, "ok_bom.csv": _T}


def _model_path(stem: str) -> Path:
    return MODELS / f"{stem}.toml"


def _expect(path: Path, tail: str) -> str:
    return re.escape(str(path)) + ": " + tail


# ------------------------------------------------------------------ the corpus


def test_corpus_is_complete():
    """Every file under tests/data/ has a case here, and every case a file."""
    on_disk = {p.stem for p in MODELS.glob("*.toml")}
    assert on_disk == set(MODEL_CASES) | set(GOOD_MODELS)
    data_on_disk = {p.name for p in DATASETS.iterdir()}
    assert data_on_disk == set(DATASET_CASES) | set(GOOD_DATASETS)
    assert len(MODEL_CASES) >= 40 and len(DATASET_CASES) >= 20


def test_dataset_files_come_from_the_script():
    """The committed data sets are what make_bad_datasets.py writes, byte for byte."""
    spec = importlib.util.spec_from_file_location(
        "make_bad_datasets", DATA / "make_bad_datasets.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, arrays in mod.npz_cases().items():
        assert (DATASETS / f"{name}.npz").read_bytes() == mod.npz_bytes(arrays), name
    for name, data in mod.raw_cases().items():
        assert (DATASETS / name).read_bytes() == data, name
    for name, text in mod.csv_cases().items():
        assert (DATASETS / name).read_text(encoding="utf-8") == text, name
    assert all(p.stat().st_size < 4096 for p in DATASETS.iterdir())


@pytest.mark.parametrize("stem", GOOD_MODELS)
def test_reference_models_load(stem):
    model = load_model(_model_path(stem))
    assert model.n_variables == 2


@pytest.mark.parametrize("stem", sorted(MODEL_CASES), ids=sorted(MODEL_CASES))
def test_bad_model_file(stem):
    path = _model_path(stem)
    with pytest.raises(ModelFileError, match=_expect(path, MODEL_CASES[stem])) as info:
        load_model(path)
    assert type(info.value) is ModelFileError
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", sorted(GOOD_DATASETS), ids=sorted(GOOD_DATASETS))
def test_reference_datasets_load(name):
    data = Dataset.load(DATASETS / name, GOOD_DATASETS[name])
    assert len(data) >= 1 and data.model.name == "taxi"


@pytest.mark.parametrize("name", sorted(DATASET_CASES), ids=sorted(DATASET_CASES))
def test_bad_dataset(name):
    model, tail = DATASET_CASES[name]
    path = DATASETS / name
    with pytest.raises(DatasetError, match=_expect(path, tail)) as info:
        Dataset.load(path, model)
    assert type(info.value) is DatasetError
    assert "\n" not in str(info.value)
    if name in ("not_a_zip.npz", "npy_renamed.npz", "truncated.npz", "empty.npz"):
        assert "pickle" not in str(info.value)  # not an object array: do not say so


# ------------------------------------------------------------------- the CLI


def _solve_args(
    model: str | Path, data: str | Path, out: Path, abstraction: str = "a"
) -> list[str]:
    return ["solve", str(model), "--data", str(data), "--abstraction", abstraction, "-o", str(out)]


def _check_one_line(err: str, out: str, path: Path) -> None:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("factored-reco solve: error: ")
    assert str(path) in lines[0]
    assert "Traceback" not in err and out == ""


@pytest.mark.parametrize("stem", sorted(MODEL_CASES), ids=sorted(MODEL_CASES))
def test_bad_model_file_cli(stem, capsys, tmp_path):
    path = _model_path(stem)
    code = main(_solve_args(path, DATASETS / "ok_taxi.npz", tmp_path / "r.npz"))
    cap = capsys.readouterr()
    assert code == 2
    _check_one_line(cap.err, cap.out, path)
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("stem", sorted(MODEL_CASES), ids=sorted(MODEL_CASES))
def test_model_only_check_rejects_bad_model_file(stem, capsys):
    """``check MODEL`` without data: exit 2, the same one line as loading it."""
    path = _model_path(stem)
    assert main(["check", str(path)]) == 2
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert len(lines) == 1 and cap.out == "" and "Traceback" not in cap.err
    assert lines[0].startswith("factored-reco check: error: ")
    assert re.search(_expect(path, MODEL_CASES[stem]), lines[0])


@pytest.mark.parametrize("stem", GOOD_MODELS)
def test_model_only_check_accepts_reference_models(stem, capsys):
    assert main(["check", str(_model_path(stem)), "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == load_model(_model_path(stem)).name and out["valid"] is True


@pytest.mark.parametrize("name", sorted(DATASET_CASES), ids=sorted(DATASET_CASES))
def test_bad_dataset_cli(name, capsys, tmp_path):
    model, _ = DATASET_CASES[name]
    path = DATASETS / name
    code = main(
        _solve_args(model, path, tmp_path / "r.npz", abstraction="px" if model == _C else "xy")
    )
    cap = capsys.readouterr()
    assert code == 2
    _check_one_line(cap.err, cap.out, path)
    assert not (tmp_path / "r.npz").exists()


SUBPROCESS_CASES = [
    ("model", "syntax_unclosed_table"),
    ("model", "dbn_parent_not_variable"),
    ("model", "var_bounds_reversed"),
    ("model", "abs_unknown_variable"),
    ("data", "states_out_of_domain.npz"),
    ("data", "object_states.npz"),
    ("data", "csv_unknown_column.csv"),
    ("data", "npy_renamed.npz"),
]


@pytest.mark.parametrize("kind,name", SUBPROCESS_CASES, ids=[n for _, n in SUBPROCESS_CASES])
def test_bad_input_subprocess(kind, name, tmp_path):
    """The real command line: exit code 2, one line on stderr, no traceback."""
    if kind == "model":
        path = _model_path(name)
        args = _solve_args(path, DATASETS / "ok_taxi.npz", tmp_path / "r.npz")
    else:
        path = DATASETS / name
        args = _solve_args("taxi", path, tmp_path / "r.npz", abstraction="xy")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, "-m", "factored_reco", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    _check_one_line(proc.stderr, proc.stdout, path)


def test_cli_solves_the_reference_data(tmp_path, capsys):
    """The CLI tests above fail for the right reason: with good inputs, solve succeeds."""
    out = tmp_path / "r.npz"
    assert main(_solve_args("taxi", DATASETS / "ok_taxi.npz", out, abstraction="xy")) == 0
    assert out.is_file()
    assert main(_solve_args("taxi", DATASETS / "ok_bom.csv", out, abstraction="xy")) == 0
    capsys.readouterr()


def test_errors_are_one_family():
    """Both corpora raise FactoredRecoError subclasses that are also ValueError."""
    for cls in (ModelFileError, DatasetError):
        assert issubclass(cls, FactoredRecoError) and issubclass(cls, ValueError)
