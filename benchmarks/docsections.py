"""Rewriting one benchmark's ``## `` section of docs/BENCHMARKS.md, keeping what people wrote into it by hand.

A benchmark regenerates its tables; analyses, ablations and one-off measurements that its script does not
produce live in ``### `` subsections of the same section. :func:`replace_section` puts the new body in place
of the old one and appends every old ``### `` subsection whose heading the new body does not have, in their
old order, so a re-run refreshes the figures without deleting the notes.
"""

from __future__ import annotations

import re
from pathlib import Path


def subsections(body: str) -> dict[str, str]:
    """The ``### `` subsections of a section body by heading line (each up to the next ``### ``)."""
    parts = re.split(r"(?m)^(?=### )", body)
    return {p.splitlines()[0].strip(): p.strip() for p in parts if p.startswith("### ")}


def replace_section(doc: Path, heading: str, body: str) -> None:
    """Write ``body`` (without its ``## `` heading line) as section ``heading`` of ``doc``; the old section's
    hand-written ``### `` subsections that ``body`` does not generate are kept after it. A missing section
    is appended at the end of the file."""
    text = doc.read_text(encoding="utf-8") if doc.exists() else "# Benchmarks\n"
    start = text.find(heading + "\n")
    if start < 0:
        text = text.rstrip() + "\n\n" + heading + "\n"
        start = text.find(heading + "\n")
    after = start + len(heading) + 1
    nxt = text.find("\n## ", after)
    end = nxt + 1 if nxt >= 0 else len(text)
    generated = subsections(body)
    kept = [part for title, part in subsections(text[after:end]).items() if title not in generated]
    new_body = "\n\n".join([body.strip(), *kept])
    doc.write_text(text[:start] + heading + "\n\n" + new_body + "\n\n" + text[end:], encoding="utf-8")
