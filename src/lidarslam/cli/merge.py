"""``lidarslam merge A B --out C``: two slam2d maps of one place, made separately, joined into one.

A thin shell over :func:`lidarslam.slam2d.merge.merge_maps`: load ``A/map2d.npz`` and ``B/map2d.npz``, place B's
keyframes in A's map by global localization, optimise the joined graph, and write the map folder ``C`` in A's
frame: map2d.npz (which ``slam2d --continue``, ``localize`` and ``merge`` read), map.pgm/.yaml/.png, map.ply,
graph.g2o, config.json (A's) and metrics.json (where B went and what holds it there). Maps that do not overlap,
or not recognisably, are one line and exit 1, and nothing is written.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from lidarslam.cli.app import app
from lidarslam.cli.progress import progress_bar


@app.command("merge", short_help="Join two 2D maps of one place into one.")
def merge_command(
    first: Annotated[Path, typer.Argument(metavar="A", help="A slam2d run folder: the frame of the result.")],
    second: Annotated[Path, typer.Argument(metavar="B", help="A slam2d run folder of the same place.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
) -> None:
    """Join the map of B into the map of A (global localization of B's keyframes in A, one optimised graph)."""
    from lidarslam.runs.folder import json_safe
    from lidarslam.runs.slam2d import write_merged_map
    from lidarslam.slam2d.mapfile import load_map2d
    from lidarslam.slam2d.merge import merge_maps

    a, b = load_map2d(first), load_map2d(second)
    with progress_bar("merge", "maps", enabled=not as_json) as bar:
        bar.add_task(f"placing {second.name} in {first.name}", total=None, rate=0.0)
        start = time.perf_counter()
        merged = merge_maps(a, b)
        seconds = time.perf_counter() - start
        metrics = {
            "first": str(first), "second": str(second),
            "keyframes_first": merged.keyframes_a, "keyframes_second": merged.keyframes_b,
            "keyframes": len(merged.saved.keyframes),
            "second_localized": merged.localized, "second_fitting": merged.agreeing,
            "merge_edges": merged.merge_edges, "merge_edges_dropped": merged.merge_edges_dropped,
            "T_first_second": [merged.T_a_b.x, merged.T_a_b.y, merged.T_a_b.theta], "time_s": seconds,
        }  # fmt: skip
        write_merged_map(out, merged.saved, metrics)
    if as_json:
        typer.echo(json.dumps(json_safe(metrics), allow_nan=False))
    else:
        typer.echo(
            f"{merged.keyframes_a} + {merged.keyframes_b} keyframes joined by {merged.merge_edges} edges "
            f"({merged.agreeing} keyframes of {second} fit {first}) in {seconds:.1f} s -> {out}"
        )
