"""Seeded mutation fuzzers: model files, data sets, saved archives and CLI output paths.

Each fuzzer mutates valid inputs with a seeded generator and asserts the
contract for every case:

- the command exits 0 only on valid input (what it wrote reads back), or 2
  with exactly one printable line naming the file, never a traceback (an
  exception escaping ``main`` fails the test);
- nothing is written outside the named output, and special files (a FIFO, a
  symbolic link, a device) are never replaced;
- a loader either returns what was saved or raises ``PersistenceError``;
- under a memory limit (``RLIMIT_AS``, 768 MiB, in a subprocess) a file that
  declares more than fits is refused before anything is allocated.

The default run has a few hundred cases (about 20 s); the ``slow`` tests run
ten times as many with other seeds (``make test-slow``). A failing case prints
its seed and mutation, so it can be replayed with ``FR_FUZZ_SEED``.
"""

from __future__ import annotations

import io
import json
import os
import stat
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset, RecoveryMDP, load_model
from factored_reco._names import one_line
from factored_reco.agents.persistence import (
    META_KEY,
    content_checksum,
    load_agent,
    load_solution,
    save_agent,
    save_solution,
)
from factored_reco.cli import main
from factored_reco.exceptions import PersistenceError

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "tests" / "data" / "models"
SEED = int(os.environ.get("FR_FUZZ_SEED", "0"))
#: Cases per fuzzer in the default run (the slow tests run ten times as many).
CASES = {"models": 200, "datasets": 200, "archives": 150, "paths": 60, "memory": 16}
#: The memory limit of the subprocess fuzzer (a real solve fits in it).
MEMORY_LIMIT = 768 * 2**20
#: One BLAS/OpenMP thread in the subprocesses: thread buffers count against RLIMIT_AS.
ENV = dict(
    os.environ,
    OMP_NUM_THREADS="1",
    OPENBLAS_NUM_THREADS="1",
    MKL_NUM_THREADS="1",
    PYTHONWARNINGS="ignore",
)

HOSTILE_VALUES = [
    "-1", "0", "1", "2.5", "1e400", "-1e400", "nan", "inf", "99999999999999999999",
    "1000001", '"x"', '""', '" y"', '"1"', '"a,b"', '"a=b"', '"\\u001b[31m"', '"ü"', '"\\n"',
    "[]", "{}", "[[[[1]]]]", "true", "[1, 2]", '["a", "a"]', '["zz"]', "1979-05-27",
    "{ size = 0 }", "{ low = 1.0, high = 0.0 }", '{ values = ["a", 1] }',
]  # fmt: skip
HOSTILE_NAMES = [
    "x", "a", "1", " y", "y ", "a,b", "a=b", "\\u001b[2J", "tab\\there", "ü", "action",
    "next_a", "reward", "a.b", "",
]  # fmt: skip
HOSTILE_CELLS = [
    "", " ", "-1", "5", "1.5", "nan", "inf", "1" * 25, "٣", "３", "0_3", "3\x00", "0x1",
    "true", "north", "east", "jump", '"', '"a""b"', "x" * 1000, "1e3", "+1", "−1", "\u200b1",
]  # fmt: skip


# ---------------------------------------------------------------- the contract


def _snapshot(folder: Path) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            out[str(p.relative_to(folder))] = (
                stat.S_IFMT(st.st_mode),
                st.st_size,
                st.st_mtime_ns if not stat.S_ISDIR(st.st_mode) else 0,
            )
    return out


def _run(capsys, args: list[str]) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as exc:  # argparse: usage errors exit 2 with one line
        code = exc.code
    except BaseException as exc:  # the contract: nothing escapes main
        pytest.fail(f"{args!r}: {type(exc).__name__} escaped main: {exc}")
    out = capsys.readouterr()
    return int(code), out.out, out.err


def _check_error(case: str, command: str, err: str, names: Path | str | None) -> None:
    lines = err.splitlines()
    assert len(lines) == 1, f"{case}: not one line: {err!r}"
    line = lines[0]
    assert line.startswith(f"factored-reco {command}: error: "), f"{case}: {line!r}"
    assert line.isprintable() and "Traceback" not in line, f"{case}: {line!r}"
    if names is not None:
        assert one_line(str(names)) in line, f"{case}: does not name {names}: {line!r}"


# ----------------------------------------------------------------- model files


def _mutate_toml(text: str, rng: np.random.Generator) -> tuple[str, str]:
    lines = text.splitlines()
    kind = rng.integers(9)
    i = int(rng.integers(len(lines)))
    if kind == 0:
        del lines[i]
        return "\n".join(lines), f"delete line {i}"
    if kind == 1:
        lines.insert(i, lines[int(rng.integers(len(lines)))])
        return "\n".join(lines), f"duplicate a line at {i}"
    if kind in (2, 3, 4):  # replace the value of an assignment
        assigns = [j for j, line in enumerate(lines) if "=" in line and not line.startswith("#")]
        j = assigns[int(rng.integers(len(assigns)))]
        key = lines[j].split("=", 1)[0]
        value = HOSTILE_VALUES[int(rng.integers(len(HOSTILE_VALUES)))]
        lines[j] = f"{key}= {value}"
        return "\n".join(lines), f"line {j}: {key.strip()} = {value}"
    if kind == 5:  # rename a key to a hostile name
        assigns = [j for j, line in enumerate(lines) if "=" in line and not line.startswith("#")]
        j = assigns[int(rng.integers(len(assigns)))]
        name = HOSTILE_NAMES[int(rng.integers(len(HOSTILE_NAMES)))]
        lines[j] = f'"{name}" =' + lines[j].split("=", 1)[1]
        return "\n".join(lines), f"line {j}: key {name!r}"
    if kind == 6:  # a name inside an array
        arrays = [j for j, line in enumerate(lines) if '= ["' in line]
        j = arrays[int(rng.integers(len(arrays)))]
        name = HOSTILE_NAMES[int(rng.integers(len(HOSTILE_NAMES)))]
        lines[j] = lines[j].replace('["', f'["{name}", "', 1)
        return "\n".join(lines), f"line {j}: array name {name!r}"
    raw = bytearray("\n".join(lines).encode())
    if kind == 7:  # flip bytes
        for _ in range(int(rng.integers(1, 4))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        return raw.decode("utf-8", errors="surrogateescape"), "flipped bytes"
    depth = int(rng.integers(10, 3000))
    return text + f"\nzz = {'[' * depth}{']' * depth}\n", f"nested {depth} deep"


def _model_cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    bases = [MODELS / "ok_tiny.toml", MODELS / "ok_continuous.toml", ROOT / "models" / "taxi.toml"]
    for k in range(n):
        base = bases[k % len(bases)]
        text, what = _mutate_toml(base.read_text(), rng)
        yield f"model seed={seed} case={k} base={base.name}: {what}", text


def _fuzz_models(tmp_path: Path, capsys, n: int, seed: int) -> dict[int, int]:
    codes = {0: 0, 2: 0}
    for k, (case, text) in enumerate(_model_cases(n, seed)):
        folder = tmp_path / f"m{k}"
        folder.mkdir()
        path = folder / "model.toml"
        path.write_bytes(text.encode("utf-8", errors="surrogateescape"))
        before = _snapshot(folder)
        code, out, err = _run(capsys, ["check", str(path)])
        assert code in (0, 2), f"{case}: exit {code}: {err}"
        assert _snapshot(folder) == before, f"{case}: wrote into the folder"
        if code == 2:
            _check_error(case, "check", err, path)
        else:
            # exit 0 only on a valid model: it loads, and what save() writes reads back the same
            model = load_model(path)
            again = load_model(model.save(folder / "again.toml"))
            assert again.content_hash == model.content_hash, case
        codes[code] += 1
    return codes


def test_fuzz_model_files(tmp_path, capsys):
    codes = _fuzz_models(tmp_path, capsys, CASES["models"], SEED)
    assert codes[0] > 5 and codes[2] > 30, codes  # the mutations reach both outcomes


@pytest.mark.slow
def test_fuzz_model_files_many(tmp_path, capsys):
    _fuzz_models(tmp_path, capsys, 10 * CASES["models"], SEED + 1000)


# ------------------------------------------------------------------- data sets


def _npy_bytes(arr: np.ndarray, shape=None, allow_pickle=False) -> bytes:
    buf = io.BytesIO()
    if shape is None:
        np.lib.format.write_array(buf, arr, allow_pickle=allow_pickle)
        return buf.getvalue()
    header = {
        "descr": np.lib.format.dtype_to_descr(arr.dtype),
        "fortran_order": False,
        "shape": shape,
    }
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + arr.tobytes()


def _mutate_npz(arrays: dict[str, np.ndarray], good: bytes, rng: np.random.Generator):
    kind = int(rng.integers(10))
    if kind == 0:  # flip bytes of the archive
        raw = bytearray(good)
        for _ in range(int(rng.integers(1, 6))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        return bytes(raw), "flipped archive bytes"
    if kind == 1:
        cut = int(rng.integers(len(good)))
        return good[:cut], f"truncated at {cut}"
    members = {k: _npy_bytes(v) for k, v in arrays.items()}
    key = list(arrays)[int(rng.integers(len(arrays)))]
    arr = arrays[key]
    if kind == 2:  # a value changed
        bad = arr.astype(np.int64).copy()
        flat = bad.reshape(-1)
        flat[int(rng.integers(len(flat)))] = int(rng.choice([-1, 5, 6, 99, 2**40, -(2**62)]))
        members[key] = _npy_bytes(bad)
        what = f"{key}: a value out of range"
    elif kind == 3:  # another dtype
        dtype = [np.float64, np.bool_, np.uint64, np.int8, np.float32, "U3", np.complex64][
            int(rng.integers(7))
        ]
        members[key] = _npy_bytes(arr.astype(dtype))
        what = f"{key}: dtype {np.dtype(dtype)}"
    elif kind == 4:  # another shape
        members[key] = _npy_bytes(arr.reshape(-1)[: max(1, arr.size - int(rng.integers(1, 4)))])
        what = f"{key}: shape changed"
    elif kind == 5:  # a header that lies about the shape
        rows = int(rng.choice([10**10, 10**6, 2**31 + 1, len(arr) + 1]))
        members[key] = _npy_bytes(arr, shape=(rows,) + arr.shape[1:])
        what = f"{key}: header claims {rows} rows"
    elif kind == 6:
        del members[key]
        what = f"{key}: missing"
    elif kind == 7:
        members["extra"] = _npy_bytes(np.zeros(3))
        what = "an unknown member"
    elif kind == 8:
        members[key] = _npy_bytes(np.array([object()] * len(arr), dtype=object), allow_pickle=True)
        what = f"{key}: an object array (pickle)"
    else:
        nan = arr.astype(np.float64).copy()
        nan.reshape(-1)[0] = np.nan
        members[key] = _npy_bytes(nan)
        what = f"{key}: NaN"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, content in members.items():
            zf.writestr(f"{name}.npy", content)
    return buf.getvalue(), what


def _mutate_csv(text: str, rng: np.random.Generator) -> tuple[bytes, str]:
    lines = text.splitlines()
    kind = int(rng.integers(7))
    i = int(rng.integers(1, len(lines)))
    cells = lines[i].split(",")
    if kind in (0, 1, 2):
        j = int(rng.integers(len(cells)))
        cells[j] = HOSTILE_CELLS[int(rng.integers(len(HOSTILE_CELLS)))]
        lines[i] = ",".join(cells)
        what = f"line {i + 1}, field {j}: {cells[j][:20]!r}"
    elif kind == 3:
        lines.insert(i, "" if rng.random() < 0.5 else ",,,")
        what = f"blank line at {i + 1}"
    elif kind == 4:
        header = lines[0].split(",")
        j = int(rng.integers(len(header)))
        header[j] = ["action", "action_index", "row", header[0], " x", "next_zz"][
            int(rng.integers(6))
        ]
        lines[0] = ",".join(header)
        what = f"header field {j}: {header[j]!r}"
    elif kind == 5:
        lines[i] = ",".join(cells[:-1] if rng.random() < 0.5 else cells + ["0"])
        what = f"line {i + 1}: field count"
    else:
        raw = bytearray("\n".join(lines).encode())
        raw[int(rng.integers(len(raw)))] = int(rng.choice([0xFF, 0xC3, 0x00, ord('"')]))
        return bytes(raw), "a flipped byte"
    return ("\n".join(lines) + "\n").encode(), what


@pytest.fixture(scope="module")
def small_data(taxi_data):
    return taxi_data.first_episodes(3)


def _dataset_cases(small_data, n: int, seed: int):
    rng = np.random.default_rng(seed)
    arrays = {k: getattr(small_data, k) for k in ("states", "actions", "next_states", "episode")}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    good = buf.getvalue()
    text = small_data.to_csv()
    for k in range(n):
        if k % 2 == 0:
            content, what = _mutate_npz(arrays, good, rng)
            yield f"dataset seed={seed} case={k} npz: {what}", content, ".npz"
        else:
            content, what = _mutate_csv(text, rng)
            yield f"dataset seed={seed} case={k} csv: {what}", content, ".csv"


def _fuzz_datasets(tmp_path: Path, capsys, small_data, n: int, seed: int) -> dict[int, int]:
    codes = {0: 0, 2: 0}
    for k, (case, content, suffix) in enumerate(_dataset_cases(small_data, n, seed)):
        folder = tmp_path / f"d{k}"
        folder.mkdir()
        path = folder / f"data{suffix}"
        path.write_bytes(content)
        out = folder / "sol.npz"
        before = _snapshot(folder)
        code, _, err = _run(
            capsys, ["solve", "taxi", "--data", str(path), "--abstraction", "xy", "-o", str(out)]
        )
        assert code in (0, 2), f"{case}: exit {code}: {err}"
        after = _snapshot(folder)
        if code == 2:
            _check_error(case, "solve", err, path)
            assert after == before, f"{case}: wrote a file on failure"
        else:
            assert set(after) - set(before) == {"sol.npz"}, case
            data = Dataset.load(path, "taxi")  # valid input: it loads
            assert load_solution(out, "taxi").mdp.n_abstract == 25 and len(data) > 0, case
        codes[code] += 1
    return codes


def test_fuzz_datasets(tmp_path, capsys, small_data):
    codes = _fuzz_datasets(tmp_path, capsys, small_data, CASES["datasets"], SEED)
    assert codes[0] > 5 and codes[2] > 40, codes


@pytest.mark.slow
def test_fuzz_datasets_many(tmp_path, capsys, small_data):
    _fuzz_datasets(tmp_path, capsys, small_data, 10 * CASES["datasets"], SEED + 1000)


# -------------------------------------------------------------- saved archives


META_VALUES = [None, -1, 0, 5, 1e308, "x", "", [], {}, [1], True, 2**70, 0.5]


def _mutate_archive(path: Path, rng: np.random.Generator) -> tuple[bytes, str, bool]:
    """Mutated bytes of a saved file, what changed, and whether the checksum was recomputed."""
    good = path.read_bytes()
    kind = int(rng.integers(6))
    if kind == 0:
        raw = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            raw[int(rng.integers(len(raw)))] ^= 1 << int(rng.integers(8))
        return bytes(raw), "flipped bits", False
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    meta = json.loads(content.pop(META_KEY).tobytes())
    sign = bool(rng.random() < 0.5)
    if kind in (1, 2):  # an array entry changed
        keys = sorted(content)
        key = keys[int(rng.integers(len(keys)))]
        arr = content[key].copy()
        if arr.size:
            flat = arr.reshape(-1)
            j = int(rng.integers(len(flat)))
            if arr.dtype.kind == "b":
                flat[j] = not flat[j]
            elif arr.dtype.kind == "f":
                flat[j] = [np.nan, -0.5, 1.5, flat[j] * 0.5, 0.0][int(rng.integers(5))]
            else:
                flat[j] = flat[j] + int(rng.choice([-2, -1, 1, 2]))
        content[key] = arr
        what = f"{key}: one entry"
    elif kind == 3:  # an array's dtype or shape
        keys = sorted(content)
        key = keys[int(rng.integers(len(keys)))]
        content[key] = content[key].astype(np.float32) if rng.random() < 0.5 else content[key][:-1]
        what = f"{key}: dtype or shape"
    else:  # a metadata field
        table = meta
        path_keys = []
        while isinstance(table, dict) and table and rng.random() < 0.7:
            k = sorted(table)[int(rng.integers(len(table)))]
            if not isinstance(table[k], dict):
                break
            path_keys.append(k)
            table = table[k]
        if not isinstance(table, dict) or not table:
            table, path_keys = meta, []
        k = sorted(table)[int(rng.integers(len(table)))]
        if kind == 4:
            table[k] = META_VALUES[int(rng.integers(len(META_VALUES)))]
            what = f"meta {'.'.join(path_keys + [k])} = {table[k]!r}"
        else:
            del table[k]
            what = f"meta {'.'.join(path_keys + [k])} removed"
    if sign and isinstance(meta.get("checksum"), dict):
        meta["checksum"]["digest"] = content_checksum(meta, content)
    buf = io.BytesIO()
    np.savez(buf, **{META_KEY: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}, **content)
    return buf.getvalue(), what, sign


@pytest.fixture(scope="module")
def saved_files(taxi_model, taxi_data, rainy_model, rainy_data, tmp_path_factory):
    from factored_reco import ImitationPolicy, RecoAgent

    folder = tmp_path_factory.mktemp("fuzz_saved")
    small = taxi_data.first_episodes(5)
    sol = RecoveryMDP.build(taxi_model, small, "xy").solve(0.95)
    vi = RecoveryMDP.build(rainy_model, rainy_data.first_episodes(10), "xy").solve(0.95)
    agent = RecoAgent(taxi_model, small, abstractions=["y", "xy"], seed=0)
    return [
        (save_solution(sol, folder / "sol.npz"), "solution", "taxi", sol),
        (save_solution(vi, folder / "vi.npz"), "solution", "taxi_rainy", vi),
        (save_agent(agent, folder / "agent.npz"), "agent", "taxi", agent),
        (save_agent(ImitationPolicy(seed=1).fit(small), folder / "pi.npz"), "agent", "taxi", None),
    ]


def _same_solution(a, b) -> bool:
    return all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in ("values", "distance", "policy_table")
    )


def _fuzz_archives(tmp_path: Path, saved_files, n: int, seed: int) -> dict[str, int]:
    rng = np.random.default_rng(seed)
    outcomes = {"loaded": 0, "refused": 0}
    for k in range(n):
        path, kind, model, original = saved_files[k % len(saved_files)]
        content, what, signed = _mutate_archive(path, rng)
        case = f"archive seed={seed} case={k} {path.name}: {what} (re-signed: {signed})"
        bad = tmp_path / f"a{k}.npz"
        bad.write_bytes(content)
        loader = load_solution if kind == "solution" else load_agent
        try:
            loaded = loader(bad, model)
        except PersistenceError as exc:
            assert str(exc).startswith(str(bad)) and str(exc).isprintable(), case
            outcomes["refused"] += 1
            continue
        except Exception as exc:  # the contract: one PersistenceError
            pytest.fail(f"{case}: {type(exc).__name__}: {exc}")
        outcomes["loaded"] += 1
        # loaded: without a recomputed checksum the content must be what was saved
        if not signed and original is not None:
            if kind == "solution":
                assert _same_solution(loaded, original), case
            else:
                for s, t in zip(loaded.solutions_, original.solutions_, strict=True):
                    assert _same_solution(s, t), case
        if kind == "solution":  # and in any case the values are values
            assert np.all((loaded.values >= 0) & (loaded.values <= 1)), case
    return outcomes


def test_fuzz_archives(tmp_path, saved_files):
    outcomes = _fuzz_archives(tmp_path, saved_files, CASES["archives"], SEED)
    assert outcomes["refused"] > 40, outcomes


@pytest.mark.slow
def test_fuzz_archives_many(tmp_path, saved_files):
    _fuzz_archives(tmp_path, saved_files, 10 * CASES["archives"], SEED + 1000)


# ------------------------------------------------------------- CLI output paths


def _path_world(folder: Path) -> dict[str, Path]:
    (folder / "adir").mkdir()
    os.mkfifo(folder / "fifo")
    (folder / "file.txt").write_text("old")
    (folder / "link").symlink_to(folder / "file.txt")
    (folder / "dirlink").symlink_to(folder / "adir")
    (folder / "dangling").symlink_to(folder / "nowhere")
    return {
        "existing folder": folder / "adir",
        "FIFO": folder / "fifo",
        "regular file": folder / "file.txt",
        "symbolic link": folder / "link",
        "link to a folder": folder / "dirlink",
        "dangling link": folder / "dangling",
        "under a file": folder / "file.txt" / "x",
        "new name": folder / "new",
        "new nested": folder / "a" / "b" / "c",
        "long name": folder / ("L" * 260),
        "unicode": folder / "ausgabe-größe",
        "line break": folder / "two\nlines",
        "escape code": folder / "red\x1b[31m",
        "device": Path("/dev/null"),
        "stdout": Path("-"),
        "dot": folder / ".",
        "trailing slash": Path(str(folder / "slash") + "/"),
    }


PATH_KINDS = [
    "existing folder", "FIFO", "regular file", "symbolic link", "link to a folder",
    "dangling link", "under a file", "new name", "new nested", "long name", "unicode",
    "line break", "escape code", "device", "stdout", "dot", "trailing slash",
]  # fmt: skip


def _path_cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    kinds = PATH_KINDS
    commands = ["check", "solve", "collect-npz", "collect-csv", "grid-taxi", "experiment"]
    for k in range(n):
        kind = kinds[k % len(kinds)] if k < len(kinds) else kinds[int(rng.integers(len(kinds)))]
        command = (
            commands[int(rng.integers(len(commands)))] if k >= len(kinds) or k % 3 else "solve"
        )
        yield k, kind, command


def _fuzz_paths(tmp_path: Path, capsys, data_file: Path, n: int, seed: int) -> dict[int, int]:
    codes = {0: 0, 2: 0}
    for k, kind, command in _path_cases(n, seed):
        folder = tmp_path / f"p{k}"
        folder.mkdir()
        target = _path_world(folder)[kind]
        suffix = {
            "solve": ".npz",
            "collect-npz": ".npz",
            "collect-csv": ".csv",
            "grid-taxi": ".toml",
        }
        if command in suffix and kind in (
            "new name",
            "new nested",
            "long name",
            "unicode",
            "line break",
            "escape code",
        ):
            target = target.with_name(target.name + suffix[command])
        name = command.removesuffix("-npz").removesuffix("-csv")
        args = {
            "check": ["check", "taxi", "--data", str(data_file), "-o", str(target)],
            "solve": ["solve", "taxi", "--data", str(data_file), "--abstraction", "xy", "-o", str(target)],
            "collect": ["collect", "taxi", "--trajectories", "2", "-o", str(target)],
            "grid-taxi": ["grid-taxi", str(target), "--width", "3", "--height", "2"],
            "experiment": [
                "experiment", "taxi", "--out", str(target), "--trials", "1", "--trajectories", "1",
                "--episodes", "2", "--no-progress", "--set", "agents=expert,imitation",
            ],
        }[name]  # fmt: skip
        case = f"path seed={seed} case={k}: {command} -> {kind} ({target})"
        before = _snapshot(folder)
        null_mode = os.stat("/dev/null").st_mode
        code, out, err = _run(capsys, args)
        assert code in (0, 2), f"{case}: exit {code}: {err}"
        after = _snapshot(folder)
        assert os.stat("/dev/null").st_mode == null_mode and stat.S_ISCHR(null_mode), case
        for special in ("fifo", "link", "dirlink", "dangling"):
            assert after[special] == before[special], f"{case}: {special} changed"
        if code == 2:
            _check_error(case, name, err, target)
            assert after == before, f"{case}: changed the folder on failure"
            codes[2] += 1
            continue
        codes[0] += 1
        if str(target) == "-":
            assert out and after == before, case
            continue
        changed = {p for p in set(after) | set(before) if after.get(p) != before.get(p)}
        rel = os.path.relpath(os.path.realpath(target), os.path.realpath(folder))
        assert all(
            p == rel or p.startswith(rel + os.sep) or rel.startswith(p + os.sep) or rel == "."
            for p in changed
        ), f"{case}: wrote outside the output: {sorted(changed)}"
        if name == "experiment":
            assert (Path(target) / "results.csv").is_file(), case
        else:
            assert Path(target).is_file() and not Path(target).is_symlink(), case
    return codes


def test_fuzz_cli_output_paths(tmp_path, capsys, small_data):
    data_file = small_data.save(tmp_path / "data.npz")
    codes = _fuzz_paths(tmp_path, capsys, data_file, CASES["paths"], SEED)
    assert codes[0] > 5 and codes[2] > 10, codes


@pytest.mark.slow
def test_fuzz_cli_output_paths_many(tmp_path, capsys, small_data):
    data_file = small_data.save(tmp_path / "data.npz")
    _fuzz_paths(tmp_path, capsys, data_file, 10 * CASES["paths"], SEED + 1000)


# ------------------------------------------------ under a memory limit, as real processes

MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys
    limit = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from factored_reco.cli import main
    import contextlib, io
    results = []
    for line in sys.stdin:
        args = json.loads(line)
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(args)
        except BaseException as exc:  # reported, and the test fails on it
            code = f"{type(exc).__name__}: {exc}"
        results.append([code, err.getvalue()])
    print(json.dumps(results))
    """
)


def _memory_cases(tmp_path: Path, small_data, n: int, seed: int) -> list[tuple[str, Path]]:
    """Data sets whose headers claim more than fits in the limit, and one zip bomb."""
    rng = np.random.default_rng(seed)
    arrays = {k: getattr(small_data, k) for k in ("states", "actions", "next_states")}
    cases = []
    for k in range(n):
        members = {key: _npy_bytes(v) for key, v in arrays.items()}
        path = tmp_path / f"mem{k}.npz"
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            if k == 0:  # a bomb: 2 * 10^7 rows of zeros, declared and held (640 MB, 0.6 MB on disk)
                rows = 2 * 10**7
                with zf.open("states.npy", "w", force_zip64=True) as fh:
                    fh.write(_npy_bytes(np.zeros(0, dtype=np.int64), shape=(rows, 4)))
                    chunk = bytes(1 << 24)
                    for _ in range(rows * 32 // len(chunk)):
                        fh.write(chunk)
                    fh.write(bytes(rows * 32 % len(chunk)))
                del members["states"]
                what = f"a zip bomb of {rows} rows"
            else:  # a header that claims more rows than its data holds
                key = list(arrays)[k % 3]
                rows = int(rng.choice([10**8, 10**9, 2**31, 3 * 10**7, 2**31 + 1]))
                arr = arrays[key]
                members[key] = _npy_bytes(arr, shape=(rows,) + arr.shape[1:])
                what = f"{key} header claims {rows} rows"
            for name, content in members.items():
                zf.writestr(f"{name}.npy", content)
        cases.append((f"memory seed={seed} case={k}: {what}", path))
    return cases


def test_fuzz_memory_bound_in_subprocesses(tmp_path, small_data):
    """Under RLIMIT_AS of 768 MiB (a real solve fits), files claiming more are refused with one
    line and exit 2, never a MemoryError; a few plain CLI cases run as real subprocesses too."""
    cases = _memory_cases(tmp_path, small_data, CASES["memory"], SEED)
    good = small_data.save(tmp_path / "good.npz")
    runs = [(c, p) for c, p in cases] + [("good data", good)]
    lines = "".join(
        json.dumps(
            [
                "solve",
                "taxi",
                "--data",
                str(p),
                "--abstraction",
                "xy",
                "-o",
                str(tmp_path / "s.npz"),
            ]
        )
        + "\n"
        for _, p in runs
    )
    res = subprocess.run(
        [sys.executable, "-c", MEMORY_SCRIPT, str(MEMORY_LIMIT)],
        input=lines,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=ENV,
    )
    assert res.returncode == 0, res.stderr
    results = json.loads(res.stdout)
    for (case, path), (code, err) in zip(runs, results, strict=True):
        if case == "good data":
            assert code == 0, f"a real solve under the limit: {code} {err}"
            continue
        assert code == 2, f"{case}: {code} {err}"
        _check_error(case, "solve", err, path)
    # real subprocesses: exit codes and stderr as a shell sees them
    for args, expect in (
        (["check", str(tmp_path / "nope.toml")], 2),
        (["solve", "taxi", "--data", str(cases[0][1]), "--abstraction", "xy", "-o", "-"], 2),
        (["check", "taxi", "--data", str(good), "--format", "json"], 0),
        (["solve", "taxi", "--data", str(good), "--abstraction", "xy", "-o", str(tmp_path)], 2),
    ):
        res = subprocess.run(
            [sys.executable, "-m", "factored_reco", *args],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT,
            env=ENV,
        )
        assert res.returncode == expect, (args, res.stderr)
        if expect == 2:
            _check_error(str(args), args[0], res.stderr, None)
        else:
            assert json.loads(res.stdout)["model"] == "taxi"
