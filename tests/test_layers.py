"""The three layers hold: dependencies point one way, with no cycle.

The contracts live in ``pyproject.toml`` (``[tool.importlinter]``): run ->
tools -> baxter -> library, every module in a layer, no cycle between sibling
modules, the library never importing the lazy package root. These tests run
``lint-imports`` on them, look for cycles in grimp's module graph directly,
and refuse a package import placed inside a function (the way to hide a cycle
from a reader, though not from grimp).
"""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

grimp = pytest.importorskip("grimp", reason="grimp comes with import-linter (dev)")

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "ptsf_drake"


def _lint_imports():
    exe = shutil.which("lint-imports") or str(
        Path(sys.executable).with_name("lint-imports")
    )
    if not Path(exe).exists():
        pytest.skip("import-linter is not installed (it is in the dev extra)")
    return exe


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph(PACKAGE, cache_dir=None)


def test_import_linter_contracts_are_kept():
    result = subprocess.run(
        [_lint_imports(), "--no-cache", "--no-logo"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # All three contracts ran (a contract dropped from pyproject.toml fails).
    assert "Contracts: 3 kept, 0 broken." in result.stdout, result.stdout


def test_no_module_is_part_of_an_import_cycle(graph):
    cycles = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            chain = graph.find_shortest_chain(importer=imported, imported=importer)
            if chain is not None:
                cycles.append(" -> ".join((importer, *chain)))
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_graph_is_the_packages(graph):
    """The check above sees the package and its real imports."""
    assert graph.direct_import_exists(
        importer=f"{PACKAGE}.baxter.diagram", imported=f"{PACKAGE}.safety_filter"
    )
    assert not graph.chain_exists(
        importer=f"{PACKAGE}.safety_filter", imported=f"{PACKAGE}.baxter.model"
    )


def _imports_inside_functions(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for inner in ast.walk(node):
            if isinstance(inner, ast.Import):
                names = [alias.name for alias in inner.names]
            elif isinstance(inner, ast.ImportFrom):
                names = [inner.module or ""] if inner.level == 0 else ["."]
            else:
                continue
            for name in names:
                if name == "." or name.split(".")[0] == PACKAGE:
                    yield f"{path.relative_to(ROOT)}:{inner.lineno}: {name}"


def test_no_package_import_inside_a_function():
    """Only optional third-party packages (matplotlib, distributed, ...) may be
    imported late; the package's own modules are imported at the top."""
    found = [
        hit
        for path in sorted((ROOT / PACKAGE).rglob("*.py"))
        for hit in _imports_inside_functions(path)
    ]
    assert not found, "\n".join(found)
