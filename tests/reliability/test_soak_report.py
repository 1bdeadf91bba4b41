"""``make soak`` (benchmarks/soak.py) writes only its own marked blocks of docs/RELIABILITY.md: before, it rewrote
the whole file, dropping the hand-written sections (issue 14's table, the bugs found, what is still open)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import soak  # noqa: E402

ATTACK_ROW = {"test": "test_x.py", "outcome": "4 x 401", "as_expected": True, "seconds": 1.0,
              "server_rss_mb": [190, 194, 190], "worker_rss_mb": [220, 226, 225], "bystander_uploads": 10,
              "bystander_p50_ms": 7.5, "bystander_p95_ms": 10.9, "bystander_errors": [],
              "bystander_caught_up_s": 0.1, "goal_met": True}  # fmt: skip


def attacks_results() -> dict[str, Any]:
    return {
        "date": "2026-12-24 01:00 UTC",
        "machine": "x86_64, 2 cores",
        "phases": ["attacks"],
        "duration_min": 3.0,
        "attacks": {
            "attacks": {"stalled bodies": ATTACK_ROW},
            "corrupt": {"SQLite, 0 bytes": "exit 1"},
            "summary": "34 passed in 99s",
        },
    }


def test_a_partial_run_rewrites_only_its_blocks(tmp_path: Path) -> None:
    doc = tmp_path / "RELIABILITY.md"
    doc.write_text(
        "# Reliability\n\nWritten by hand, first.\n\n<!-- soak:load -->\nold load table\n<!-- /soak:load -->\n\n"
        "## Service hardening (issue 14)\n\nhand-written table\n\n<!-- soak:attacks -->\nold attacks\n"
        "<!-- /soak:attacks -->\n\n## Still open\n\n- by hand\n",
        encoding="utf-8",
    )
    soak.write_report(attacks_results(), doc, "nice .venv/bin/python benchmarks/soak.py --phases attacks")
    text = doc.read_text(encoding="utf-8")
    for kept in ("Written by hand, first.", "old load table", "## Service hardening (issue 14)\n\nhand-written table",
                 "## Still open\n\n- by hand\n"):  # fmt: skip
        assert kept in text, kept
    assert "old attacks" not in text
    block = text[text.index("<!-- soak:attacks -->") : text.index("<!-- /soak:attacks -->")]
    assert "| stalled bodies (`test_x.py`) | 4 x 401 | 1.0 | 190 / 194 / 190 |" in block, block
    assert "34 passed in 99s" in block and "soak run of 2026-12-24 01:00 UTC" in block
    assert text.index("<!-- soak:attacks -->") < text.index("## Still open")  # in place, not appended
    assert text.count("<!-- soak:header -->") == 1  # a block the file lacked is appended once
    soak.write_report(attacks_results(), doc, "again")
    assert doc.read_text(encoding="utf-8").count("<!-- soak:header -->") == 1


def test_the_real_document_keeps_its_hand_written_sections(tmp_path: Path) -> None:
    doc = tmp_path / "RELIABILITY.md"
    original = (ROOT / "docs" / "RELIABILITY.md").read_text(encoding="utf-8")
    doc.write_text(original, encoding="utf-8")
    soak.write_report(attacks_results(), doc, "nice .venv/bin/python benchmarks/soak.py --phases attacks")
    text = doc.read_text(encoding="utf-8")
    for section in ("## Service hardening (issue 14)", "## Bugs these attacks found (fixed)", "## Still open"):
        start = original.index(section)
        end = original.find("\n## ", start + 1)
        assert original[start:end] in text, section
    for block in ("fuzz", "api", "uploads", "crashes", "load"):  # the phases not run: as they were
        start = original.index(f"<!-- soak:{block} -->")
        end = original.index(f"<!-- /soak:{block} -->")
        assert original[start:end] in text, block


def test_every_phase_renders_the_tables_of_its_results(tmp_path: Path) -> None:
    """The saved results of the last full run (docs/RELIABILITY.json) rendered again give the blocks in the document
    (which the single-file report of that run wrote), line for line but the stamp naming the run."""
    import json

    results = json.loads((ROOT / "docs" / "RELIABILITY.json").read_text(encoding="utf-8"))
    results["phases"] = list(soak.PHASES)
    if "attacks" not in results:
        results["attacks"] = attacks_results()["attacks"]
    original = (ROOT / "docs" / "RELIABILITY.md").read_text(encoding="utf-8")
    doc = tmp_path / "RELIABILITY.md"
    doc.write_text(original, encoding="utf-8")
    soak.write_report(results, doc, "nice .venv/bin/python benchmarks/soak.py")
    text = doc.read_text(encoding="utf-8")

    def block(doc_text: str, name: str) -> list[str]:
        body = doc_text[doc_text.index(f"<!-- soak:{name} -->") : doc_text.index(f"<!-- /soak:{name} -->")]
        return [line for line in body.splitlines() if not line.startswith("(phase `")]

    for name in ("fuzz", "api", "uploads", "crashes", "load"):
        assert block(text, name) == block(original, name), name
