"""The house plan holds (rtvla_edge/__init__.py's docstring): no import cycle among rtvla_edge's
modules, imports inside function bodies included; pyproject.toml's import contracts kept; the
package top holds subpackages only; files and functions stay small enough to read."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rtvla_edge"
MAX_FILE_LINES = 450
MAX_FUNCTION_LINES = 80


@pytest.fixture(scope="module")
def graph():
    # grimp reads every import statement of every module, those inside functions too.
    return grimp.build_graph("rtvla_edge", cache_dir=None)


def import_cycles(graph) -> list[list[str]]:
    """The strongly connected components of two or more modules (Tarjan, iterative)."""
    modules = sorted(graph.modules)
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []
    for root in modules:
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
    return cycles


def test_the_cycle_finder_sees_a_cycle_closed_inside_a_function(tmp_path, monkeypatch):
    package = tmp_path / "cyclic_probe"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from cyclic_probe import b\n")
    (package / "b.py").write_text("def late():\n    from cyclic_probe import a\n    return a\n")
    (package / "c.py").write_text("from cyclic_probe import a\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert import_cycles(grimp.build_graph("cyclic_probe", cache_dir=None)) == [["cyclic_probe.a", "cyclic_probe.b"]]


def test_no_import_cycles_inside_rtvla_edge(graph):
    assert import_cycles(graph) == []


def test_import_contracts_are_kept(monkeypatch):
    from importlinter.cli import lint_imports

    monkeypatch.chdir(ROOT)  # lint-imports reads pyproject.toml from the working directory
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True) == 0


def test_the_package_top_holds_subpackages_only():
    loose = sorted(p.name for p in PACKAGE.iterdir() if p.suffix == ".py" and p.name != "__init__.py")
    assert loose == []


def python_files():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_no_file_is_over_the_limit():
    long = {str(p.relative_to(ROOT)): n for p in python_files()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_FILE_LINES}
    assert long == {}


def test_no_function_is_over_the_limit():
    long = {}
    for path in python_files():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"] = lines
    assert long == {}


def test_rtvla_edge_is_imported_from_this_checkout():
    import rtvla_edge

    assert Path(rtvla_edge.__file__).resolve().parent == PACKAGE.resolve(), os.environ.get("PYTHONPATH")
