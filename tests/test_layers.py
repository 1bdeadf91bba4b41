"""The house's layers, read from the source (ast): every import points down, and no import cycle exists.

Every import counts: module level, inside functions (lazy imports) and under ``TYPE_CHECKING``. A package may
import only packages of a lower layer (its own modules aside); within a layer, packages do not import each
other. The README's layer sentence and drawing show the same table.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "lidarslam"

#: Bottom to top; ``lidarslam`` is the package's own ``__init__``.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors",),
    ("lidarslam", "configfile", "geometry"),
    ("types", "posegraph"),
    ("io", "sim"),
    ("scan2d",),
    ("eval",),
    ("slam2d", "depth3d"),
    ("experiments",),
    ("viz",),
    ("runs",),
    ("service",),
    ("cli",),
)
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(modules: dict[str, Path]) -> dict[str, dict[str, int]]:
    """module -> {imported lidarslam module: line}, every import statement of the file."""
    graph: dict[str, dict[str, int]] = defaultdict(dict)
    for name, path in modules.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].setdefault(target, node.lineno)
    return graph


def _layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


MODULES = _modules()
GRAPH = _imports(MODULES)


def test_every_package_has_a_layer() -> None:
    missing = sorted({_layer_of(m) for m in MODULES} - set(RANK))
    assert not missing, f"packages without a layer in LAYERS: {missing}"


def test_imports_point_down() -> None:
    upward = [
        f"{MODULES[a].relative_to(SRC)}:{line} imports {b} ({_layer_of(a)} -> {_layer_of(b)})"
        for a, targets in GRAPH.items()
        for b, line in targets.items()
        if _layer_of(a) != _layer_of(b) and RANK[_layer_of(b)] >= RANK[_layer_of(a)]
    ]
    assert not upward, "imports that do not point down:\n" + "\n".join(sorted(upward))


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(set(graph) | {t for targets in graph.values() for t in targets}):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, {}))))]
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
                    work.append((child, iter(sorted(graph.get(child, {})))))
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
                    found.append(sorted(component))
    return found


def test_no_import_cycle() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles (every import counted, lazy ones too):\n" + "\n".join(map(str, cycles))


def test_the_checks_catch_an_upward_import_and_a_cycle() -> None:
    graph = {"lidarslam.io.a": {"lidarslam.slam2d.b": 1}, "lidarslam.slam2d.b": {"lidarslam.io.a": 2}}
    assert _cycles(graph) == [["lidarslam.io.a", "lidarslam.slam2d.b"]]
    assert RANK[_layer_of("lidarslam.slam2d.b")] > RANK[_layer_of("lidarslam.io.a")]


@pytest.mark.parametrize("names", LAYERS[1:], ids=lambda names: "+".join(names))
def test_the_readme_draws_each_layer(names: tuple[str, ...]) -> None:
    readme = (SRC.parent / "README.md").read_text(encoding="utf-8")
    drawing = readme[readme.index("```mermaid") :]
    drawing = drawing[: drawing.index("```", 3)]
    for name in names:
        if name != "lidarslam":
            assert name in drawing, f"README's layer drawing lacks {name}"


def _third_party_importers(package: str) -> list[str]:
    """The lidarslam modules that import the third-party ``package`` (any import statement, lazy ones too)."""
    out = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            if any(n == package or n.startswith(package + ".") for n in names):
                out.append(name)
                break
    return sorted(out)


def test_one_module_builds_gtsam_graphs() -> None:
    assert _third_party_importers("gtsam") == ["lidarslam.posegraph"]
