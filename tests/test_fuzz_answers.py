"""Fuzzing a person's answers: what ``play`` reads at the terminal, and recorded answer files.

- Typed answers: random lines (numbers in every script, signs, huge numbers,
  control codes, prefixes of action names, bytes that are not UTF-8) go to a
  :class:`~factored_reco.agents.supervisors.TerminalSupervisor`. Each line is
  either an action (exactly the one a reference reading of the documented rule
  gives: ASCII digits with one optional sign, a name in any case, or an
  unambiguous start of one) or asked again with a printable message; ``q`` stops.
  Nothing raises.
- Answer files: recordings that ``play --replay`` and ``RecoAgent.update`` read,
  mutated (bytes, arrays, flags, another model's data); each is replayed or
  refused with one line naming the file, never a traceback.
"""

from __future__ import annotations

import io
import re
import sys
import zipfile

import numpy as np
import pytest

from factored_reco import Dataset, RecoAgent, load_model
from factored_reco.agents.supervisors import SupervisorQuit, TerminalSupervisor
from factored_reco.cli import main
from factored_reco.exceptions import FactoredRecoError
from tests.fuzzkit import SEED, Tally, one_line_error

_NUMBER = re.compile(r"[+-]?[0-9]+", re.ASCII)
PIECES = [
    "0", "1", "5", "6", "-1", "+2", "²", "٣", "３", "+-1", "--2", "1_0", "0x1", "1e0", "9" * 5000,
    " ", "\t", "\x1b[2J", "\x00", "\ufffd", "\u200b", "n", "no", "NORTH", "so", "s", "e", "w",
    "p", "d", "dropoff", "pickup", "east", "west", "?", "help", "h", "jump", "", "north ",
    "ü", "\U0001f695", "'", '"', "\\", "q",
]  # fmt: skip


def reference_answer(text: str, actions: list[str]):
    """The documented reading of one line: an action index, ``"ask"`` again, or ``"quit"``."""
    t = text.strip()
    low = t.lower()
    if low in ("q", "quit", "exit"):
        return "quit"
    if low in ("?", "h", "help") or not t:
        return "ask"
    if _NUMBER.fullmatch(t):
        digits = t.lstrip("+-").lstrip("0") or "0"
        if (
            len(digits) <= 4
            and int(digits) < len(actions)
            and not (t.startswith("-") and int(digits))
        ):
            return int(digits)
        return "ask"
    exact = [i for i, a in enumerate(actions) if a.lower() == low]
    if exact:
        return exact[0]
    start = [i for i, a in enumerate(actions) if a.lower().startswith(low)]
    return start[0] if len(start) == 1 else "ask"


def _lines(rng: np.random.Generator, n: int) -> list[str]:
    out = list(PIECES)
    while len(out) < n:
        k = int(rng.integers(1, 4))
        out.append("".join(PIECES[int(rng.integers(len(PIECES)))] for _ in range(k)))
    return out[:n]


def _fuzz_typed(n: int, seed: int) -> Tally:
    tally = Tally("answers: typed at the terminal", seed)
    rng = np.random.default_rng(seed)
    for model_name in ("taxi", "hazard_grid"):
        actions = list(load_model(model_name).actions)
        sup = TerminalSupervisor(model_name, input=io.StringIO(), output=io.StringIO())
        for text in _lines(rng, n):
            case = f"{model_name} typed {text[:30]!r}"
            want = reference_answer(text, actions)
            try:
                got = sup.parse(text)
            except SupervisorQuit:
                got = "quit"
            except Exception as exc:
                tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
                continue
            if isinstance(got, str) and got != "quit":
                printable = all(line.isprintable() for line in got.splitlines())
                got, ok = "ask", printable and len(got) < 600
                if not ok:
                    tally.add(
                        "wrong answer", case, f"message not one short printable text: {got!r}"
                    )
                    continue
            outcome = "clean error" if got == "ask" else "right answer"
            tally.add(
                outcome if got == want else "wrong answer", case, f"got {got!r}, want {want!r}"
            )
    # a whole session on a stream with bytes that are not UTF-8 ends cleanly
    for _ in range(8):
        raw = bytes(rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8))
        stream = io.TextIOWrapper(io.BytesIO(raw + b"\n2\n"), encoding="utf-8")
        sup = TerminalSupervisor("hazard_grid", input=stream, output=io.StringIO())
        try:
            a = sup.answer([1, 0, 0])
            tally.add("right answer" if a in range(4) else "wrong answer", f"bytes {raw!r}", str(a))
        except SupervisorQuit:
            tally.add("clean error", f"bytes {raw!r}")
        except Exception as exc:
            tally.add("traceback", f"bytes {raw!r}", f"{type(exc).__name__}: {exc}")
    return tally


def test_fuzz_typed_answers():
    _fuzz_typed(150, SEED).check(at_least={"clean error": 50, "right answer": 30})


@pytest.mark.slow
def test_fuzz_typed_answers_many():
    _fuzz_typed(3000, SEED + 1000).check()


# ---------------------------------------------------------------------- answer files


@pytest.fixture(scope="module")
def recording(tmp_path_factory, taxi_data):
    """A recording of ``play`` on taxi (its answers typed), and the data it was made with."""
    folder = tmp_path_factory.mktemp("answers")
    data = taxi_data.select(np.arange(40)).save(folder / "d.npz")
    old = sys.stdin
    sys.stdin = io.StringIO("0\n1\n2\n3\n" * 20)
    try:
        code = main(
            [
                "play", "taxi", "--data", str(data), "--agent", "imitation", "--episodes", "2",
                "--max-steps", "4", "--record", str(folder / "rec.npz"), "--seed", "3",
            ]
        )  # fmt: skip
    finally:
        sys.stdin = old
    assert code == 0
    return folder / "rec.npz", data


def _mutate_recording(
    rec: Dataset, good: bytes, rng: np.random.Generator, other
) -> tuple[bytes, str]:
    kind = int(rng.integers(7))
    arrays = {
        k: getattr(rec, k)
        for k in (
            "states",
            "actions",
            "next_states",
            "rewards",
            "terminated",
            "episode",
            "supervised",
        )
        if getattr(rec, k) is not None
    }
    if kind == 0:  # flipped bytes
        raw = bytearray(good)
        for _ in range(int(rng.integers(1, 6))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        return bytes(raw), "flipped bytes"
    if kind == 1:  # truncated
        return good[: int(rng.integers(1, len(good)))], "truncated"
    if kind == 2:  # an action out of range, or negative
        a = arrays["actions"].copy()
        a[int(rng.integers(len(a)))] = int(rng.choice([-1, 6, 2**40]))
        arrays["actions"] = a
        what = "an action out of range"
    elif kind == 3:  # supervised flags of another length, or not booleans
        broken = [np.ones(1, dtype=bool), np.full(len(arrays["actions"]), 2)]
        arrays["supervised"] = broken[int(rng.integers(2))]
        what = "supervised flags broken"
    elif kind == 4:  # another model's transitions
        return other, "another model's recording"
    elif kind == 5:  # no answers at all
        arrays["supervised"] = np.zeros(len(arrays["actions"]), dtype=bool)
        what = "no answers"
    else:  # answers in other states (a recording of another run)
        s = arrays["states"].copy()
        s[:, 1] = (s[:, 1] + 1) % 5
        arrays["states"] = s
        what = "answers in other states"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in arrays.items():
            inner = io.BytesIO()
            np.save(inner, np.asarray(v), allow_pickle=False)
            zf.writestr(f"{k}.npy", inner.getvalue())
    return buf.getvalue(), what


def _fuzz_answer_files(tmp_path, capsys, recording, n: int, seed: int) -> Tally:
    tally = Tally("answers: recorded answer files", seed)
    rng = np.random.default_rng(seed)
    rec_path, data = recording
    rec = Dataset.load(rec_path, "taxi")
    good = rec_path.read_bytes()
    other = Dataset("hazard_grid", [[1, 0, 0]], [2], [[1, 1, 0]], supervised=[True])
    other_bytes = other.save(tmp_path / "other.npz").read_bytes()
    agent = RecoAgent("taxi", Dataset.load(data, "taxi"), abstractions=["xy"], seed=0)
    for k in range(n):
        content, what = _mutate_recording(rec, good, rng, other_bytes)
        path = tmp_path / f"r{k}.npz"
        path.write_bytes(content)
        case = f"answer file seed={seed} case={k}: {what}"
        args = [
            "play", "taxi", "--data", str(data), "--agent", "imitation", "--episodes", "2",
            "--max-steps", "4", "--replay", str(path), "--seed", "3",
        ]  # fmt: skip
        try:
            code = main(args)
        except BaseException as exc:
            tally.add("traceback", case, f"{type(exc).__name__}: {exc}")
            continue
        err = capsys.readouterr().err
        if code == 2 and one_line_error(err, "play") and path.name in err:
            tally.add("clean error", case)
        elif code == 0:  # replayed (a data set has no checksum), or stopped when they ran out
            tally.add("right answer", case)
        else:
            tally.add("traceback" if "Traceback" in err else "wrong answer", case, err[-300:])
        # the same file as answers for an agent's update
        try:
            answers = Dataset.load(path, "taxi")
        except FactoredRecoError:
            continue
        try:
            agent.update(
                answers.select(answers.supervised) if answers.supervised is not None else answers
            )
            tally.add("right answer", case + " (update)")
        except FactoredRecoError:
            tally.add("clean error", case + " (update)")
        except Exception as exc:
            tally.add("traceback", case + " (update)", f"{type(exc).__name__}: {exc}")
    return tally


def test_fuzz_answer_files(tmp_path, capsys, recording):
    _fuzz_answer_files(tmp_path, capsys, recording, 30, SEED).check(at_least={"clean error": 10})


@pytest.mark.slow
def test_fuzz_answer_files_many(tmp_path, capsys, recording):
    _fuzz_answer_files(tmp_path, capsys, recording, 300, SEED + 1000).check()
