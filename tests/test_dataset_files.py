"""Data set files: damaged archives, lying ``.npy`` headers, zip bombs and malformed CSV
fields are one ``DatasetError`` naming the file, line and column."""

from __future__ import annotations

import io
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from factored_reco import Dataset
from factored_reco.exceptions import (
    DatasetError,
)
from tests.clitools import ENV, one_error_line


def _valid_csv(taxi_data) -> list[str]:
    return taxi_data.select(np.arange(5)).to_csv().splitlines()


def _npy(shape, dtype="<i8", data=b"") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + data


def test_datasets_damaged_files_are_one_error(tmp_path, taxi_data):
    """a corrupt deflate stream (zlib.error), a 2-byte file ``PK`` (reported as
    "object arrays"), a truncated archive, a directory named like a data set."""
    good = taxi_data.save(tmp_path / "good.npz").read_bytes()
    damaged = bytearray(good)
    damaged[120:180] = bytes(60)
    cases = {
        "deflate.npz": bytes(damaged),
        "pk.npz": b"PK",
        "cut.npz": good[: len(good) // 3],
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(
            DatasetError, match=rf"{name}: not a readable \.npz file \(damaged zip archive"
        ):
            Dataset.load(tmp_path / name, "taxi")
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(DatasetError, match=r"dir\.npz: is a directory, not a data set file"):
        Dataset.load(tmp_path / "dir.npz", "taxi")


def test_datasets_declared_shapes_are_checked_before_reading(tmp_path):
    """an .npy header claiming 10^10 rows with 64 bytes of data allocated
    gigabytes before failing."""
    for name, shape, extra in (
        ("liar.npz", (10**10, 4), "declares 10000000000 rows; at most 2147483648"),
        (
            "short.npz",
            (1000, 4),
            r"declares shape \(1000, 4\) of int64 \(32000 bytes\) but the archive holds 64",
        ),
    ):
        with zipfile.ZipFile(tmp_path / name, "w") as zf:
            for key in ("states", "actions", "next_states"):
                zf.writestr(f"{key}.npy", _npy(shape, data=bytes(64)))
        with pytest.raises(DatasetError, match=extra):
            Dataset.load(tmp_path / name, "taxi")


def test_datasets_zip_bomb_under_a_memory_limit(tmp_path, taxi_data):
    """a 6 MB zip bomb allocated gigabytes. Under ``ulimit -v`` 768 MiB, which a
    real solve fits in, a 4 MB archive declaring 720 MB of arrays is refused against the
    memory available, before any array is read."""
    rows = 10_000_000
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key, shape in (("states", (rows, 4)), ("next_states", (rows, 4)), ("actions", (rows,))):
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                fh.write(_npy(shape))
                total = int(np.prod(shape)) * 8
                chunk = bytes(1 << 24)
                for _ in range(total // len(chunk)):
                    fh.write(chunk)
                fh.write(bytes(total % len(chunk)))
    assert path.stat().st_size < 8 * 2**20
    good = taxi_data.save(tmp_path / "good.npz")

    def solve_under_limit(data: Path) -> subprocess.CompletedProcess:
        code = textwrap.dedent(
            f"""
            import resource, sys
            resource.setrlimit(resource.RLIMIT_AS, (768 * 2**20, 768 * 2**20))
            from factored_reco.cli import main
            sys.exit(main(["solve", "taxi", "--data", {str(data)!r}, "--abstraction", "xy",
                           "-o", {str(tmp_path / "s.npz")!r}]))
            """
        )
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV
        )

    assert solve_under_limit(good).returncode == 0
    res = solve_under_limit(path)
    assert res.returncode == 2, res.stderr
    line = one_error_line(res.stderr, "solve")
    assert "bomb.npz: the arrays need 687 MiB, and checking them about as much again" in line
    assert "memory available" in line


@pytest.mark.parametrize(
    "field,message",
    [
        ("1" * 20, r"line 3, column x: '11111111111111111111' is not an integer"),
        ("٣", r"line 3, column x: '٣' is not an integer \(ASCII digits\)"),
        ("３", r"line 3, column x: '３' is not an integer"),
        ("0_3", r"line 3, column x: '0_3' is not an integer"),
        ("3\x00", r"line 3, column x: '3\\x00' is not an integer"),
        ("x" * 200_000, r"line 3: not valid CSV \(field larger than field limit"),
    ],
    ids=["20-digits", "arabic-indic", "fullwidth", "underscore", "nul", "huge-field"],
)
def test_datasets_csv_fields(taxi_data, field, message):
    """a 20-digit integer (OverflowError), a 200,000-character field (_csv.Error),
    and ``٣``, ``３``, ``0_3``, ``3\\0`` read as 3."""
    lines = _valid_csv(taxi_data)
    cells = lines[2].split(",")
    cells[1] = field
    lines[2] = ",".join(cells)
    with pytest.raises(DatasetError, match=message):
        Dataset.from_csv("\n".join(lines) + "\n", "taxi", source="d.csv")


def test_datasets_csv_line_numbers_count_blank_lines(taxi_data):
    """the CSV line number was off by one after a blank line."""
    lines = _valid_csv(taxi_data)
    cells = lines[3].split(",")
    cells[1] = "zz"
    text = "\n".join([lines[0], lines[1], "", lines[2], ",".join(cells)]) + "\n"
    with pytest.raises(DatasetError, match=r"d\.csv: line 5, column x: 'zz'"):
        Dataset.from_csv(text, "taxi", source="d.csv")
    cells[1] = "9"
    text = "\n".join([lines[0], "", "", lines[1], ",".join(cells)]) + "\n"
    with pytest.raises(DatasetError, match=r"d\.csv: line 5: states\[1, 1\] \(x\) = 9 is outside"):
        Dataset.from_csv(text, "taxi", source="d.csv")


def test_datasets_unsigned_values_are_not_wrapped():
    """a uint64 of 2^64-1 was reported as -1."""
    big = np.array([[2**64 - 1, 0, 0, 0]], dtype=np.uint64)
    with pytest.raises(
        DatasetError, match=r"states\[0, 0\] \(y\) = 18446744073709551615 is outside"
    ):
        Dataset("taxi", big, [0], [[0, 0, 0, 0]])
    with pytest.raises(DatasetError, match=r"actions\[0\] = 18446744073709551615 does not fit"):
        Dataset("taxi", [[0, 0, 0, 0]], np.array([2**64 - 1], dtype=np.uint64), [[0, 0, 0, 0]])
    ok = Dataset(
        "taxi",
        np.array([[1, 2, 3, 0]], dtype=np.uint8),
        np.array([2], dtype=np.uint64),
        [[1, 3, 3, 0]],
    )
    assert ok.states.dtype == np.int64 and ok.actions.tolist() == [2]
