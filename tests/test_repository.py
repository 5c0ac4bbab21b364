"""The repository builds from a clean clone on any machine: the tracked tree names nothing outside it.

A clone on the developer's own machine hides a tracked link or a build file
that points into that machine (the path still resolves there), so CI passing
proves nothing: only a check of the tree itself does. :func:`tree_problems`
lists, for a git work tree,

- tracked symbolic links that are absolute or resolve outside the repository;
- tracked files that ``.gitignore`` ignores (a clean clone gets them, a fresh
  checkout's own build would not make them, and ``git add`` hides them);
- build and install files (:data:`BUILD_FILES`) that name a path outside the
  repository: an absolute path other than the few that exist on every POSIX
  machine (:data:`SYSTEM_PATHS`), a ``~`` or ``$HOME`` path, a ``file://`` URL,
  or a relative path that climbs out of the repository.

The checker is tested on a throw-away repository holding each mistake, then
run on this repository.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Files that build, install or test the package (a path in them must exist on every machine).
BUILD_FILES = (
    "Makefile",
    "pyproject.toml",
    "constraints.txt",
    "setup.cfg",
    "setup.py",
    "requirements.txt",
    "tox.ini",
    "noxfile.py",
    ".ci/run",
)

#: Absolute paths found on every POSIX machine (a shebang, the null device).
SYSTEM_PATHS = ("/usr/bin/env", "/bin/sh", "/bin/bash", "/dev/null", "/dev/stdout", "/dev/stderr")

# a path right after ``)``, ``}`` or a word is relative to a variable or a folder: ``$(VENV)/bin``
_ABSOLUTE = re.compile(r"(?<![\w.:/)}$~-])(/[A-Za-z0-9_.+-][^\s'\"`;:,)\]}]*)")
_HOME = re.compile(r"(?<![\w/])(~/|\$HOME\b|\$\{HOME\}|\$\(HOME\))")
_FILE_URL = re.compile(r"file://[^\s'\"`]*")
_RELATIVE = re.compile(r"(?<![\w/.])((?:\.\./)+[^\s'\"`;:,)\]}]*)")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(repo), *args], check=True, capture_output=True, text=True
    ).stdout


def _outside(repo: Path, base: Path, target: str) -> bool:
    """Whether ``target`` (relative to the folder ``base``) lies outside ``repo``."""
    resolved = Path(os.path.normpath(base / target))
    return resolved != repo and repo not in resolved.parents


def build_file_problems(repo: Path, path: str, text: str) -> list[str]:
    """The paths outside ``repo`` that the build file ``path`` (its text ``text``) names."""
    found = []
    base = (repo / path).parent
    for no, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        code = line if path.endswith(("Makefile", "run")) else stripped
        for url in _FILE_URL.findall(code):
            found.append(f"{path}:{no}: names the local file URL {url!r}")
        code = _FILE_URL.sub("", code)
        code = re.sub(r"[a-z][a-z0-9+.-]*://\S*", "", code)  # other URLs are not paths
        for m in _HOME.findall(code):
            found.append(f"{path}:{no}: names a path in the home folder ({m!r})")
        for p in _ABSOLUTE.findall(code):
            if p.rstrip("/") not in SYSTEM_PATHS:
                found.append(f"{path}:{no}: names the absolute path {p!r}")
        for p in _RELATIVE.findall(code):
            if _outside(repo, base, p):
                found.append(f"{path}:{no}: names {p!r}, outside the repository")
    return found


def tree_problems(repo: Path) -> list[str]:
    """Everything in the tracked tree of ``repo`` that would not build from a clean clone elsewhere."""
    repo = Path(os.path.realpath(repo))
    problems = []
    for line in _git(repo, "ls-files", "-s", "-z").split("\0"):
        if not line:
            continue
        meta, _, path = line.partition("\t")
        mode, blob = meta.split()[:2]
        if mode != "120000":
            continue
        target = _git(repo, "cat-file", "blob", blob)
        if os.path.isabs(target):
            problems.append(f"{path}: a tracked symbolic link to the absolute path {target!r}")
        elif _outside(repo, (repo / path).parent, target):
            problems.append(
                f"{path}: a tracked symbolic link to {target!r}, outside the repository"
            )
    ignored = _git(repo, "ls-files", "--cached", "--ignored", "--exclude-standard", "-z")
    for path in filter(None, ignored.split("\0")):
        problems.append(f"{path}: tracked, but .gitignore ignores it")
    tracked = set(filter(None, _git(repo, "ls-files", "-z").split("\0")))
    for path in BUILD_FILES:
        if path in tracked and (repo / path).is_file():
            text = (repo / path).read_text(encoding="utf-8", errors="replace")
            problems += build_file_problems(repo, path, text)
    return problems


needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


@pytest.fixture
def scratch_repo(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "Makefile").write_text("test:\n\t.venv/bin/python -m pytest -q > /dev/null\n")
    (repo / ".gitignore").write_text(".venv\n*.pyc\n")
    (repo / "pkg").mkdir()
    (repo / "pkg" / "data.txt").write_text("x\n")
    os.symlink("../pkg", repo / "pkg" / "inside")  # relative, inside the repository: fine
    _git(repo, "add", "-A")
    return repo


@needs_git
def test_a_clean_tree_has_no_problems(scratch_repo):
    assert tree_problems(scratch_repo) == []


@needs_git
@pytest.mark.parametrize(
    "target, expected",
    [
        ("/home/someone/checkout/.venv", "absolute path"),
        ("../../elsewhere/.venv", "outside the repository"),
    ],
    ids=["absolute", "escaping"],
)
def test_a_tracked_link_leaving_the_repository_is_found(scratch_repo, target, expected):
    os.symlink(target, scratch_repo / "link")
    _git(scratch_repo, "add", "link")
    (problem,) = tree_problems(scratch_repo)
    assert problem.startswith("link: a tracked symbolic link") and expected in problem


@needs_git
def test_a_tracked_link_ignored_by_gitignore_is_found(scratch_repo):
    """The bug this guards: ``.venv/`` (with a slash) in .gitignore does not match a link named .venv."""
    os.symlink("/home/someone/checkout/.venv", scratch_repo / ".venv")
    _git(scratch_repo, "add", "-f", ".venv")
    problems = tree_problems(scratch_repo)
    assert any(p.startswith(".venv: tracked, but .gitignore ignores it") for p in problems)
    assert any(p.startswith(".venv: a tracked symbolic link") for p in problems)


@needs_git
@pytest.mark.parametrize(
    "line, expected",
    [
        ("\tpip install -e /work/other/checkout\n", "absolute path '/work/other/checkout'"),
        ("\tpip install --find-links file:///opt/pypi/simple .\n", "local file URL"),
        ("\t~/venvs/reco/bin/python -m pytest\n", "home folder"),
        ("\tcd ../sibling && make\n", "'../sibling', outside the repository"),
    ],
    ids=["absolute", "file-url", "home", "relative"],
)
def test_a_build_file_naming_a_path_outside_is_found(scratch_repo, line, expected):
    with open(scratch_repo / "Makefile", "a") as fh:
        fh.write("other:\n" + line)
    _git(scratch_repo, "add", "Makefile")
    (problem,) = tree_problems(scratch_repo)
    assert problem.startswith("Makefile:4:") and expected in problem


@needs_git
def test_urls_and_system_paths_in_build_files_are_fine(scratch_repo):
    (scratch_repo / ".ci").mkdir()
    (scratch_repo / ".ci" / "run").write_text(
        '#!/usr/bin/env bash\ncd "$(dirname "$0")/.."\nmake test\n'
    )
    (scratch_repo / "pyproject.toml").write_text(
        '[project]\nurls = {home = "https://example.org/a/b"}\nreadme = "README.md"\n'
    )
    _git(scratch_repo, "add", "-A")
    assert tree_problems(scratch_repo) == []


@needs_git
def test_this_repository_builds_from_a_clean_clone():
    if not (ROOT / ".git").exists():
        pytest.skip("not a git work tree (an unpacked source archive)")
    assert tree_problems(ROOT) == []
