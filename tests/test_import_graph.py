"""No import circles in moma_rt, read statically from the source (ast, nothing imported).

Every import counts: module level, inside functions (the lazy ones), under ``if TYPE_CHECKING``. An import
``from X import name`` is an edge to ``X.name`` when that is a module, else to ``X``; ``import a.b.c`` is an
edge to ``a.b.c``. Importing a module also runs its parent packages' ``__init__``, but that is not counted as
an edge (else every package would be in a circle with its children): a package's ``__init__`` is a module
like any other, with the edges it writes itself.

Checked:
- the module graph has no cycle;
- for every package, its direct children (modules and subpackages, each subpackage standing for everything
  under it) import each other without a cycle, so ``eval <-> preview`` style circles between folders show too;
- nothing imports a name from the package root ``moma_rt/__init__.py`` (the root only re-exports).
"""

from __future__ import annotations

import ast
from pathlib import Path

from moma_rt.paths import PACKAGE_DIR


def module_files(package_dir: Path) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package ``__init__``) for every .py file under ``package_dir``."""
    out = {}
    for p in sorted(package_dir.rglob("*.py")):
        parts = list(p.relative_to(package_dir.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts = parts[:-1]
        out[".".join(parts)] = (p, is_package)
    return out


def _absolute(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a relative ``from ...name import`` in ``module`` refers to."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (level - 1)] if level > 1 else base
    return ".".join(base + ([name] if name else []))


def import_graph(package_dir: Path) -> dict[str, dict[str, int]]:
    """Module -> {imported module of the same package: first line}. Module- and function-level imports."""
    modules = module_files(package_dir)
    root = package_dir.name
    graph: dict[str, dict[str, int]] = {}
    for mod, (path, is_package) in modules.items():
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _absolute(mod, is_package, node.level, node.module) if node.level else (node.module or "")
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                if t.split(".")[0] == root and t in modules and t != mod:
                    edges.setdefault(t, node.lineno)
        graph[mod] = edges
    return graph


def find_cycle(graph: dict[str, set[str] | dict[str, int]]) -> list[str] | None:
    """One cycle of a directed graph as a list of nodes (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in graph.get(v, ()):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def package_graphs(graph: dict[str, dict[str, int]]) -> dict[str, dict[str, set[str]]]:
    """Per package P: the graph among P's direct children, each standing for everything under it."""
    packages = {m for m in graph if any(o.startswith(m + ".") for o in graph)}
    out: dict[str, dict[str, set[str]]] = {p: {} for p in packages}
    for src, edges in graph.items():
        for dst in edges:
            for p in packages:
                prefix = p + "."
                if src.startswith(prefix) and dst.startswith(prefix):
                    a = prefix + src[len(prefix):].split(".")[0]
                    b = prefix + dst[len(prefix):].split(".")[0]
                    if a != b:
                        out[p].setdefault(a, set()).add(b)
    return out


# ---------------------------------------------------------------------------------------------------------

def test_the_graph_sees_relative_lazy_and_package_level_circles(tmp_path):
    # A small package with one module circle through a function-level import, and a folder circle.
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "tools").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .a import thing\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "x.py").write_text("from ..tools.y import z\n")
    (pkg / "tools" / "__init__.py").write_text("")
    (pkg / "tools" / "y.py").write_text("import pkg.sub.w\n")
    (pkg / "sub" / "w.py").write_text("from .. import a\n")
    g = import_graph(pkg)
    assert g["pkg.a"] == {"pkg.b": 1} and g["pkg.b"] == {"pkg.a": 2}
    assert g["pkg.sub.x"] == {"pkg.tools.y": 1} and g["pkg.tools.y"] == {"pkg.sub.w": 1}
    assert set(find_cycle(g)) == {"pkg.a", "pkg.b"}
    # No module circle between sub and tools, but the folders import each other.
    folders = package_graphs(g)["pkg"]
    assert folders["pkg.sub"] >= {"pkg.tools", "pkg.a"} and folders["pkg.tools"] == {"pkg.sub"}
    two = {k: folders[k] & {"pkg.sub", "pkg.tools"} for k in ("pkg.sub", "pkg.tools")}
    assert set(find_cycle(two)) == {"pkg.sub", "pkg.tools"}
    assert find_cycle({"pkg.sub": {"pkg.a"}, "pkg.a": {"pkg.tools"}}) is None


def test_moma_rt_has_no_module_cycle():
    graph = import_graph(PACKAGE_DIR)
    assert len(graph) > 60 and "moma_rt.runtime.retargeter" in graph
    assert "moma_rt.io.gltf_rig" in graph["moma_rt.io.gltf_write"]  # the graph holds the real edges
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(
        f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:])) + f" -> {cycle[-1]}"


def test_no_package_imports_its_siblings_in_a_circle():
    circles = {}
    for package, g in package_graphs(import_graph(PACKAGE_DIR)).items():
        if (cycle := find_cycle(g)) is not None:
            circles[package] = " -> ".join(cycle)
    assert not circles, f"folders (or a folder and a module) that import each other: {circles}"


def test_nothing_imports_from_the_package_root():
    graph = import_graph(PACKAGE_DIR)
    upward = sorted(m for m, edges in graph.items() if "moma_rt" in edges)
    assert not upward, f"these modules import a name from moma_rt/__init__.py: {upward}"
