"""Regenerate the results of docs/own-domain.md from a real run of the command the page shows.

Usage (from the repository root)::

    .venv/bin/python scripts/make_own_domain_docs.py

It runs the page's ``factored-reco experiment ...`` command in a scratch
folder whose ``models`` links to the repository's (so the command is exactly
the one a user types), copies its figure to ``docs/img/hazard_grid.png`` and
replaces the block between ``<!-- generated:hazard-experiment -->`` and
``<!-- /generated:hazard-experiment -->`` with the compact table of its
results. ``tests/test_docs.py`` (slow) reruns the command and checks the
block.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "own-domain.md"
MARK = "hazard-experiment"


def experiment_command(text: str) -> list[str]:
    """The page's ``factored-reco experiment`` command, as argv (without the program name)."""
    cmd = re.search(r"```sh\n(factored-reco experiment [^\n]*)\n```", text).group(1)
    return shlex.split(cmd)[1:]


def results_block(out_dir: Path) -> str:
    """The markdown of the generated block: the compact table of the run's results."""
    sys.path.insert(0, str(ROOT))
    from factored_reco.experiments.runner import read_results_csv
    from factored_reco.experiments.summary import compact_markdown

    rows = read_results_csv(out_dir / "results.csv")
    return compact_markdown(rows, sizes=(2, 5, 10, 20)) + "\n"


def run_page_experiment(scratch: Path) -> Path:
    """Run the page's experiment command in ``scratch``; returns its output folder."""
    (scratch / "models").symlink_to(ROOT / "models")
    argv = experiment_command(PAGE.read_text())
    subprocess.run(
        [sys.executable, "-m", "factored_reco", *argv, "--no-progress"],
        cwd=scratch,
        check=True,
        capture_output=True,
        text=True,
    )
    return scratch / "results" / "hazard_grid"


def main() -> int:
    text = PAGE.read_text()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_page_experiment(Path(tmp))
        block = results_block(out)
        shutil.copyfile(out / "figure.png", ROOT / "docs" / "img" / "hazard_grid.png")
    start, stop = f"<!-- generated:{MARK} -->\n", f"<!-- /generated:{MARK} -->"
    i, j = text.index(start) + len(start), text.index(stop)
    PAGE.write_text(text[:i] + block + text[j:])
    print(f"wrote {PAGE} and docs/img/hazard_grid.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
