"""The documentation's code runs and prints what the docs say."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_quickstart_runs_and_prints_what_it_shows():
    text = (DOCS / "quickstart.md").read_text()
    code = python_blocks(DOCS / "quickstart.md")[0]
    shown = re.search(r"which prints\n\n```text\n(.*?)```", text, flags=re.S).group(1)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    ).stdout
    assert out == shown


# ------------------------------------------------------------------ docs/own-domain.md

ROOT = DOCS.parent
OWN = DOCS / "own-domain.md"


def command_outputs(path: Path) -> list[tuple[str, str | None]]:
    """Every ``sh`` block of one ``factored-reco`` command, with the ``text`` block after it (if any).

    Blocks of several commands (a script: files written, then commands) are
    left to tests/test_doc_commands.py, which runs every shell block.
    """
    text = path.read_text()
    blocks = re.findall(r"```(sh|text|toml|python)\n(.*?)```", text, flags=re.S)
    pairs = []
    for i, (kind, body) in enumerate(blocks):
        one = body.strip().startswith("factored-reco ") and "\n" not in body.strip()
        if kind == "sh" and one:
            after = blocks[i + 1] if i + 1 < len(blocks) else None
            pairs.append((body.strip(), after[1] if after and after[0] == "text" else None))
    return pairs


def assert_excerpt(expected: str, printed: str) -> None:
    """Every line of ``expected`` appears in ``printed``, in order; a line ``...`` skips any lines."""
    lines = printed.splitlines()
    at = 0
    for want in expected.splitlines():
        if want == "...":
            continue
        assert want in lines[at:], f"not printed (in order): {want!r}"
        at = lines.index(want, at) + 1


def run_cli(command: str, cwd: Path) -> tuple[int, str]:
    """Run a ``factored-reco ...`` line as a user would; returns the exit code and stdout + stderr."""
    import shlex

    res = subprocess.run(
        [sys.executable, "-m", "factored_reco", *shlex.split(command)[1:]],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )
    return res.returncode, res.stdout + res.stderr


def test_own_domain_shows_the_bundled_model_file():
    toml = re.search(r"```toml\n(.*?)```", OWN.read_text(), flags=re.S).group(1)
    assert toml == (ROOT / "models" / "hazard_grid.toml").read_text()


def test_own_domain_commands_print_what_the_page_shows(tmp_path):
    """check (no data), collect, check --data: run in order, outputs as shown; the experiment runs (small)."""
    (tmp_path / "models").symlink_to(ROOT / "models")
    pairs = command_outputs(OWN)
    assert [c.split()[1] for c, _ in pairs] == ["check", "collect", "check", "experiment"]
    for command, shown in pairs:
        if command.split()[1] == "experiment":
            # the page's run is checked by the slow test below; here: the same command, tiny
            tiny = " --trajectories 2 --trials 2 --episodes 5 --no-progress"
            code, printed = run_cli(command + tiny, tmp_path)
            assert code == 0, printed
            for name in ("results.csv", "summary.md", "figure.png", "config.json"):
                assert (tmp_path / "results" / "hazard_grid" / name).is_file()
            continue
        code, printed = run_cli(command, tmp_path)
        assert code == 0, printed
        assert_excerpt(shown, printed)


@pytest.mark.slow
def test_own_domain_results_are_those_of_the_page_command(tmp_path):
    """The page's experiment, rerun as shown (200 trials): the generated table is its compact table."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import make_own_domain_docs as make

    out = make.run_page_experiment(tmp_path)
    text = OWN.read_text()
    start = "<!-- generated:hazard-experiment -->\n"
    block = text[
        text.index(start) + len(start) : text.index("<!-- /generated:hazard-experiment -->")
    ]
    assert block == make.results_block(out)


def test_learning_the_dbn_page_runs_and_prints_what_it_shows(tmp_path):
    path = DOCS / "learning-the-dbn.md"
    code = python_blocks(path)[0]
    shown = re.search(r"```\n\nprints\n\n```text\n(.*?)```", path.read_text(), flags=re.S).group(1)
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
        cwd=tmp_path,
    ).stdout
    assert out == shown
    assert (tmp_path / "learned.toml").is_file()


# ------------------------------------------------------------------ docs/blackjack.md

BLACKJACK = DOCS / "blackjack.md"


def test_blackjack_page_shows_the_bundled_model_file():
    toml = re.search(r"```toml\n(.*?)```", BLACKJACK.read_text(), flags=re.S).group(1)
    assert toml == (ROOT / "models" / "blackjack.toml").read_text()


def test_blackjack_commands_print_what_the_page_shows(tmp_path):
    """The page's expert module, saved as it says; check, collect, check --data as shown; the experiment, small."""
    expert = python_blocks(BLACKJACK)[0]
    (tmp_path / "blackjack_expert.py").write_text(expert)
    pairs = command_outputs(BLACKJACK)
    assert [c.split()[1] for c, _ in pairs] == ["check", "collect", "check", "experiment"]
    for command, shown in pairs:
        if command.split()[1] == "experiment":
            tiny = " --trajectories 5,20 --trials 2 --episodes 20 --no-progress"
            code, printed = run_cli(
                command.replace("--trajectories 10,50,100,200,400 --trials 100 ", "") + tiny,
                tmp_path,
            )
            assert code == 0, printed
            summary = (tmp_path / "results" / "blackjack" / "summary.md").read_text()
            assert "expert (demonstrator and supervisor): `blackjack_expert:policy`" in summary
            continue
        code, printed = run_cli(command, tmp_path)
        assert code == 0, printed
        if shown is not None:
            assert_excerpt(shown, printed)


@pytest.mark.slow
def test_blackjack_results_are_those_of_the_page_command(tmp_path):
    """The page's experiment, rerun as shown: the generated table is its compact table."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import make_blackjack_docs as make

    out, _ = make.run_page_experiment(tmp_path)
    text = BLACKJACK.read_text()
    start = "<!-- generated:blackjack-experiment -->\n"
    block = text[
        text.index(start) + len(start) : text.index("<!-- /generated:blackjack-experiment -->")
    ]
    assert block == make.results_block(out)
