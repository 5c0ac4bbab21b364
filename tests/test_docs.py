"""The documentation's code runs and prints what the docs say."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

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
