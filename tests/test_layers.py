"""The package's layers: no import circle between its modules and no private name imported from
another module (read from the source: module-level and function-level imports, those under
``if TYPE_CHECKING:`` excepted, since they never run)."""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from pathlib import Path

import batchik

SRC = Path(batchik.__file__).parent


def _module_files(root: Path) -> dict[str, Path]:
    """``{dotted module name: file}`` of the package at ``root`` (a package by its own name)."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = (root.name,) + p.relative_to(root).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


@functools.lru_cache(maxsize=None)
def _imports(root: Path) -> tuple[dict[str, set[str]], list[str]]:
    """The import graph ``{module: modules it imports}`` of the package at ``root`` and the
    ``from X import _name`` of one module from another, as ``"module: _name from X"``."""
    files = _module_files(root)
    pkg = root.name

    def owner(name: str) -> str | None:  # the package's module that holds ``name``
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in files}
    private = []
    for module, path in files.items():
        tree = ast.parse(path.read_text())
        skip = _type_checking_nodes(tree)
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                targets = [(owner(a.name), None) for a in node.names if a.name.split(".")[0] == pkg]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                if source.split(".")[0] != pkg:
                    continue
                targets = [(owner(f"{source}.{a.name}"), a.name) for a in node.names]
            else:
                continue
            for target, name in targets:
                if target is None or target == module:
                    continue
                graph[module].add(target)
                if name and name.startswith("_") and not name.startswith("__"):
                    private.append(f"{module}: {name} from {target}")
    return graph, private


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that reach each other (each a circle of imports), sorted."""
    reach = {}
    for start in graph:
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(graph[m])
        reach[start] = seen
    groups = {tuple(sorted(m2 for m2 in reach[m] if m in reach[m2])) for m in graph if m in reach[m]}
    return sorted(list(g) for g in groups)


def test_no_module_is_part_of_an_import_circle():
    graph, _ = _imports(SRC)
    graph = {m: set(t) for m, t in graph.items()}
    assert len(graph) > 40  # the walk found the package
    assert graph["batchik.robots"] >= {"batchik.kinematics", "batchik.oracle"}  # Robot.fk, Robot.oracle
    assert _cycles(graph) == []


def test_no_module_imports_a_private_name_of_another():
    _, private = _imports(SRC)
    assert private == []


def test_the_walk_finds_a_circle_and_a_private_import(tmp_path):
    """The two checks above on a package made to fail them: a function-level import closes the
    circle, one under TYPE_CHECKING does not."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .c import C\n"
                              "def f():\n    from .b import _g\n    return _g\n")
    (pkg / "b.py").write_text("from .sub import d\n_g = 1\n")
    (pkg / "c.py").write_text("from . import a\nclass C: ...\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "d.py").write_text("import pkg.a\n")
    graph, private = _imports(pkg)
    assert graph == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.sub.d"}, "pkg.c": {"pkg.a"},
                     "pkg.sub": set(), "pkg.sub.d": {"pkg.a"}}
    assert _cycles(graph) == [["pkg.a", "pkg.b", "pkg.sub.d"]]
    assert private == ["pkg.a: _g from pkg.b"]


def test_kinematics_tasks_and_the_oracle_import_robot_for_annotations_only():
    """In a fresh interpreter: the modules that Robot's methods call import without batchik.robots,
    so that Robot.fk, .jacobian, .expand and .oracle call down, never round in a circle."""
    code = ("import sys, batchik.kinematics, batchik.tasks, batchik.oracle; "
            "print('batchik.robots' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
