"""Deployment with a supervisor: the terminal supervisor, recordings and their replay, deploy()."""

from __future__ import annotations

import io
import os
import select
import subprocess
import sys
import time

import numpy as np
import pytest

from factored_reco import (
    Dataset,
    FactoredModel,
    OptimalExpert,
    RecoAgent,
    Supervisor,
    collect,
    load_model,
)
from factored_reco.agents.deployment import deploy, make_agent
from factored_reco.agents.supervisors import RecordedSupervisor, SupervisorQuit, TerminalSupervisor
from factored_reco.cli import main
from factored_reco.envs import dynamics_for, make_env
from factored_reco.exceptions import ConfigError, DatasetError


@pytest.fixture(scope="module")
def grid_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "grid.npz"
    collect("hazard_grid", 1, seed=0).save(path)
    return path


@pytest.fixture(scope="module")
def taxi_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "taxi.npz"
    collect("taxi", 3, seed=0).save(path)
    return path


def _play(monkeypatch, capsys, script: str, *argv) -> tuple[int, str, str]:
    """``factored-reco play ...`` in this process, standard input a script."""
    monkeypatch.setattr(sys, "stdin", io.StringIO(script))
    rc = main(["play", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_terminal_answers_by_number_and_name_invalid_help_quit(
    monkeypatch, capsys, tmp_path, grid_data
):
    rec = tmp_path / "rec.npz"
    # 9: no such number; foo: no such name; ?: help; empty line; r: the start of "right";
    # 0: down by number; UP: a name in any case; q: stop
    script = "9\nfoo\n?\n\nr\n0\nUP\nq\n"
    rc, out, err = _play(
        monkeypatch,
        capsys,
        script,
        "hazard_grid",
        "--data",
        str(grid_data),
        "--agent",
        "imitation",
        "--learn",
        "none",
        "--episodes",
        "5",
        "--seed",
        "1",
        "--record",
        str(rec),
    )
    assert rc == 0, err
    assert err == "" and "Traceback" not in out
    assert "9 is not an action number (0..3 or a name: down, up, right, left" in out
    assert "'foo' is not an action" in out
    assert "this help" in out and "type an action" in out
    assert "stopped by the supervisor (quit)" in out
    # the hazard grid has no ansi render: the factored state with value names
    assert "state:   row=0, col=" in out and "goal=" in out
    assert "why:     request: the state is not in the data" in out
    assert "actions: 0 down  1 up  2 right  3 left" in out
    data = Dataset.load(rec, "hazard_grid")
    assert data.supervised is not None
    np.testing.assert_array_equal(data.actions[data.supervised], [2, 0, 1])
    # every other step is the agent's own, from a state of the data
    d0 = Dataset.load(grid_data, "hazard_grid")
    assert d0.contains(data.states[~data.supervised]).all()


@pytest.mark.parametrize(
    "typed",
    ["\u00b2", "+-1", "--2", "9" * 5000, "1_0", "\u0663", "0x1", "1e0", "\x1b[2J", "\ufffd"],
    ids=["superscript", "two-signs", "double-minus", "5000-digits", "underscore", "arabic-indic",
         "hex", "exponent", "escape-code", "replacement"],
)  # fmt: skip
def test_typed_answers_that_are_not_an_action_are_asked_again(typed):
    """``play`` crashed on typed answers such as ``²`` (``isdigit`` but not ``int``), ``+-1``,
    ``--2`` and a 5000-digit number (``int`` refuses more than 4300 digits); they are asked
    again, and the next line answers."""
    out = io.StringIO()
    sup = TerminalSupervisor("hazard_grid", input=io.StringIO(f"{typed}\n2\n"), output=out)
    assert sup.answer([1, 0, 0]) == 2
    said = out.getvalue()
    assert "is not an action" in said and "Traceback" not in said
    assert all(line.isprintable() for line in said.splitlines()), said


def test_bytes_that_are_not_text_are_asked_again():
    """An answer line that is not UTF-8 (a terminal in another encoding) is not an action;
    the supervisor never raises UnicodeDecodeError."""
    stream = io.TextIOWrapper(io.BytesIO(b"\xff\xfe\n"), encoding="utf-8")
    sup = TerminalSupervisor("hazard_grid", input=stream, output=io.StringIO())
    with pytest.raises(SupervisorQuit, match="end of input"):
        sup.answer([1, 0, 0])


def test_end_of_input_stops_cleanly(monkeypatch, capsys, grid_data):
    rc, out, err = _play(
        monkeypatch,
        capsys,
        "left\n",
        "hazard_grid",
        "--data",
        str(grid_data),
        "--agent",
        "imitation",
        "--learn",
        "none",
        "--episodes",
        "3",
    )
    assert rc == 0 and err == ""
    assert "stopped by the supervisor (end of input)" in out
    assert "1 answer(s)" in out


def test_a_recorded_play_replays_to_the_same_transitions(monkeypatch, capsys, tmp_path, taxi_file):
    rec, again, merged = tmp_path / "rec.npz", tmp_path / "again.npz", tmp_path / "more.npz"
    args = ["taxi", "--data", str(taxi_file), "--episodes", "3", "--seed", "4", "--max-steps", "30"]
    script = "east\n1\nnorth\nwest\n0\n3\nsouth\nq\n"
    rc, out, _ = _play(
        monkeypatch, capsys, script, *args, "--record", str(rec), "--save-data", str(merged)
    )
    assert rc == 0
    assert "+---------+" in out  # taxi has an ansi render
    rc, out2, err = _play(
        monkeypatch, capsys, "", *args, "--replay", str(rec), "--record", str(again)
    )
    assert rc == 0, err
    assert "replayed" in out2
    with np.load(rec) as a, np.load(again) as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    recorded = Dataset.load(rec, "taxi")
    assert recorded.n_supervised >= 1
    # --save-data: the expert data and the answers
    more = Dataset.load(merged, "taxi")
    assert len(more) == len(Dataset.load(taxi_file, "taxi")) + recorded.n_supervised
    assert more.n_supervised == recorded.n_supervised


def test_replay_that_diverges_names_the_answer(monkeypatch, capsys, tmp_path, taxi_file):
    rec = tmp_path / "rec.npz"
    args = ["taxi", "--data", str(taxi_file), "--episodes", "2", "--max-steps", "20"]
    rc, _, _ = _play(monkeypatch, capsys, "east\nq\n", *args, "--seed", "4", "--record", str(rec))
    assert rc == 0
    rc, _, err = _play(monkeypatch, capsys, "", *args, "--seed", "9", "--replay", str(rec))
    assert rc == 2
    assert "answer 1 was recorded in state (y=" in err and "the replay diverged" in err
    assert "Traceback" not in err


def test_bad_agent_name_is_one_line(monkeypatch, capsys, grid_data):
    rc, _, err = _play(
        monkeypatch, capsys, "", "hazard_grid", "--data", str(grid_data), "--agent", "dqn"
    )
    assert rc == 2
    assert err.strip().endswith(
        "(allowed: reco_safe, reco_dynamic, imitation, reco_row, reco_cell)"
    )


def test_parse_rules():
    sup = TerminalSupervisor("taxi", input=io.StringIO(), output=io.StringIO())
    assert sup.parse("2") == 2 and sup.parse(" East ") == 2 and sup.parse("dr") == 5
    assert sup.parse("p") == 4 and sup.parse("s") == 0
    assert sup.parse("6").startswith("6 is not an action number")
    assert sup.parse("-1").startswith("-1 is not an action number")
    assert sup.parse("xyz").startswith("'xyz' is not an action (0..5 or a name: south,")
    for word in ("q", "Q", "quit"):
        with pytest.raises(SupervisorQuit):
            sup.parse(word)
    model = FactoredModel.from_dict(
        {
            "variables": {"v": {"size": 2}},
            "actions": {"names": ["push", "pull", "wait"]},
            "dbn": {"default": {"v": ["v"]}},
        }
    )
    amb = TerminalSupervisor(model, input=io.StringIO(), output=io.StringIO())
    assert amb.parse("pu") == "'pu' could be push, pull; type more of the name"
    assert amb.parse("pus") == 0 and amb.parse("PULL") == 1


def test_recorded_supervisor_runs_out_then_quits():
    rec = Dataset(
        "hazard_grid",
        states=[[1, 0, 0], [1, 1, 0]],
        actions=[2, 0],
        next_states=[[1, 1, 0], [2, 1, 0]],
        supervised=[True, True],
    )
    sup = RecordedSupervisor(rec)
    assert sup.answer([1, 0, 0]) == 2 and sup.answer([1, 1, 0]) == 0
    with pytest.raises(SupervisorQuit, match="no more answers"):
        sup.answer([1, 2, 0])
    assert sup.calls == 2
    with pytest.raises(DatasetError, match="answer 1 was recorded in state"):
        RecordedSupervisor(rec).answer([4, 4, 1])


def test_deploy_with_the_scripted_expert_learns_from_answers():
    """Answers enlarge S_D: with learning, the agent needs the supervisor less than without."""
    model = load_model("hazard_grid")
    data = collect(model, 1, seed=0)
    expert = OptimalExpert(dynamics_for(model)).bind(model)
    totals = {}
    for learn in ("answer", "episode", "none"):
        agent = RecoAgent(model, data, greedy=True)
        res = deploy(agent, make_env(model), Supervisor(expert), episodes=8, seed=3, learn=learn)
        totals[learn] = sum(e["requests"] for e in res.episodes)
        assert res.transitions.n_supervised == totals[learn]
        assert len(res.episodes) == 8 and res.stopped == ""
        # the expert answers: each supervised step is the optimal action
        sup = res.transitions.supervised
        ids = res.transitions.space.encode(res.transitions.states[sup])
        np.testing.assert_array_equal(res.transitions.actions[sup], expert.actions_[ids])
        if learn != "none":
            assert agent.data_.n_visited > data.n_visited
            assert len(res.updates) >= 1
    assert totals["answer"] < totals["none"] and totals["episode"] < totals["none"]


def test_deploy_checks_its_arguments():
    model = load_model("hazard_grid")
    agent = RecoAgent(model, collect(model, 1, seed=0))
    sup = Supervisor(lambda s: np.zeros(len(s), dtype=int))
    with pytest.raises(ConfigError, match="learn must be one of answer, episode, none"):
        deploy(agent, make_env(model), sup, learn="always")
    with pytest.raises(ConfigError, match="unknown agent 'x'"):
        make_agent("x", model, collect(model, 1, seed=0))


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_play_at_a_real_terminal(tmp_path, grid_data):
    """The command under a pseudo-terminal: prompts appear, typed answers are taken, q stops."""
    master, slave = os.openpty()
    rec = tmp_path / "rec.npz"
    env = dict(os.environ, PYTHONUNBUFFERED="1", TERM="dumb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "factored_reco",
            "play",
            "hazard_grid",
            "--data",
            str(grid_data),
            "--agent",
            "imitation",
            "--learn",
            "none",
            "--episodes",
            "4",
            "--record",
            str(rec),
        ],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
        close_fds=True,
    )
    os.close(slave)
    seen = b""

    def read_until(token: bytes, timeout: float = 60.0) -> None:
        nonlocal seen
        end = time.monotonic() + timeout
        while token not in seen:
            left = end - time.monotonic()
            assert left > 0, f"no {token!r} in {seen[-500:]!r}"
            r, _, _ = select.select([master], [], [], left)
            if r:
                try:
                    chunk = os.read(master, 4096)
                except OSError:
                    chunk = b""
                assert chunk, f"the program ended before {token!r}: {seen[-500:]!r}"
                seen += chunk

    try:
        read_until(b"action? ")
        os.write(master, b"right\n")
        read_until(b"-> 2 right")
        read_until(b"action? ")
        os.write(master, b"q\n")
        read_until(b"stopped by the supervisor (quit)")
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert b"Traceback" not in seen
    data = Dataset.load(rec, "hazard_grid")
    np.testing.assert_array_equal(data.actions[data.supervised], [2])


# ------------------------------------------------ every action name is an answer

LAKE_NAMED = """\
[model]
name = "lake_named"
env = "FrozenLake-v1"
env_kwargs = {{ is_slippery = false }}

[variables]
row = {{ size = 4 }}
col = {{ size = 4 }}

[actions]
names = {names}

[dbn.default]
row = ["row"]
col = ["col"]

[abstractions]
row = ["row"]
"""


def _named_lake(tmp_path, names) -> tuple:
    model = tmp_path / "lake.toml"
    model.write_text(LAKE_NAMED.format(names="[" + ", ".join(f'"{n}"' for n in names) + "]"))
    data = tmp_path / "lake.npz"
    # one transition next to the goal: the agent asks from the start on
    Dataset(load_model(model), [[3, 2]], [2], [[3, 3]], rewards=[1.0], terminated=[True]).save(data)
    return model, data


def test_play_takes_actions_named_like_commands(monkeypatch, capsys, tmp_path):
    """The bug this guards: play reserved h, help, quit and exit, so a task whose actions are
    named that way could not be answered. FrozenLake-v1 with its actions named h, quit, help, ?."""
    model, data = _named_lake(tmp_path, ["h", "quit", "help", "?"])
    rec = tmp_path / "rec.npz"
    script = "quit\nh\n?\nhelp\n:help\nQUIT\n#3\n:quit\n"
    argv = [str(model), "--data", str(data), "--agent", "imitation", "--learn", "none",
            "--episodes", "20", "--record", str(rec)]  # fmt: skip
    rc, out, err = _play(monkeypatch, capsys, script, *argv)
    assert rc == 0 and err == "", err
    assert "action? (name or number; :help, :quit) " in out
    assert "-> 1 quit" in out and "-> 0 h" in out and "-> 3 ?" in out and "-> 2 help" in out
    assert "this help" in out and "stopped by the supervisor (quit)" in out
    recorded = Dataset.load(rec, model)
    np.testing.assert_array_equal(recorded.actions[recorded.supervised], [1, 0, 3, 2, 1, 3])


def test_a_bare_command_word_that_starts_an_action_name_is_asked_about(
    monkeypatch, capsys, tmp_path
):
    """``q`` on a task with an action ``quack``: never a silent pick of the action or the command."""
    model, data = _named_lake(tmp_path, ["quack", "hop", "right", "up"])
    argv = [str(model), "--data", str(data), "--agent", "imitation", "--learn", "none"]
    rc, out, err = _play(monkeypatch, capsys, "q\nh\nqu\n:q\n", *argv)
    assert rc == 0 and err == "", err
    assert (
        "'q' could be the action quack or the command :quit; type more of the name, or :quit" in out
    )
    assert "'h' could be the action hop or the command :help" in out
    assert "-> 0 quack" in out and "stopped by the supervisor (quit)" in out


def test_a_command_spelling_taken_by_an_action_is_shown_by_its_next_spelling(tmp_path):
    model = FactoredModel.from_dict(
        {"variables": {"v": {"size": 2}}, "actions": {"names": [":quit", ":help", "go"]}}
    )
    sup = TerminalSupervisor(model, input=io.StringIO(), output=io.StringIO())
    assert (sup.command("quit"), sup.command("help")) == (":q", ":h")
    assert sup.parse(":quit") == 0 and sup.parse(":help") == 1
    assert "this help" in sup.parse(":h")
    with pytest.raises(SupervisorQuit):
        sup.parse(":q")


@pytest.mark.parametrize("text", ["²", "+-1", "--2", "9" * 5000, "٣", "-1", "#99"])
def test_odd_numbers_are_asked_again(text):
    """Typed answers that look like numbers but are not action indices: a message, never a traceback."""
    sup = TerminalSupervisor("hazard_grid", input=io.StringIO(), output=io.StringIO())
    got = sup.parse(text)
    assert isinstance(got, str) and "not an action" in got and len(got) < 300
