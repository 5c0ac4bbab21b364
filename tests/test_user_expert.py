"""A user's expert is a boundary: every answer checked, every exception one line naming the expert and the state.

The same expert-loading and checking path serves tabular and continuous
``collect`` and ``experiment`` and the Python API
(:mod:`factored_reco.data.user_expert`); these tests run the broken experts
of ``tests/user_experts.py`` through each.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from factored_reco import ConfigError, collect, load_model
from factored_reco.cli import main
from factored_reco.continuous.collect import collect_continuous
from factored_reco.data.user_expert import CheckedExpert, checked_expert, expert_spec, load_expert
from factored_reco.exceptions import ExpertError
from tests import user_experts as UE

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--trials", "1", "--trajectories", "2", "--episodes", "2", "--no-progress"]


def _cli(capsys, *args) -> tuple[int, str, str]:
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse exits; main() returns
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(code: int, err: str, pattern: str) -> str:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


# --------------------------------------------------------------- the answers


@pytest.mark.parametrize("name", list(UE.BROKEN), ids=list(UE.BROKEN))
def test_a_broken_expert_gives_one_line_naming_it_in_tabular_collect(name, capsys, tmp_path):
    out = tmp_path / "d.npz"
    spec = f"tests.user_experts:{name}"
    code, _, err = _cli(
        capsys, "collect", "blackjack", "--expert", spec, "--trajectories", "3", "-o", str(out)
    )
    line = _one_line_error(code, err, UE.BROKEN[name])
    assert spec in line
    if name not in ("RaisesInConstructor", "NOT_AN_EXPERT"):
        assert re.search(r"player_sum=\d+, dealer=\d+, usable_ace=(no|yes)", line), line
    assert not out.exists()


@pytest.mark.parametrize(
    "name", ["answers_nan", "answers_pair", "BatchTwoD", "BatchEmpty", "raises"]
)
def test_a_broken_expert_gives_one_line_in_continuous_collect_and_both_experiments(
    name, capsys, tmp_path
):
    spec = f"tests.user_experts:{name}"
    pattern = UE.BROKEN[name]
    for args in (
        ["collect", "mountain_car", "--expert", spec, "--trajectories", "2", "-o", "m.npz"],
        ["experiment", "mountain_car", "--expert", spec, "--out", "mc", *TINY],
        ["experiment", "blackjack", "--expert", spec, "--out", "bj", *TINY],
        ["experiment", "hazard_grid", "--expert", spec, "--out", "hz", *TINY],
    ):
        args = [str(tmp_path / a) if a in ("m.npz", "mc", "bj", "hz") else a for a in args]
        code, _, err = _cli(capsys, *args)
        line = _one_line_error(code, err, pattern)
        assert spec in line and "state" in line
    assert list(tmp_path.iterdir()) == []  # nothing written: refused before any work


def test_a_valid_answer_in_every_accepted_form_is_the_same_action():
    model = load_model("blackjack")
    states = np.array([[12, 3, 0], [20, 10, 1], [16, 1, 0], [17, 7, 1]])
    want = [1, 0, 1, 0]
    forms = {
        "names": UE.blackjack_policy,
        "batch object": UE.BlackjackBatch(),
        "class": UE.BlackjackBatch,
        "by name": "tests.user_experts:blackjack_policy",
        "integral floats": lambda s: 1.0 if s[0] < 17 else 0.0,
        "numpy ints": lambda s: np.int8(1 if s[0] < 17 else 0),
        "0-d arrays": lambda s: np.array(1 if s[0] < 17 else 0),
        "numpy names": lambda s: np.str_("hit" if s[0] < 17 else "stick"),
        "act": type("Act", (), {"act": lambda self, s: int(s[0] < 17)})(),
        "float batch": type(
            "F", (), {"act_batch": lambda self, s: (np.asarray(s)[:, 0] < 17).astype(float)}
        )(),
        "name batch": type(
            "N",
            (),
            {"act_batch": lambda self, s: np.where(np.asarray(s)[:, 0] < 17, "hit", "stick")},
        )(),
    }
    for label, expert in forms.items():
        assert CheckedExpert(expert, model).act_batch(states).tolist() == want, label
    assert CheckedExpert(UE.blackjack_policy, model).act_batch(np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize(
    "answer, found",
    [
        (float("nan"), "float nan"),
        (float("-inf"), "float -inf"),
        (None, "NoneType None"),
        ((1, 0), r"tuple \(1, 0\)"),
        ([1], r"list \[1\] \(shape \(1,\)\)"),
        (np.array([[1]]), r"int64 array \[\[1\]\] \(shape \(1, 1\)\)"),
        (2.5, "float 2.5"),
        (-1, r"-1 \(REQUEST"),
        (2**70, r"action 1180591620717411303424 \(out of range\)"),
        (np.uint64(2**63 + 1), r"action 9223372036854775809 \(out of range\)"),
        (np.bool_(True), "bool np.True_"),
        ("Hit", "the unknown action name 'Hit'"),
        (object(), "object <object"),
    ],
    ids=lambda v: repr(v)[:20],
)
def test_every_malformed_answer_is_refused_by_the_python_api(answer, found):
    model = load_model("blackjack")
    expert = CheckedExpert(lambda s: answer, model, name="mine")
    with pytest.raises(ExpertError, match=f"expert mine: returned {found}"):
        expert.act([12, 3, 0])
    with pytest.raises(ExpertError, match=r"state \(player_sum=12, dealer=3, usable_ace=no\)"):
        expert.act_batch([[12, 3, 0]])
    with pytest.raises(ConfigError):  # the family: also a ConfigError, a ValueError
        collect(model, 2, seed=0, expert=lambda s: answer)


@pytest.mark.parametrize(
    "answer",
    [[0, np.nan], [0, 1.5], [0, None], [0, "fold"], [True, False], [[0], [1]], 0],
    ids=["nan", "fraction", "None", "name", "bools", "2-d", "scalar"],
)
def test_a_batch_answer_with_a_bad_entry_names_its_state(answer):
    model = load_model("blackjack")

    class Batch:
        def act_batch(self, states):
            return answer

    with pytest.raises(ExpertError, match=r"expert Batch: .*(state|states)"):
        CheckedExpert(Batch(), model).act_batch([[12, 3, 0], [20, 5, 1]])


def test_a_raising_batch_expert_names_the_state_it_fails_on():
    model = load_model("blackjack")

    class Picky:
        def act_batch(self, states):
            states = np.asarray(states)
            if np.any(states[:, 0] == 20):
                raise ValueError("no rule for 20")
            return np.zeros(len(states), dtype=np.int64)

    with pytest.raises(ExpertError) as info:
        CheckedExpert(Picky(), model).act_batch([[12, 3, 0], [20, 5, 1], [13, 2, 0]])
    assert "raised ValueError: no rule for 20, asked for state (player_sum=20, dealer=5" in str(
        info.value
    )
    assert isinstance(info.value.__cause__, ValueError)  # the user's traceback is kept


# ------------------------------------------------------------------- loading


@pytest.mark.parametrize(
    "spec, message",
    [
        ("nocolon", "expected package.module:function"),
        ("a:b:c", "expected package.module:function"),
        ("tests.user_experts:", "expected package.module:function"),
        ("not a module:f", "expected package.module:function"),
        ("no_such_module_xyz:f", "cannot import 'no_such_module_xyz'"),
        ("tests.user_experts:nope", "module 'tests.user_experts' has no 'nope'"),
        ("tests.user_experts:RaisesInConstructor", r"constructing RaisesInConstructor\(\) raised"),
        ("tests.user_experts:NOT_AN_EXPERT", "an expert must be a callable"),
    ],
)
def test_loading_an_expert_refuses_what_is_not_one(spec, message):
    with pytest.raises(ExpertError, match=message):
        load_expert(spec)


def test_a_module_that_raises_on_import_is_one_line_and_debug_shows_its_traceback(tmp_path):
    (tmp_path / "broken_expert.py").write_text(
        "import math\n\nSCALE = math.sqrt(-1)   # the user's bug\n\ndef policy(s):\n    return 0\n"
    )
    (tmp_path / "good_expert.py").write_text(
        "def policy(s):\n    return 'hit' if s[0] < 17 else 'stick'\n"
    )
    exe = Path(sys.executable).with_name("factored-reco")
    base = [str(exe), "collect", "blackjack", "--trajectories", "2", "-o", "d.npz"]
    res = subprocess.run(
        [*base, "--expert", "broken_expert:policy"], cwd=tmp_path, capture_output=True, text=True
    )
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
    assert (
        "expert broken_expert:policy: importing 'broken_expert' raised ValueError: math domain "
        "error (--debug shows its traceback)" in res.stderr
    )
    res = subprocess.run(
        [*base, "--expert", "broken_expert:policy", "--debug"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2
    assert "Traceback" in res.stderr and "SCALE = math.sqrt(-1)" in res.stderr
    # the console script finds a module in the current directory, as python -m does
    res = subprocess.run(
        [*base, "--expert", "good_expert:policy"], cwd=tmp_path, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "d.npz").is_file()


def test_a_raising_expert_shows_the_users_traceback_with_debug(capsys, tmp_path):
    args = ["collect", "blackjack", "--expert", "tests.user_experts:raises"]
    args += ["--trajectories", "2", "-o", str(tmp_path / "d.npz")]
    code, _, err = _cli(capsys, *args)
    assert code == 2 and err.strip().endswith("(--debug shows its traceback)")
    code, _, err = _cli(capsys, *args, "--debug")
    assert code == 2 and 'return {"a": 1}["no such key"]' in err and "KeyError" in err
    code, _, err = _cli(capsys, "--debug", *args)  # before the command too
    assert code == 2 and "Traceback" in err


def test_a_configuration_records_the_expert_by_name():
    from factored_reco.experts import mountain_car_expert

    assert expert_spec(mountain_car_expert) == "factored_reco.experts:mountain_car_expert"
    assert expert_spec(UE.BlackjackBatch) == "tests.user_experts:BlackjackBatch"
    with pytest.raises(ExpertError, match="records the expert by name"):
        expert_spec(lambda s: 0)
    e = checked_expert("tests.user_experts:blackjack_policy", "blackjack")
    assert e.name == "tests.user_experts:blackjack_policy" and e.act([12, 1, 0]) == 1


def test_the_continuous_collect_names_the_episode_and_step_of_a_bad_answer():
    flips = {"n": 0}

    def late(state):
        flips["n"] += 1
        return 2 if flips["n"] < 5 else 2.5

    with pytest.raises(ExpertError, match=r"MountainCar-v0 episode 0, step 4: expert .*2\.5"):
        collect_continuous("mountain_car", late, 1, seed=0)
