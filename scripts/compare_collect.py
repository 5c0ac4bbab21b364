"""Compare the data sets ``collect`` produces at two versions of the tree, byte for byte.

Run from the repository root::

    .venv/bin/python scripts/compare_collect.py [REF]

``REF`` (default ``main``) is exported with ``git archive`` into a temporary
directory; the same producer runs once on that tree and once on the working
tree, each in its own interpreter, and every array of every data set (its
bytes, dtype and shape) and its CSV text are compared. The producer covers
the tabular ``collect`` (Taxi-v4 reset and uniform starts, epsilon-greedy,
the rainy taxi, hazard grid, slippery FrozenLake-v1), the grid taxi (a
slippery random layout), the navigation task (``collect_navigation`` and
``rollout_navigation`` with its per-episode outcomes) and the continuous taxi
(``collect_continuous`` with ``ContinuousTaxiExpert``), all at fixed seeds,
and the files ``factored-reco collect`` and ``factored-reco grid-taxi`` write
for the same domains (their CSV bytes; the navigation model names no
gymnasium id, so the command line does not collect it). The ``failed``
column that collectors write by a model's ``[failure]`` rule (a column newer
than the one loop) is left out of the CSV texts compared, so the old tree's
data sets compare with the new ones; the arrays compared are the same.
It imports each function from its current home when it exists there, else
from its old one, so both trees run their own code. Exit status 1 on any
difference.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PRODUCER = r'''
import hashlib, importlib, importlib.util, json, os, sys, warnings
# the editable install's finder would serve modules missing from the tree under test
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
import numpy as np
warnings.simplefilter("ignore")

def first(*paths):
    import importlib
    for mod, name in paths:
        try:
            return getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(paths)

collect = first(("factored_reco.data.collection", "collect"), ("factored_reco.collection", "collect"), ("factored_reco.baselines.expert", "collect"))
collect_grid_taxi = first(("factored_reco.data.collection", "collect_grid_taxi"), ("factored_reco.collection", "collect_grid_taxi"),
                          ("factored_reco.envs.grid_taxi", "collect_grid_taxi"))
collect_navigation = first(("factored_reco.data.collection", "collect_navigation"), ("factored_reco.collection", "collect_navigation"),
                           ("factored_reco.envs.navigation", "collect_navigation"))
rollout_navigation = first(("factored_reco.data.collection", "rollout_navigation"), ("factored_reco.collection", "rollout_navigation"),
                           ("factored_reco.envs.navigation", "rollout_navigation"))
NavigationExpert = first(("factored_reco.experts", "NavigationExpert"),
                         ("factored_reco.envs.navigation", "NavigationExpert"))
from factored_reco.continuous.collect import collect_continuous, load_expert
from factored_reco.envs.grid_taxi import GridTaxi
from factored_reco.envs.navigation import NavigationParams, sample_starts
from factored_reco import FactoredModel

#: The continuous-taxi expert's import path in this tree (it moved out of envs/).
EXPERT_SPEC = ("factored_reco.experts:ContinuousTaxiExpert"
               if importlib.util.find_spec("factored_reco.experts") else
               "factored_reco.envs.experts:ContinuousTaxiExpert")

def digest(arrays):
    out = {}
    for k, v in arrays.items():
        if v is None:
            out[k] = None
            continue
        v = np.ascontiguousarray(v)
        out[k] = [str(v.dtype), list(v.shape), hashlib.sha256(v.tobytes()).hexdigest()]
    return out

def without_failed(text):
    """CSV text without its ``failed`` column (absent in trees older than failure declarations)."""
    import csv as _csv, io as _io
    rows = list(_csv.reader(_io.StringIO(text)))
    if not rows or "failed" not in rows[0]:
        return text
    j = rows[0].index("failed")
    buf = _io.StringIO()
    w = _csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow(r[:j] + r[j + 1:])
    return buf.getvalue()

def data(d):
    cols = {k: getattr(d, k) for k in ("states", "actions", "next_states", "rewards",
                                         "terminated", "episode")}
    cols["explored"] = getattr(d, "explored", None)
    res = digest(cols)
    res["csv"] = hashlib.sha256(without_failed(d.to_csv()).encode()).hexdigest()
    res["source"] = d.source
    return res

lake = FactoredModel.from_dict({
    "model": {"name": "lake", "env": "FrozenLake-v1"},
    "variables": {"row": {"size": 4}, "col": {"size": 4}},
    "actions": {"names": ["left", "down", "right", "up"]},
    "dbn": {"default": {"row": ["row"], "col": ["col"]}},
})
out = {}
out["taxi_reset"] = data(collect("taxi", 40, seed=3))
out["taxi_uniform"] = data(collect("taxi", 40, seed=4, start="uniform"))
out["taxi_eps"] = data(collect("taxi", 30, seed=5, epsilon=0.3))
out["taxi_rainy"] = data(collect("taxi_rainy", 30, seed=6, max_steps=50))
out["hazard_grid"] = data(collect("hazard_grid", 30, seed=7, start="uniform"))
out["frozenlake"] = data(collect(lake, 40, seed=8))
try:
    out["taxi_empty"] = data(collect("taxi", 0, seed=0))
except Exception as exc:  # main at 8fbda94: a ValueError in identical_trajectories
    out["taxi_empty"] = f"{type(exc).__name__}: {exc}"
taxi = GridTaxi.random(width=9, height=7, n_locations=5, n_destinations=3, slip=0.2, seed=2)
out["grid_taxi"] = data(collect_grid_taxi(taxi, 50, seed=9))
out["grid_taxi_uniform"] = data(collect_grid_taxi(GridTaxi.standard(), 30, seed=10, start="uniform",
                                                  max_steps=5))
out["grid_taxi_empty"] = data(collect_grid_taxi(GridTaxi.standard(), 0, seed=0))
out["navigation"] = data(collect_navigation(NavigationExpert(), 12, seed=11))
params = NavigationParams(max_steps=15)
batch = rollout_navigation(params, NavigationExpert(params), sample_starts(params, 20, 12, "anywhere"))
out["navigation_rollout"] = digest({k: getattr(batch, k) for k in (
    "states", "actions", "next_states", "rewards", "terminated", "episode", "sources",
    "returns", "outcomes", "lengths")})
empty = rollout_navigation(params, NavigationExpert(params), np.zeros((0, 6)))
out["navigation_rollout_empty"] = digest({k: getattr(empty, k) for k in (
    "states", "actions", "next_states", "rewards", "terminated", "episode", "sources",
    "returns", "outcomes", "lengths")})
for spec in ("factored_reco.envs.experts:ContinuousTaxiExpert",
             "factored_reco.experts:ContinuousTaxiExpert"):
    try:
        expert = load_expert(spec)
    except Exception:
        continue
    d, summary = collect_continuous("continuous_taxi", expert, 6, seed=13)
    out["continuous_taxi " + spec] = data(d)
    out["continuous_taxi summary " + spec] = summary.describe()
d, _ = collect_continuous("continuous_taxi", load_expert(EXPERT_SPEC), 5, seed=14,
    reset_options={"start": "anywhere"})
out["continuous_taxi_anywhere"] = data(d)
# the command line: the same data sets as files (CSV bytes)
import contextlib, io, tempfile
from pathlib import Path
from factored_reco.cli import main
tmp = Path(tempfile.mkdtemp())
Path(tmp, "lake.toml").write_text(lake.to_toml())
commands = {
    "cli taxi": ["collect", "taxi", "--trajectories", "20", "--seed", "1"],
    "cli taxi uniform eps": ["collect", "taxi", "--trajectories", "20", "--seed", "2",
                             "--start", "uniform", "--epsilon", "0.2"],
    "cli hazard_grid": ["collect", "hazard_grid", "--trajectories", "20", "--seed", "3",
                        "--start", "uniform", "--max-steps", "30"],
    "cli frozenlake": ["collect", str(tmp / "lake.toml"), "--trajectories", "20", "--seed", "4"],
    "cli continuous_taxi": ["collect", "continuous_taxi", "--trajectories", "4", "--seed", "6",
                            "--expert", EXPERT_SPEC,
                            "--reset-option", "start=anywhere"],
}
for key, argv in commands.items():
    path = tmp / (key.replace(" ", "_") + ".csv")
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(argv + ["-o", str(path)])
    out[key] = [rc, hashlib.sha256(without_failed(path.read_text()).encode()).hexdigest()
                if path.exists() else err.getvalue()]
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    rc = main(["grid-taxi", str(tmp / "g.toml"), "--width", "7", "--height", "6", "--slip", "0.2",
               "--seed", "3", "--trajectories", "25", "--data", str(tmp / "g.csv"), "--data-seed", "4"])
# the generated model file: without the [failure] table newer trees declare (no failure)
toml = (tmp / "g.toml").read_text().replace("[failure]\n\n", "")
out["cli grid-taxi"] = [rc, hashlib.sha256(without_failed((tmp / "g.csv").read_text()).encode()).hexdigest(),
                        hashlib.sha256(toml.encode()).hexdigest()]

root = os.path.realpath(os.environ["COMPARE_ROOT"])
for name, mod in list(sys.modules.items()):
    if name.startswith("factored_reco") and getattr(mod, "__file__", None):
        assert os.path.realpath(mod.__file__).startswith(root + os.sep), (name, mod.__file__)
json.dump(out, sys.stdout, indent=1, sort_keys=True)
'''


def produce(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), COMPARE_ROOT=str(tree))
    res = subprocess.run(
        [sys.executable, "-c", PRODUCER],
        cwd=tempfile.gettempdir(),
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode:
        sys.exit(f"producer failed on {tree}:\n{res.stderr}")
    return json.loads(res.stdout)


def main() -> int:
    ref = sys.argv[1] if len(sys.argv) > 1 else "main"
    with tempfile.TemporaryDirectory() as tmp:
        tar = Path(tmp) / "old.tar"
        subprocess.run(
            ["git", "archive", "-o", str(tar), ref, "factored_reco", "models"], cwd=ROOT, check=True
        )
        old_root = Path(tmp) / "old"
        with tarfile.open(tar) as t:
            t.extractall(old_root, filter="data")
        old = produce(old_root)
    new = produce(ROOT)
    bad = 0
    # the continuous taxi is keyed by the expert path; compare each key both trees have
    for key in sorted(set(old) | set(new)):
        if key not in old or key not in new:
            print(f"only in {'new' if key in new else ref}: {key}")
            continue
        if (
            isinstance(old[key], str)
            and " in identical_trajectories" not in key
            and (old[key].split(":")[0].endswith("Error") and isinstance(new[key], dict))
        ):
            print(f"FIXED     {key}: {ref} raised {old[key]!r}, now a data set")
            continue
        same = old[key] == new[key]
        bad += not same
        h = hashlib.sha256(json.dumps(new[key], sort_keys=True).encode()).hexdigest()[:12]
        print(f"{'same' if same else 'DIFFERENT':9} {key} ({h})")
    # the expert's new path (factored_reco.experts) against its old one (envs.experts)
    for key in sorted(new):
        if "factored_reco.experts:" in key:
            was = key.replace("factored_reco.experts:", "factored_reco.envs.experts:")
            if was in old:
                same = old[was] == new[key]
                bad += not same
                print(f"{'same' if same else 'DIFFERENT':9} {key} (new) = {was} ({ref})")
    print(f"{len(set(old) & set(new))} outputs compared against {ref}: {bad} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
