"""The end of a localization command (``localize``, ``map3d --map``): a partial run's exit, else the summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from lidarslam.cli.interrupt import INTERRUPTED, Interrupted


def report_localization(
    summary: dict[str, Any], *, unit: str, done: int, total: int, out: Path, as_json: bool, rate_digits: int = 0
) -> None:
    """Exit 130 after Ctrl-C (the ``done`` of ``total`` ``unit``s written); else print ``summary`` as JSON or one
    line. ``summary`` holds ``"partial"``, ``"localized"``, ``"<unit>s"``, ``"first_localized_<unit>"`` and
    ``"<unit>s_per_s"``."""
    from lidarslam.runs.folder import json_safe

    if summary["partial"]:
        raise Interrupted(f"{INTERRUPTED} after {done} of {total} {unit}s: written to {out} (partial)")
    if as_json:
        typer.echo(json.dumps(json_safe(summary), allow_nan=False))
        return
    first = summary[f"first_localized_{unit}"]
    typer.echo(
        f"{summary['localized']} of {summary[unit + 's']} {unit}s localized"
        + (f" (first at {unit} {first})" if first is not None else " (none: see localization.json)")
        + f", {summary[unit + 's_per_s']:.{rate_digits}f} {unit}s/s -> {out}"
    )
