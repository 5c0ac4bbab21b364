"""Regenerate the results of docs/blackjack.md from a real run of the command the page shows.

Usage (from the repository root)::

    .venv/bin/python scripts/make_blackjack_docs.py

It writes the page's expert module (its ``python`` block) into a scratch
folder, runs the page's ``factored-reco experiment ...`` command there (the
command a user types), copies its figure to ``docs/img/blackjack.png`` and
replaces the block between ``<!-- generated:blackjack-experiment -->`` and
``<!-- /generated:blackjack-experiment -->`` with the compact table of its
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
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "blackjack.md"
MARK = "blackjack-experiment"
#: The data sizes the page's compact table shows.
SIZES = (10, 50, 200, 400)


def expert_module(text: str) -> str:
    """The page's expert module: its one ``python`` block."""
    return re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)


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
    return compact_markdown(rows, sizes=SIZES) + "\n"


def run_page_experiment(scratch: Path) -> tuple[Path, float]:
    """Run the page's experiment command in ``scratch``; returns its output folder and wall time."""
    text = PAGE.read_text()
    (scratch / "blackjack_expert.py").write_text(expert_module(text))
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "factored_reco", *experiment_command(text), "--no-progress"],
        cwd=scratch,
        check=True,
        capture_output=True,
        text=True,
    )
    return scratch / "results" / "blackjack", time.perf_counter() - t0


def main() -> int:
    text = PAGE.read_text()
    with tempfile.TemporaryDirectory() as tmp:
        out, seconds = run_page_experiment(Path(tmp))
        block = results_block(out)
        shutil.copyfile(out / "figure.png", ROOT / "docs" / "img" / "blackjack.png")
    start, stop = f"<!-- generated:{MARK} -->\n", f"<!-- /generated:{MARK} -->"
    i, j = text.index(start) + len(start), text.index(stop)
    PAGE.write_text(text[:i] + block + text[j:])
    print(f"wrote {PAGE} and docs/img/blackjack.png ({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
