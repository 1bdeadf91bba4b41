"""No function in ``src/`` is longer than 80 lines (its docstring and comments included): a longer one is split
into steps that name themselves. Ruff's complexity rule (C90, ``max-complexity`` in pyproject.toml) bounds
its branches."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_LINES = 80


def _long_functions(root: Path, limit: int) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > limit:
                    out.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({lines} lines)")
    return out


def test_no_function_in_src_is_longer_than_80_lines() -> None:
    assert _long_functions(SRC, MAX_LINES) == []


def test_the_check_finds_a_long_function(tmp_path: Path) -> None:
    pkg = tmp_path / "src"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    (pkg / "m.py").write_text(f"def short():\n    return 1\n\n\nasync def long():\n{body}\n")
    assert _long_functions(pkg, MAX_LINES) == [f"src/m.py:5 long ({MAX_LINES + 1} lines)"]
