"""Write the malformed data sets of ``tests/data/datasets/`` (run from the repository root).

Each file breaks one rule of the data-set format (DESIGN.md, "Data set"); the
tabular ones are for the bundled ``taxi`` model (variables y, x, passenger,
destination with 5, 5, 5, 4 values; 6 actions), the ``continuous_*`` ones for
``tests/data/models/ok_continuous.toml`` (px in [0, 10], py in [-1, 1]).
``tests/test_bad_inputs.py`` lists what each must raise.

The ``.npz`` files are written member by member with a fixed time stamp, so
rerunning the script reproduces them byte for byte::

    .venv/bin/python tests/data/make_bad_datasets.py
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "datasets"

HEADER = "y,x,passenger,destination,action,next_y,next_x,next_passenger,next_destination"


def good() -> dict[str, np.ndarray]:
    """Three valid taxi transitions (east, east, south along row 0)."""
    return {
        "states": np.array([[0, 0, 0, 1], [0, 1, 0, 1], [0, 2, 0, 1]], dtype=np.int64),
        "actions": np.array([2, 2, 0], dtype=np.int64),
        "next_states": np.array([[0, 1, 0, 1], [0, 2, 0, 1], [1, 2, 0, 1]], dtype=np.int64),
    }


def with_(**changes) -> dict[str, np.ndarray]:
    arrays = good()
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    return arrays


def continuous(**changes) -> dict[str, np.ndarray]:
    arrays = {
        "states": np.array([[1.0, 0.0], [2.0, 0.5]]),
        "actions": np.array([0, 1], dtype=np.int64),
        "next_states": np.array([[2.0, 0.5], [3.0, 0.25]]),
    }
    arrays.update(changes)
    return arrays


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """What ``np.savez`` writes (uncompressed), but reproducible: fixed member time stamps."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, arr in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=True)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(2021, 1, 1, 0, 0, 0))
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def npz_cases() -> dict[str, dict[str, np.ndarray]]:
    g = good()
    return {
        # keys
        "missing_states": with_(states=None),
        "missing_next_states": with_(next_states=None),
        "missing_actions": with_(actions=None),
        "unknown_key": with_(reward=np.zeros(3)),  # the key is `rewards`
        # shapes
        "states_1d": with_(states=g["states"][:, 0].copy()),
        "states_wrong_k": with_(states=g["states"][:, :3].copy()),
        "next_states_wrong_k": with_(next_states=np.zeros((3, 5), dtype=np.int64)),
        "states_3d": with_(states=g["states"][:, :, None].copy()),
        "actions_2d": with_(actions=g["actions"][:, None].copy()),
        # lengths
        "next_states_fewer_rows": with_(next_states=g["next_states"][:2].copy()),
        "actions_length_mismatch": with_(actions=np.array([2, 2], dtype=np.int64)),
        "rewards_length_mismatch": with_(rewards=np.zeros(4)),
        "episode_length_mismatch": with_(episode=np.zeros(2, dtype=np.int64)),
        # dtypes
        "states_float": with_(states=g["states"].astype(np.float64)),
        "states_bool": with_(states=g["states"] > 0),
        "states_string": with_(states=g["states"].astype(str)),
        "states_complex": with_(states=g["states"].astype(np.complex128)),
        "actions_float": with_(actions=np.array([2.0, 2.0, 0.0])),
        "actions_bool": with_(actions=np.array([True, True, False])),
        "rewards_string": with_(rewards=np.array(["a", "b", "c"])),
        "episode_float": with_(episode=np.array([0.0, 0.0, 0.5])),
        "terminated_float": with_(terminated=np.array([0.0, 0.0, 1.0])),
        # values
        "states_out_of_domain": with_(states=np.array([[0, 0, 0, 1], [0, 7, 0, 1], [0, 2, 0, 1]])),
        "states_negative": with_(states=np.array([[0, 0, 0, 1], [0, 1, 0, 1], [0, 2, -1, 1]])),
        "next_states_out_of_domain": with_(
            next_states=np.array([[0, 1, 0, 1], [0, 2, 0, 4], [1, 2, 0, 1]])
        ),
        "actions_negative": with_(actions=np.array([2, -1, 0])),
        "actions_out_of_range": with_(actions=np.array([2, 2, 6])),
        "rewards_nan": with_(rewards=np.array([-1.0, np.nan, -1.0])),
        "rewards_inf": with_(rewards=np.array([-1.0, -1.0, np.inf])),
        "terminated_not_boolean": with_(terminated=np.array([0, 2, 1])),
        "failed_not_boolean": with_(failed=np.array([0, 0, 3])),
        # pickle
        "object_states": with_(
            states=np.array([[0, 0, 0, 1], [0, 1, 0, 1], [0, 2, 0, None]], dtype=object)
        ),
        "object_actions": with_(actions=np.array(["east", "east", "south"], dtype=object)),
        # continuous model
        "continuous_nan": continuous(states=np.array([[1.0, 0.0], [np.nan, 0.5]])),
        "continuous_inf": continuous(next_states=np.array([[2.0, 0.5], [3.0, -np.inf]])),
        "continuous_out_of_bounds": continuous(states=np.array([[1.0, 0.0], [2.0, 1.5]])),
        "continuous_wrong_k": continuous(states=np.array([[1.0], [2.0]])),
    }


def raw_cases() -> dict[str, bytes]:
    """Files whose bytes are broken (not a data set at all, or not what they claim)."""
    member = io.BytesIO()
    np.lib.format.write_array(member, good()["states"])
    whole = npz_bytes(good())
    return {
        "empty.npz": b"",
        "not_a_zip.npz": b"this is a text file, not a zip archive of .npy arrays\n",
        "npy_renamed.npz": member.getvalue(),  # a single .npy array saved under an .npz name
        "truncated.npz": whole[: len(whole) // 2],
        "data.txt": (HEADER + "\n0,0,0,1,2,0,1,0,1\n").encode(),
        "csv_not_utf8.csv": (HEADER + "\n0,0,0,1,2,0,1,0,1\n").encode() + b"# caf\xe9\n",
    }


def csv_cases() -> dict[str, str]:
    row = "0,0,0,1,2,0,1,0,1"
    return {
        "csv_empty.csv": "",
        "csv_unknown_column.csv": HEADER.replace("y,", "row,", 1) + "\n" + row + "\n",
        "csv_missing_column.csv": HEADER.replace(",next_destination", "")
        + "\n"
        + row.rsplit(",", 1)[0]
        + "\n",
        "csv_duplicate_column.csv": HEADER + ",episode,episode\n" + row + ",0,0\n",
        "csv_not_a_number.csv": HEADER + "\n" + row + "\n0,abc,0,1,2,0,1,0,1\n",
        "csv_float_in_discrete.csv": HEADER + "\n" + row + "\n0,1.5,0,1,2,0,1,0,1\n",
        "csv_unknown_action.csv": HEADER + "\n" + row + "\n0,1,0,1,jump,0,2,0,1\n",
        "csv_negative_action.csv": HEADER + "\n" + row + "\n0,1,0,1,-1,0,2,0,1\n",
        "csv_field_count.csv": HEADER + "\n" + row + "\n0,1,0,1,2,0,2,0\n",
        "csv_out_of_domain.csv": HEADER + "\n" + row + "\n0,9,0,1,2,0,2,0,1\n",
        "csv_bad_terminated.csv": HEADER + ",terminated\n" + row + ",maybe\n",
        "csv_bad_failed.csv": HEADER + ",failed\n" + row + ",cliff\n",
        "csv_bad_reward.csv": HEADER + ",reward\n" + row + ",-1\n" + row + ",lots\n",
        "continuous_csv_nan.csv": "px,py,action,next_px,next_py\n1.0,0.0,0,2.0,0.5\nnan,0.5,1,3.0,0.25\n",
    }


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for old in OUT.iterdir():
        old.unlink()
    for name, arrays in npz_cases().items():
        (OUT / f"{name}.npz").write_bytes(npz_bytes(arrays))
    for name, data in raw_cases().items():
        (OUT / name).write_bytes(data)
    for name, text in csv_cases().items():
        (OUT / name).write_text(text, encoding="utf-8")
    # a valid CSV saved by a spreadsheet: UTF-8 with a byte-order mark
    (OUT / "ok_bom.csv").write_bytes(
        "\ufeff".encode() + (HEADER + "\n0,0,0,1,2,0,1,0,1\n").encode()
    )
    (OUT / "ok_taxi.npz").write_bytes(npz_bytes(good()))
    print(f"wrote {len(list(OUT.iterdir()))} files to {OUT}")


if __name__ == "__main__":
    main()
