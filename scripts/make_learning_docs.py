"""Regenerate the examples and tables of docs/learning-the-dbn.md from real code output.

Usage (from the repository root)::

    .venv/bin/python scripts/make_learning_docs.py          # everything (about ten minutes)
    .venv/bin/python scripts/make_learning_docs.py --quick  # the measured tables on a smaller grid
    .venv/bin/python scripts/make_learning_docs.py --examples-only

It runs the ``factored-reco`` CLI in a scratch folder whose ``models`` links to
the repository's (so the paths shown are the ones a user types), then the
measurements of ``scripts/measure_learning.py``, and replaces every block
between ``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->`` in the
page; nothing else is edited.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "learning-the-dbn.md"
PY = sys.executable
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT))


def run(cmd: list[str], cwd: Path) -> str:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    out = subprocess.run(
        [PY, "-m", "factored_reco", *cmd], cwd=cwd, capture_output=True, text=True, env=env
    )
    if out.returncode != 0:
        raise SystemExit(f"factored-reco {' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    return out.stdout


def table_block(text: str, header: str) -> str:
    """The lines of a learned model file from ``[header]`` to the next table."""
    i = text.index(f"[{header}]")
    j = text.find("\n[", i + 1)
    return text[i : j if j >= 0 else len(text)].strip()


def node_block(text: str, node_line: str, action: str) -> str:
    """One action's evidence lines under the comment block that starts with ``node_line``."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"# {node_line}"))
    out = [lines[start]]
    i = start + 1
    while not lines[i].startswith(f"#   {action} "):
        i += 1
    out.append(lines[i])
    i += 1
    while lines[i].startswith("#     "):
        out.append(lines[i])
        i += 1
    out.append("# ...")
    while lines[i].startswith("#"):
        i += 1
    out.append(lines[i])
    return "\n".join(out)


#: gymnasium's FrozenLake-v1 on its 8x8 map: the variables and the actions, no DBN.
LAKE8 = """\
[model]
name = "frozen_lake8"
env = "FrozenLake-v1"
env_kwargs = { map_name = "8x8", is_slippery = false }

[variables]
row = { size = 8 }
col = { size = 8 }

[actions]
names = ["left", "down", "right", "up"]
"""

#: The commands of the FrozenLake example, as the page shows them.
LAKE_COMMANDS = [
    [
        "collect",
        "frozen_lake8.toml",
        "--trajectories",
        "20",
        "--seed",
        "0",
        "-o",
        "lake_expert.npz",
    ],
    ["collect", "frozen_lake8.toml", "--trajectories", "2000", "--seed", "1", "--epsilon", "1"]
    + ["--max-steps", "100", "-o", "lake_explore.npz"],
    ["learn-dbn", "frozen_lake8.toml", "--data", "lake_expert.npz", "--explore"]
    + ["lake_explore.npz", "-o", "lake_learned.toml"],
]


def lake_blocks(work: Path) -> dict[str, str]:
    """The FrozenLake example: the commands, what learn-dbn prints, and the check against P."""
    import gymnasium as gym

    from factored_reco import load_model
    from tests.reference import true_dbn

    (work / "frozen_lake8.toml").write_text(LAKE8)
    outputs = [run(cmd, work) for cmd in LAKE_COMMANDS]
    strict = run([*LAKE_COMMANDS[-1][:-2], "--min-coverage", "1", "-o", "strict.toml"], work)
    commands = "\n".join("factored-reco " + " ".join(cmd) for cmd in LAKE_COMMANDS)
    learned = load_model(work / "lake_learned.toml")
    env = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False)
    desc = env.unwrapped.desc.ravel()
    live = [i for i in range(len(desc)) if desc[i] in (b"S", b"F")]
    ends = ("reward", "terminal", "failure")
    nodes = list(range(learned.n_variables)) + list(ends)
    truth = true_dbn(learned, env.unwrapped.P, live, nodes=nodes)

    def parents(node, action):
        dbn = learned.dbn
        return dbn.end_parents(node, action) if node in ends else dbn.parents(node, action)

    equal = [(a, n) for (a, n), ps in truth.items() if set(parents(n, a)) == set(ps)]
    lines = [
        f"{len(equal)} of {len(truth)} parent sets (per action: row', col', the reward, the "
        f"episode end, the failure) equal gymnasium's P (over the {len(live)} cells an episode "
        "can be in)"
    ]
    for (a, n), ps in sorted(truth.items()):
        shown = n if n in ends else f"{n}'"
        lines.append(
            f"  {shown} under {a}: learned [{', '.join(parents(n, a))}], P [{', '.join(ps)}]"
        )
    if len(equal) != len(truth):
        raise SystemExit(
            "the FrozenLake example no longer recovers every parent set:\n" + "\n".join(lines)
        )
    return {
        "lake-commands": "```sh\ncat > frozen_lake8.toml <<'EOF'\n"
        + LAKE8
        + "EOF\n"
        + commands
        + "\n```",
        "lake-run": "```text\n" + outputs[-1].strip() + "\n```",
        "lake-check": "```text\n" + "\n".join(lines) + "\n```",
        "lake-strict": "```text\n" + "\n".join(strict.strip().splitlines()[:4]) + "\n...\n```",
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--examples-only", action="store_true", help="leave the measured tables as they are"
    )
    args = p.parse_args()
    blocks: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "models").symlink_to(ROOT / "models")
        run(
            [
                "collect",
                "models/taxi.toml",
                "--trajectories",
                "100",
                "--seed",
                "0",
                "-o",
                "expert.npz",
            ],
            work,
        )
        explore = ["--trajectories", "2000", "--seed", "1", "--start", "uniform", "--epsilon", "1"]
        run(
            ["collect", "models/taxi.toml", *explore, "--max-steps", "50", "-o", "explore.npz"],
            work,
        )
        summary = run(
            [
                "learn-dbn",
                "models/taxi.toml",
                "--data",
                "expert.npz",
                "--explore",
                "explore.npz",
                "-o",
                "learned.toml",
            ],
            work,
        )
        blocks["taxi-summary"] = "```text\n" + summary.strip() + "\n```"
        learned = (work / "learned.toml").read_text()
        blocks["wall-learned"] = "```toml\n" + table_block(learned, "dbn.action.east") + "\n```"
        run(
            ["learn-dbn", "models/taxi.toml", "--data", "expert.npz", "-o", "expert_only.toml"],
            work,
        )
        expert_only = (work / "expert_only.toml").read_text()
        blocks["wall-untestable"] = "```toml\n" + node_block(expert_only, "x' = ", "east") + "\n```"
        rainy = ["collect", "models/taxi_rainy.toml"]
        run([*rainy, "--trajectories", "100", "--seed", "0", "-o", "rainy.npz"], work)
        run(
            [*rainy, "--trajectories", "300", "--seed", "1", "--start", "uniform", "--epsilon", "1"]
            + ["--max-steps", "50", "-o", "rainy_explore.npz"],
            work,
        )
        run(
            ["learn-dbn", "models/taxi_rainy.toml", "--data", "rainy.npz", "--explore"]
            + ["rainy_explore.npz", "--assume", "optimistic", "-o", "rainy_learned.toml"],
            work,
        )
        blocks.update(lake_blocks(work))
        rtext = (work / "rainy_learned.toml").read_text()
        blocks["rainy"] = (
            "```toml\n[dbn.default]\n# ...\n"
            + node_block(rtext, "x' = ", "south")
            + "\n\n"
            + table_block(rtext, "dbn.action.east")
            + "\n```"
        )
    if not args.examples_only:
        import measure_learning as M

        blocks["exploration"] = M.exploration_table(args.quick)
        blocks["methods"] = (
            M.methods_table(args.quick) + "\n\n" + M.random_domains_table(args.quick)
        )

    text = PAGE.read_text()
    for name, body in blocks.items():
        pattern = re.compile(
            rf"(<!-- generated:{re.escape(name)} -->\n).*?(<!-- /generated:{re.escape(name)} -->)",
            re.S,
        )
        if not pattern.search(text):
            raise SystemExit(f"{PAGE}: no generated block {name!r}")
        text = pattern.sub(lambda m, b=body: m.group(1) + b + "\n" + m.group(2), text)
    PAGE.write_text(text)
    print(f"wrote {PAGE}")


if __name__ == "__main__":
    main()
