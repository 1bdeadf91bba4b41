"""The README's code runs as written (issue 15: its simulate_scan snippet used an undefined ``rng``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import shared_path

README = Path(__file__).resolve().parents[2] / "README.md"


def python_block(after_heading: str) -> str:
    text = README.read_text()
    section = text[text.index(after_heading):]
    found = re.search(r"```python\n(.*?)```", section, re.S)
    assert found, f"no python block after {after_heading!r}"
    return found.group(1)


def test_the_readers_and_simulator_snippet_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    shared_path("lidar2d", "mit-csail", "mit-csail.clf")
    monkeypatch.chdir(README.parent)  # its paths are relative to the checkout
    scope: dict[str, object] = {}
    exec(compile(python_block("## 2D scans: readers and the simulator"), "README.md", "exec"), scope)
    assert len(scope["scans"]) > 1000  # type: ignore[arg-type]
    assert scope["scan"].pose is not None  # type: ignore[attr-defined]
