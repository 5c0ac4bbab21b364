"""Every shell command of README.md and docs/*.md runs as written, in a fresh folder.

Each page's ``sh``/``bash`` blocks run in order, as one ``bash -e`` script, in
an empty folder holding a link ``models`` to the repository's bundled models
(the commands name ``models/taxi.toml``), with the installed ``factored-reco``
first on ``PATH``: a command that fails, or prints a traceback or a foreign
banner, fails the test. ``console`` blocks are transcripts: their ``$``
lines run, each expected to end with the exit code the transcript shows
(``echo $?``) or 0.

What is not run as written is listed here, with the reason:

- :data:`QUICK` rewrites a command into a quick variant of itself: the same
  command with a smaller grid (fewer trials, data sizes, episodes; shorter
  PPO), so that a page runs in seconds, not hours. The flags it appends
  override the page's own (argparse takes the last).
- :data:`PLACEHOLDERS` writes the files a page names as the reader's own
  (``my_model.toml``: "any tabular model file") before the page runs.
- :data:`EXCLUDED` names the lines not run at all.

An entry that no longer matches any line fails the test: delete it with the
page's change. The default suite runs the README's commands but those that
fit networks (continuous RECO, navigation; tens of seconds each even on the
quick grid); ``pytest -m slow`` runs every page, those included.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.domains import LAKE

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
BIN = Path(sys.executable).parent

#: Lines not run, by page and a regular expression on the line: the reason.
EXCLUDED = {
    ("README.md", r"^make (demo|test)$"): (
        "builds .venv and runs this test suite: the clean-clone check runs them "
        "(git clone, make demo, make test), tests/test_repository.py keeps the tree buildable"
    ),
    ("quickstart.md", r"^make (demo|test)\b"): "the README's make demo and make test (see there)",
    ("peers.md", r"^pip install "): "installs packages from the network (make venv does)",
    ("robustness.md", r"^FR_PROPERTY_RANDOM=1 "): (
        "runs tests/test_properties.py of this suite with 1500 examples (minutes); the suite runs it"
    ),
    ("consistency-report.md", r"^factored-reco check MODEL \["): "a usage synopsis, not a command",
}

#: Files a page names as the reader's own, written into the folder before the page runs.
PLACEHOLDERS = {"my_model.toml": LAKE}

_TABULAR_GRID = ["--trials", "1", "--trajectories", "2", "--episodes", "3", "--no-progress"]
_CONTINUOUS = ["--set", "ppo_timesteps=128", "--set", "imitation_epochs=5"]
_CONTINUOUS += ["--set", "transition_epochs=5"]


def _continuous(name: str, folder: Path) -> bool:
    """Whether the model ``name`` (a file of the page's folder, or a bundled name) is continuous."""
    from factored_reco.model.factored_model import load_model

    path = folder / name
    return not load_model(path if path.is_file() else name).is_discrete


def _quick_experiment(argv: list[str], folder: Path) -> list[str]:
    """``experiment NAME ...`` on a tiny grid (continuous: also a short PPO and few epochs)."""
    name = argv[2]
    if name == "navigation":
        grid = ["--trials", "1", "--trajectories", "10", "--episodes", "2", "--no-progress"]
        return argv + grid + _CONTINUOUS + ["--set", "figure_trajectories=10"]
    if name == "deployment":
        return argv + ["--trials", "1", "--trajectories", "2", "--episodes", "3", "--no-progress"]
    if name in ("taxi", "taxi-rainy") or not _continuous(name, folder):
        peers = ["--set", "peer_steps=100"] if "d3rlpy_" in " ".join(argv) else []
        return argv + _TABULAR_GRID + peers
    grid = ["--trials", "1", "--trajectories", "2", "--episodes", "2", "--no-progress"]
    return argv + grid + _CONTINUOUS


def _quick_solve(argv: list[str], folder: Path) -> list[str]:
    return argv + (["--ppo-timesteps", "128"] if _continuous(argv[2], folder) else [])


def _fewer_trajectories(argv: list[str], folder: Path | None = None, most: int = 200) -> list[str]:
    out = list(argv)
    for i, a in enumerate(out[:-1]):
        if a == "--trajectories" and out[i + 1].isdigit() and int(out[i + 1]) > most:
            out[i + 1] = str(most)
    return out


def _small_grid_taxi(argv: list[str], folder: Path) -> list[str]:
    sizes = {"--width": "12", "--height": "10", "--locations": "6", "--destinations": "4"}
    out = [
        sizes.get(argv[i - 1], a) if i and argv[i - 1] in sizes else a for i, a in enumerate(argv)
    ]
    return _fewer_trajectories(out, folder, 50)


#: Quick variants, by the command's subcommand: a function of its argv (``factored-reco ...``).
QUICK = {
    "experiment": _quick_experiment,
    "solve": _quick_solve,
    "collect": _fewer_trajectories,
    "grid-taxi": _small_grid_taxi,
    "play": lambda argv, folder: argv,  # answers from standard input: its end stops play
}


def blocks(page: Path) -> list[tuple[str, str]]:
    """``(language, text)`` of the page's ``sh``, ``bash``, ``shell`` and ``console`` blocks."""
    found = re.findall(r"^```(sh|bash|shell|console)\n(.*?)^```", page.read_text(), re.S | re.M)
    return [(lang, body) for lang, body in found]


def _excluded(page: Path, line: str, used: set) -> bool:
    for (name, pattern), _ in EXCLUDED.items():
        if name == page.name and re.search(pattern, line):
            used.add((name, pattern))
            return True
    return False


def _rewrite(command: str, folder: Path) -> str:
    """The quick variant of one command (a ``factored-reco`` line), as shell text."""
    if "\n" in command:  # a heredoc: as written
        return command
    argv = shlex.split(command, comments=True)
    if not argv or argv[0] != "factored-reco":
        return command
    rule = QUICK.get(argv[1] if len(argv) > 1 else "")
    argv = rule(argv, folder) if rule else argv
    tail = " < /dev/null" if argv[1] == "play" else ""
    return shlex.join(argv) + tail


def script_of(page: Path, used: set) -> list[tuple[str, int]]:
    """The commands of a page to run: ``(shell text, expected exit code)``, heredocs kept whole."""
    out: list[tuple[str, int]] = []
    for lang, body in blocks(page):
        lines = body.splitlines()
        if lang == "console":
            for i, line in enumerate(lines):
                if not line.startswith("$ ") or line == "$ echo $?":
                    continue
                command = line[2:]
                code = 0
                for j in range(i + 1, len(lines)):  # its output, up to the next command
                    if lines[j].startswith("$ "):
                        shown = lines[j + 1] if j + 1 < len(lines) else ""
                        if lines[j] == "$ echo $?" and shown.isdigit():
                            code = int(shown)
                        break
                if not _excluded(page, command, used):
                    out.append((command, code))
            continue
        i = 0
        while i < len(lines):
            line = lines[i]
            heredoc = re.search(r"<<-?\s*'?(\w+)'?", line)
            if heredoc:
                end = lines.index(heredoc.group(1), i + 1)
                out.append(("\n".join(lines[i : end + 1]), 0))
                i = end + 1
                continue
            while line.endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line[:-1] + " " + lines[i].strip()
            i += 1
            stripped = line.strip()
            if not stripped or stripped.startswith("#") or _excluded(page, stripped, used):
                continue
            out.append((stripped, 0))
    return out


def _trains(command: str, folder: Path) -> bool:
    """Whether a command fits networks (PPO, imitation, density models): seconds to minutes each."""
    if "\n" in command or not command.startswith("factored-reco "):
        return False
    argv = shlex.split(command, comments=True)
    if len(argv) < 3 or argv[1] not in ("experiment", "solve"):
        return False
    return argv[2] == "navigation" or (argv[2] != "deployment" and _continuous(argv[2], folder))


def _run_page(page: Path, folder: Path, training: bool = True) -> None:
    folder.mkdir()
    (folder / "models").symlink_to(ROOT / "models")
    for name, text in PLACEHOLDERS.items():
        (folder / name).write_text(text)
    env = dict(
        os.environ,
        PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        MPLBACKEND="Agg",
        OMP_NUM_THREADS="1",
    )
    env.pop("PYTHONPATH", None)
    for written, code in script_of(page, set()):
        if not training and _trains(written, folder):
            continue
        command = _rewrite(written, folder)
        proc = subprocess.run(
            ["bash", "-c", command],
            cwd=folder,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        where = f"{page.relative_to(ROOT)}: {command.splitlines()[0]}"
        assert proc.returncode == code, f"{where}\nexit {proc.returncode}\n{proc.stderr[-3000:]}"
        for bad in ("Traceback (most recent call last)", "Gym has been unmaintained"):
            assert bad not in proc.stderr + proc.stdout, f"{where}\n{proc.stderr[-3000:]}"


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_the_docs_commands_parse(page):
    """The default suite at least reads every page's commands (heredocs closed, exclusions)."""
    assert all(isinstance(c, str) and c for c, _ in script_of(page, set()))


def test_the_readme_commands_run_as_written(tmp_path):
    """All of them but those that fit networks (continuous RECO, navigation: the slow test below)."""
    _run_page(ROOT / "README.md", tmp_path / "work", training=False)


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_page_runs_as_written(tmp_path, page):
    _run_page(page, tmp_path / "work")


def test_every_exclusion_still_matches_a_line():
    used: set = set()
    for page in PAGES:
        script_of(page, used)
    assert used == set(EXCLUDED), f"stale entries: {sorted(set(EXCLUDED) - used)}"
