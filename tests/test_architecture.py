"""The layout of the package: imports go down the layers, never round a circle, never into the CLI.

Every module's imports are read with :mod:`ast` (module-level, function-level
and ``TYPE_CHECKING`` ones alike), ``from factored_reco import NAME`` resolved
through the lazy export table of ``factored_reco/__init__.py``. The layers
follow the package layout (docs/architecture.md): the library below, the CLI on
top. A module may import its own layer and the layers below it.
"""

from __future__ import annotations

import ast
import fnmatch
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "factored_reco"

#: The layers, lowest first: (name, module patterns). A module matches exactly one.
LAYERS = (
    (
        "foundations",  # exceptions, names in messages, files, memory, validation, the policy protocol
        (
            "factored_reco",  # the package itself: __version__ and the lazy exports
            "factored_reco.exceptions",
            "factored_reco._names",
            "factored_reco._io",
            "factored_reco._memory",
            "factored_reco._validation",
            "factored_reco._unique",  # numpy.unique for integer arrays, by counting or one sort
            "factored_reco.base",  # the policy protocol: REQUEST, Policy, BasePolicy, BaseEstimator
        ),
    ),
    ("model", ("factored_reco.model", "factored_reco.model.*")),
    # the sparse-MDP toolkit on its bit-parallel BFS engine; nothing recovery-specific
    (
        "solvers",
        ("factored_reco._bfs", "factored_reco.solvers"),
    ),
    ("envs", ("factored_reco.envs", "factored_reco.envs.*")),
    (
        "experts",
        ("factored_reco.experts",),
    ),  # every bundled expert (``--expert factored_reco.experts:NAME``)
    ("data", ("factored_reco.data", "factored_reco.data.*")),
    ("recovery", ("factored_reco.recovery", "factored_reco.recovery.*")),
    ("baselines", ("factored_reco.baselines", "factored_reco.baselines.*")),
    ("consistency", ("factored_reco.consistency", "factored_reco.consistency.*")),
    ("agents", ("factored_reco.agents", "factored_reco.agents.*")),
    ("learn", ("factored_reco.learn", "factored_reco.learn.*")),
    ("continuous", ("factored_reco.continuous", "factored_reco.continuous.*")),
    ("experiments", ("factored_reco.experiments", "factored_reco.experiments.*")),
    ("cli", ("factored_reco.cli", "factored_reco.cli.*", "factored_reco.__main__")),
)

#: Imports that break the order today. An entry that no longer exists fails the test:
#: delete it with the fix.
ALLOWED: dict[tuple[str, str], str] = {}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _lazy_exports() -> dict[str, str]:
    """``factored_reco.__init__._CORE`` and ``_EXTRAS``: public name -> the module defining it (read, not run)."""
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    tables = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            if node.targets[0].id in ("_CORE", "_EXTRAS"):
                tables[node.targets[0].id] = ast.literal_eval(node.value)
    assert set(tables) == {"_CORE", "_EXTRAS"}, "factored_reco/__init__.py: no _CORE/_EXTRAS tables"
    assert not set(tables["_CORE"]) & set(tables["_EXTRAS"])
    return {**tables["_CORE"], **tables["_EXTRAS"]}


EXPORTS = _lazy_exports()


def _owner(name: str) -> str | None:
    """The longest module of the package that ``name`` (a dotted import path) names or is inside."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str) -> set[str]:
    """The package modules ``module`` imports, anywhere in its source."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from .x import y
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = []
            for alias in node.names:
                full = f"{base}.{alias.name}"
                if full in MODULES:
                    targets.append(full)  # a submodule: from factored_reco import policies
                elif base == "factored_reco" and alias.name in EXPORTS:
                    targets.append(EXPORTS[alias.name])  # a lazy export
                else:
                    targets.append(base)
        else:
            continue
        for t in targets:
            owner = _owner(t) if t.startswith("factored_reco") else None
            if owner is not None and owner != module:
                found.add(owner)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _layer(module: str) -> int:
    hits = [
        i
        for i, (_, patterns) in enumerate(LAYERS)
        if any(fnmatch.fnmatchcase(module, p) for p in patterns)
    ]
    assert len(hits) == 1, f"{module} matches {len(hits)} layers; give it exactly one in LAYERS"
    return hits[0]


def test_every_module_has_one_layer():
    for module in MODULES:
        _layer(module)


def test_no_module_imports_a_higher_layer():
    upward = []
    for module, targets in GRAPH.items():
        for t in sorted(targets):
            if _layer(t) > _layer(module) and (module, t) not in ALLOWED:
                upward.append(
                    f"{module} ({LAYERS[_layer(module)][0]}) imports {t} ({LAYERS[_layer(t)][0]})"
                )
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def test_the_allow_list_holds_only_edges_that_exist():
    stale = [edge for edge in ALLOWED if edge[1] not in GRAPH.get(edge[0], ())]
    assert not stale, f"fixed: delete these from ALLOWED: {stale}"


def test_envs_import_neither_experts_nor_data_nor_agents():
    """``envs/`` holds environments and their registration; what acts in them lives above."""
    names = [name for name, _ in LAYERS]
    above = {names.index(n) for n in ("experts", "data", "agents")}
    envs = [m for m in MODULES if _layer(m) == names.index("envs")]
    assert "factored_reco.envs.navigation" in envs and "factored_reco.experts" not in envs
    offenders = {m: sorted(t for t in GRAPH[m] if _layer(t) in above) for m in envs}
    assert not {m: t for m, t in offenders.items() if t}


def test_no_module_forwards_names_it_gave_away():
    """No compatibility shims: a module-level ``__getattr__`` only serves a lazy ``_EXPORTS`` table."""
    offenders = []
    for module, path in MODULES.items():
        body = ast.parse(path.read_text()).body
        names = {
            t.id
            for n in body
            if isinstance(n, ast.Assign)
            for t in n.targets
            if isinstance(t, ast.Name)
        }
        if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in body):
            if "_EXPORTS" not in names:
                offenders.append(module)
    assert not offenders


def test_the_top_level_holds_the_public_faces_and_few_private_helpers():
    top = [m for m in MODULES if m.count(".") == 1]
    private = sorted(
        m for m in top if m.rpartition(".")[2].startswith("_") and m != "factored_reco.__main__"
    )
    assert len(private) <= 6, private


def test_no_library_module_imports_the_cli():
    cli = {m for m in MODULES if _layer(m) == len(LAYERS) - 1}
    offenders = [(m, sorted(GRAPH[m] & cli)) for m in MODULES if m not in cli and GRAPH[m] & cli]
    assert not offenders


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return path[path.index(t) :] + [t]
            if t not in state:
                found = visit(t)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_import_graph_has_no_cycle():
    pruned = {m: {t for t in ts if (m, t) not in ALLOWED} for m, ts in GRAPH.items()}
    circle = _cycle(pruned)
    assert circle is None, "import circle: " + " -> ".join(circle)


def test_the_cycle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_says_what_it_holds(module):
    doc = ast.get_docstring(ast.parse(MODULES[module].read_text()))
    assert doc and doc.splitlines()[0].strip(), f"{module} has no docstring first line"


def test_the_cli_runs_every_preset_experiment():
    from factored_reco.cli.experiment import _PRESETS
    from factored_reco.experiments.dispatch import PRESETS

    assert set(_PRESETS) == set(PRESETS)


#: Modules that compare content hashes for another reason than "this data belongs to another model".
HASH_COMPARISONS = {
    "factored_reco.model.factored_model": "require_same_model, the one check",
    "factored_reco.data.generators": "a generated model file rebuilt from its env_kwargs (edited by hand?)",
}


def test_one_check_that_data_belongs_to_the_model():
    """``content_hash`` is compared in require_same_model only (one check, one type)."""
    found = set()
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare) and any(
                isinstance(op, (ast.Eq, ast.NotEq)) for op in node.ops
            ):
                names = [node.left, *node.comparators]
                if any(isinstance(n, ast.Attribute) and n.attr == "content_hash" for n in names):
                    found.add(module)
    assert found == set(HASH_COMPARISONS)


def test_require_same_model_raises_one_type_for_data_and_files():
    from factored_reco import DatasetError, ModelMismatchError, PersistenceError, load_model
    from factored_reco.model.factored_model import require_same_model

    taxi, rainy = load_model("taxi"), load_model("taxi_rainy")
    require_same_model(load_model("taxi"), taxi, where="d.npz")  # equal content, another object
    with pytest.raises(ModelMismatchError) as err:
        require_same_model(rainy, taxi, where="d.npz")
    assert isinstance(err.value, DatasetError) and isinstance(err.value, PersistenceError)
    assert str(err.value) == "d.npz: the data set belongs to model 'taxi_rainy', not 'taxi'"
    saved = {"name": "taxi", "content_hash": "0" * 64, "source": "old.toml"}
    with pytest.raises(
        ModelMismatchError,
        match=r"saved for model 'taxi' \(content hash 000000000000, old\.toml\), not for model 'taxi' \(content hash [0-9a-f]{12}, .*taxi\.toml\); re-save",
    ):
        require_same_model(
            saved,
            taxi,
            where="s.npz",
            what="",
            verb="saved for",
            against="for model ",
            fix="re-save",
            saved=True,
        )


def test_docstrings_cite_the_docs_or_the_paper_only():
    """No module cites a file outside the repository (the project's SPEC.md, DESIGN.md)."""
    cited = [
        m for m, p in MODULES.items() if "SPEC" in p.read_text() or "DESIGN.md" in p.read_text()
    ]
    assert cited == []


def test_the_cli_version_is_the_package_version(capsys):
    import factored_reco
    from factored_reco.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"factored-reco {factored_reco.__version__}"


def test_the_bfs_engine_imports_nothing_of_the_package():
    """The reverse BFS engine works on arrays alone: the toolkit and the recovery solvers share it."""
    assert GRAPH["factored_reco._bfs"] == set()


ROOT = PACKAGE.parent

#: The most lines a module of the package may hold, and a function (its docstring included).
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 150


def _package_sources():
    return sorted(PACKAGE.rglob("*.py"))


def test_every_module_and_function_is_a_unit_a_reader_can_hold():
    """No module of the package over 700 lines, no function over 150 (split by concern)."""
    long_modules, long_functions = [], []
    for path in _package_sources():
        text = path.read_text()
        rel = path.relative_to(ROOT)
        if text.count("\n") > MAX_MODULE_LINES:
            long_modules.append(f"{rel} ({text.count(chr(10))} lines)")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_functions.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
    assert not long_modules, "modules over 700 lines: " + ", ".join(long_modules)
    assert not long_functions, "functions over 150 lines: " + ", ".join(long_functions)


_TRACKER_REFERENCE = re.compile(r"\b[Ii]ssues? ?#?\d+\b|\(#\d+\)")


def test_code_tests_and_docs_name_behaviours_not_issue_numbers():
    """An issue number means nothing to a reader: comments, names and docs say what they mean."""
    roots = ("factored_reco", "tests", "benchmarks", "scripts", "docs")
    suffixes = {".py", ".md", ".toml", ".txt"}
    found = []
    for root in roots:
        for path in sorted((ROOT / root).rglob("*")):
            if path.suffix not in suffixes or not path.is_file():
                continue
            for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                if _TRACKER_REFERENCE.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{i}")
    for name in ("README.md", "Makefile", "pyproject.toml"):
        for i, line in enumerate((ROOT / name).read_text().splitlines(), 1):
            if _TRACKER_REFERENCE.search(line):
                found.append(f"{name}:{i}")
    assert not found, "issue numbers in: " + ", ".join(found)


def test_the_issue_number_pattern_finds_one():
    number = "1" + "2"  # spelt apart so that this file does not hold what it looks for
    assert _TRACKER_REFERENCE.search("see issue " + number)
    assert _TRACKER_REFERENCE.search("(#" + number + ")")
    assert not _TRACKER_REFERENCE.search("issues a warning") and not _TRACKER_REFERENCE.search(
        "x#1"
    )
