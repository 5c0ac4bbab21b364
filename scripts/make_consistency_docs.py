"""Regenerate the examples of docs/consistency-report.md from real code output.

Usage (from the repository root)::

    .venv/bin/python scripts/make_consistency_docs.py

It runs the ``factored-reco`` CLI on taxi with 50 expert trajectories (seed 0)
in a scratch folder whose ``models`` links to the repository's, so the
commands and paths shown are exactly the ones a user types; writes the two
figures to docs/img/consistency_*.png; and replaces every block between
``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->`` in the page. The
headings of the embedded reports are demoted to nest under the page's own;
nothing else is edited.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from gymnasium.envs.toy_text.frozen_lake import MAPS

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "consistency-report.md"
IMG = ROOT / "docs" / "img"
PY = sys.executable
#: gymnasium's 8x8 FrozenLake map, the episode-end example (as in tests/test_episode_ends.py).
HOLES = MAPS["8x8"]


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run a CLI command like a user would; fail loudly on an unexpected exit code."""
    env = dict(os.environ, PYTHONWARNINGS="ignore::DeprecationWarning")
    out = subprocess.run(
        [PY, "-m", "factored_reco", *cmd], cwd=cwd, capture_output=True, text=True, env=env
    )
    if out.returncode not in (0, 1):
        raise SystemExit(f"factored-reco {' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    return out


def demote(markdown: str, levels: int = 2) -> str:
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + levels) + " ", markdown, flags=re.M)


def shown(cmd: list[str]) -> str:
    return "factored-reco " + " ".join(shlex.quote(c) for c in cmd)


def section(text: str, start: str, stop: str | None) -> str:
    """The part of a markdown report from heading ``start`` to the next heading ``stop``."""
    i = text.index(start)
    j = text.index(stop, i + len(start)) if stop else len(text)
    return text[i:j].rstrip() + "\n"


class EpsilonExpert:
    """The optimal expert with a uniformly random action with probability ``eps`` (it drives into walls)."""

    def __init__(self, dynamics, eps: float, seed: int):
        from factored_reco import OptimalExpert

        self.expert, self.eps, self.n = OptimalExpert(dynamics), eps, dynamics.n_actions
        self.rng = np.random.default_rng(seed)

    def act_ids(self, ids):
        a = self.expert.act_ids(ids).copy()
        r = self.rng.random(len(a)) < self.eps
        a[r] = self.rng.integers(0, self.n, int(r.sum()))
        return a


def real_recovery(report, name: str) -> tuple[int, int]:
    """States of S_P from which pi_O, followed in the true environment, reaches S_D (deterministic env)."""
    from factored_reco.envs import dynamics_for

    dyn = dynamics_for(report.model)
    data, sol = report.data, report[name].solution
    dist = sol.by_ground_id("distance")
    start = np.flatnonzero(dist > 0)
    cur = start.copy()
    for _ in range(int(dist.max())):
        a = sol.policy(data.space.decode(cur))
        cur = np.where(data.contains_ids(cur), cur, dyn.next_states[cur, np.maximum(a, 0), 0])
    return int(data.contains_ids(cur).sum()), len(start)


def planted_dynamics(dyn, model, column: int, value: int, action: int, p_fail: float = 0.5):
    """``dyn`` where ``action`` fails (the state stays) with probability ``p_fail`` when ``column == value``.

    The same planted domain as tests/test_consistency.py.
    """
    from factored_reco.envs.tabular import TabularDynamics
    from factored_reco.model.space import FactoredSpace

    states = FactoredSpace(model.sizes).all_states()
    S, A, _ = dyn.probs.shape

    def pad(x):
        return np.concatenate([x, x[:, :, :1]], axis=2)

    probs = np.concatenate([dyn.probs, np.zeros((S, A, 1))], axis=2)
    nxt, rew, term = pad(dyn.next_states), pad(dyn.rewards), pad(dyn.terminated)
    sel = np.flatnonzero(states[:, column] == value)
    sel = sel[nxt[sel, action, 0] != sel]
    probs[sel, action, 3] = probs[sel, action, 0] * p_fail
    probs[sel, action, 0] *= 1 - p_fail
    nxt[sel, action, 3] = sel
    return TabularDynamics(probs, nxt, rew, term, dyn.initial)


def _cli_blocks(blocks: dict[str, str]) -> None:
    """The walk-through: the CLI run on taxi in a scratch folder, its report, JSON and figures."""

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "models").symlink_to(ROOT / "models", target_is_directory=True)
        collect_cmd = ["collect", "taxi", "--trajectories", "50", "--seed", "0", "-o", "taxi50.npz"]
        check_cmd = [
            "check",
            "models/taxi.toml",
            "--data",
            "taxi50.npz",
            "--abstraction",
            "y",
            "--abstraction",
            "xy",
            "--abstraction",
            "xyp",
            "--abstraction",
            "x",
        ]
        md_cmd = check_cmd + ["-o", "report.md", "--strict"]
        json_cmd = check_cmd + ["--format", "json", "-o", "report.json"]
        plot_cmd = check_cmd + [
            "--plot",
            "img",
            "--context",
            "passenger=R,destination=G",
            "-o",
            "report.md",
        ]
        c = run(collect_cmd, work)
        md = run(md_cmd, work)
        run(json_cmd, work)
        run(plot_cmd, work)
        IMG.mkdir(parents=True, exist_ok=True)
        for name in ("consistency_coverage.png", "consistency_relevant_actions.png"):
            (IMG / name).write_bytes((work / "img" / name).read_bytes())
        report_md = (work / "report.md").read_text()
        report_json = json.loads((work / "report.json").read_text())

        blocks["commands"] = (
            "```console\n"
            + "\n".join(
                [
                    f"$ {shown(collect_cmd)}",
                    c.stdout.strip(),
                    f"$ {shown(md_cmd)}",
                    md.stderr.strip(),
                    "$ echo $?",
                    str(md.returncode),
                    f"$ {shown(json_cmd)}",
                    f"$ {shown(plot_cmd)}",
                ]
            )
            + "\n```\n"
        )
        blocks["report"] = demote(report_md, 3)

        excerpt = {
            k: report_json[k] for k in ("model", "transitions", "states_in_data", "ground_states")
        }
        excerpt["abstractions"] = {"x": report_json["abstractions"]["x"]}
        excerpt["suggested_abstractions"] = report_json["suggested_abstractions"]
        excerpt["dbn_violations"] = report_json["dbn_violations"]
        blocks["json"] = "```json\n" + json.dumps(excerpt, indent=2) + "\n```\n"


def _prose_numbers(blocks: dict[str, str]) -> None:
    """The numbers quoted in the prose, from the same data."""
    from factored_reco import collect, load_model
    from factored_reco.consistency import check_consistency

    model = load_model(ROOT / "models" / "taxi.toml")
    data = collect(model, 50, seed=0)
    report = check_consistency(model, data, ["y", "xy", "xyp", "x"], warn=False)
    lines = []
    for name in ("y", "xy", "xyp", "x"):
        reached, total = real_recovery(report, name)
        lines.append(f"| `{name}` | {total} | {reached} | {total - reached} |")
    blocks["real"] = (
        "| abstraction | recoverable `S_P` (report) | reach `S_D` in Taxi-v4 under `pi_O` | do not |\n"
        "|---|---:|---:|---:|\n" + "\n".join(lines) + "\n"
    )


def _wrong_model_block(blocks: dict[str, str]) -> None:
    """A wrong model file, and a reward and episode end that forget the destination.

    Both are caught on the same exploration data, which hits walls.
    """
    from factored_reco import Dataset, FactoredModel, collect, load_model
    from factored_reco.consistency import check_consistency
    from factored_reco.envs import dynamics_for

    bad = load_model(ROOT / "tests" / "data" / "consistency" / "taxi_no_wall_parent.toml")
    explore = collect("taxi", 60, seed=3, expert=EpsilonExpert(dynamics_for("taxi"), 0.3, seed=3))
    explore = Dataset(
        bad,
        explore.states,
        explore.actions,
        explore.next_states,
        explore.rewards,
        explore.terminated,
        explore.episode,
        source="explore60.npz",
    )
    bad_md = check_consistency(bad, explore, warn=False).to_markdown()
    blocks["dbn"] = section(bad_md, "### The DBN against the data", "### `x`")
    blocks["dbn-x"] = section(bad_md, "### `x`", "### `xy`")

    # the reward and episode end, with parents that forget the destination
    d = load_model(ROOT / "models" / "taxi.toml").to_dict()
    d["dbn"]["ends"]["dropoff"]["reward"] = ["y", "x", "passenger"]
    d["dbn"]["ends"]["dropoff"]["terminal"] = ["y", "x", "passenger"]
    forgetful = FactoredModel.from_dict(d, source="taxi_no_destination.toml")
    explore_r = Dataset(
        forgetful,
        explore.states,
        explore.actions,
        explore.next_states,
        explore.rewards,
        explore.terminated,
        explore.episode,
        source="explore60.npz",
    )
    reward_md = check_consistency(forgetful, explore_r, ["xy"], warn=False).to_markdown()
    blocks["dbn-reward"] = section(reward_md, "### The DBN against the data", "### `xy`")


def _stochastic_blocks(blocks: dict[str, str]) -> None:
    """Stochastic: taxi is_rainy, and the same with a planted dependence."""
    from factored_reco import OptimalExpert, collect, load_model
    from factored_reco.consistency import check_consistency
    from factored_reco.envs import dynamics_for

    rainy = load_model(ROOT / "models" / "taxi_rainy.toml")
    rainy_data = collect(rainy, 100, seed=0)
    rainy_md = check_consistency(rainy, rainy_data, warn=False).to_markdown()
    blocks["rainy"] = demote(section(rainy_md, "## Summary", "## Suggested abstractions"), 1)
    blocks["rainy-y"] = section(rainy_md, "### `y`", "### `xy`")
    dyn = dynamics_for(rainy)
    planted = planted_dynamics(
        dyn, rainy, rainy.variable_index("passenger"), 4, rainy.action_index("south")
    )
    planted_data = collect(rainy, 100, seed=0, expert=OptimalExpert(dyn), dynamics=planted)
    planted_md = check_consistency(rainy, planted_data, ["xy"], warn=False).to_markdown()
    blocks["planted"] = section(planted_md, "### `xy`", "## Declared DBN")


def _context_block(blocks: dict[str, str]) -> None:
    """Context changes: a1 sets v0 := 1 and toggles v1; {v0} is closed under the DBN."""
    from factored_reco import Dataset, FactoredModel
    from factored_reco.consistency import check_consistency

    toggle = FactoredModel.from_dict(
        {
            "model": {"name": "toggle"},
            "variables": {"v0": {"size": 2}, "v1": {"size": 2}},
            "actions": {"names": ["a0", "a1"]},
            "dbn": {
                "default": {"v0": ["v0"], "v1": ["v1"]},
                "action": {"a1": {"v0": [], "v1": ["v1"]}},
                "failure": [],
            },
            "abstractions": {"v0_only": ["v0"]},
        },
        source="toggle.toml",
    )
    toggle_data = Dataset(
        toggle,
        [[0, 1], [1, 0]],
        [1, 0],
        [[1, 0], [1, 0]],
        terminated=[False, True],
        source="toggle.npz",
    )
    toggle_report = check_consistency(toggle, toggle_data, warn=False)
    toggle_md = toggle_report.to_markdown()
    blocks["context"] = (
        section(toggle_md, "| abstraction | variables |", "Without recovery")
        + "\n"
        + section(toggle_md, "### `v0_only`", "## Declared DBN")
    )
    sol = toggle_report["v0_only"].solution
    start = np.array([[0, 0]])
    a = int(sol.policy(start)[0])
    predicted = start[0].copy()  # the recovery MDP: v0 as in the data, the context v1 kept
    predicted[0] = toggle_data.next_states[0, 0]
    truth = [1, 1 - int(start[0, 1])]  # the true a1: v0 := 1, v1 toggles
    facts = (
        bool(sol.recoverable(start)[0]),
        bool(toggle_data.contains([predicted])[0]),
        bool(toggle_data.contains([truth])[0]),
        bool(sol.recoverable([truth])[0]),
    )
    if facts != (True, True, False, False):
        raise SystemExit(f"the context-change example no longer shows the failure: {facts}")
    blocks["context-truth"] = (
        f"The recovery MDP calls `{toggle.format_state(start[0])}` recoverable: its recovery "
        f"action `{toggle.actions[a]}` leads, it predicts, to `{toggle.format_state(predicted)}`, "
        f"a state of the data. In truth `{toggle.actions[a]}` leads to "
        f"`{toggle.format_state(truth)}`, which is neither in the data nor recoverable.\n"
    )


def _episode_end_block(blocks: dict[str, str]) -> None:
    """Episode ends: gymnasium's FrozenLake-v1 on an 8x8 map with holes, not slippery."""
    import gymnasium as gym

    from factored_reco import Dataset, FactoredModel, collect
    from factored_reco.consistency import check_consistency
    from factored_reco.envs.tabular import TabularDynamics

    lake_env = gym.make("FrozenLake-v1", desc=HOLES, is_slippery=False)
    lake = FactoredModel.from_dict(
        {
            "model": {"name": "holes"},
            "variables": {"row": {"size": 8}, "col": {"size": 8}},
            "actions": {"names": ["left", "down", "right", "up"]},
            "dbn": {"default": {"row": ["row"], "col": ["col"]}, "terminal": ["row", "col"]},
            "abstractions": {"row": ["row"], "col": ["col"]},
        },
        source="holes.toml",
    )
    lake_data = collect(lake, 3, seed=0, dynamics=TabularDynamics.from_gymnasium(lake_env))
    lake_data = Dataset(
        lake,
        lake_data.states,
        lake_data.actions,
        lake_data.next_states,
        lake_data.rewards,
        lake_data.terminated,
        lake_data.episode,
        source="holes3.npz",
    )
    lake_md = check_consistency(lake, lake_data, warn=False).to_markdown()
    blocks["holes"] = (
        section(lake_md, "| abstraction | variables |", "DBN against the data")
        + "\n"
        + section(lake_md, "### `row`", "### `col`")
    )


def _blackjack_block(blocks: dict[str, str]) -> None:
    """Failures in a stochastic task: gymnasium's Blackjack-v1, rolled out by env.step."""
    from factored_reco import FactoredModel, load_model
    from factored_reco.consistency import check_consistency

    sys.path.insert(0, str(ROOT / "scripts"))
    from failure_numbers import BLACKJACK, basic_strategy, blackjack_episodes

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "blackjack.toml"
        path.write_text(BLACKJACK)
        cards = load_model(path)
    cards = FactoredModel.from_dict(cards.to_dict(), source="blackjack.toml")
    cards_data, _ = blackjack_episodes(cards, 2000, 0, basic_strategy)
    cards_data.source = "blackjack2000.npz"
    cards_md = check_consistency(cards, cards_data, ["hand", "sum"], warn=False).to_markdown()
    blocks["blackjack"] = (
        "```toml\n"
        + BLACKJACK[BLACKJACK.index("[failure]") :]
        + "```\n\n"
        + section(cards_md, "A failure is", "## Summary")
        + "\n"
        + section(cards_md, "| abstraction | variables |", "Without recovery")
        + "\n"
        + section(cards_md, "### `hand`", "## Declared DBN")
    )


def main() -> None:
    blocks: dict[str, str] = {}
    for part in (
        _cli_blocks,
        _prose_numbers,
        _wrong_model_block,
        _stochastic_blocks,
        _context_block,
        _episode_end_block,
        _blackjack_block,
    ):
        part(blocks)
    text = PAGE.read_text()
    for name, body in blocks.items():
        pattern = re.compile(
            rf"(<!-- generated:{re.escape(name)} -->\n).*?(<!-- /generated:{re.escape(name)} -->)",
            re.S,
        )
        if not pattern.search(text):
            raise SystemExit(
                f"{PAGE}: marker <!-- generated:{name} --> ... <!-- /generated:{name} --> is missing"
            )
        text = pattern.sub(lambda m, b=body: m.group(1) + b.rstrip() + "\n" + m.group(2), text)
    PAGE.write_text(text)
    print(
        f"wrote {PAGE.relative_to(ROOT)} and {', '.join(str(p.relative_to(ROOT)) for p in sorted(IMG.glob('consistency_*.png')))}"
    )


if __name__ == "__main__":
    main()
