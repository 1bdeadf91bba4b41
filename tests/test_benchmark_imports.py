"""The benchmarks (benchmarks/*.py, not run by the suite) import only names lidarslam has: a module moved or a
name renamed in src/ shows here, not at the next benchmark run."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _missing(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] == "lidarslam":
            if importlib.util.find_spec(node.module or "") is None:
                out.append(f"{path.name}:{node.lineno} {node.module}")
                continue
            module = importlib.import_module(node.module or "")
            for alias in node.names:
                if not hasattr(module, alias.name):
                    try:
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except ModuleNotFoundError:
                        out.append(f"{path.name}:{node.lineno} {node.module}.{alias.name}")
        elif isinstance(node, ast.Import):
            out += [f"{path.name}:{node.lineno} {a.name}" for a in node.names
                    if a.name.split(".")[0] == "lidarslam" and importlib.util.find_spec(a.name) is None]  # fmt: skip
    return out


def test_every_benchmark_imports_names_lidarslam_has() -> None:
    missing = [name for path in sorted(BENCHMARKS.glob("*.py")) for name in _missing(path)]
    assert missing == []


def test_the_check_finds_a_moved_name(tmp_path: Path) -> None:
    (tmp_path / "old.py").write_text(
        "from lidarslam.scan2d import LaserScan\nfrom lidarslam.types import LaserScan\n"
        "from lidarslam.eval.gone import x\n"
    )
    assert _missing(tmp_path / "old.py") == ["old.py:1 lidarslam.scan2d.LaserScan", "old.py:3 lidarslam.eval.gone"]
