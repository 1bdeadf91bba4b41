"""``lidarslam export RUN_DIR --format ...``: a finished ``slam2d`` or ``map3d`` run folder in other formats
(:func:`lidarslam.io.export.export_run`): the point map as PCD or LAS/LAZ, the mesh as glTF/GLB, the trajectory as
KITTI poses. A folder that is not a run, a missing source file or an unreadable one is one line and exit code 1."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from lidarslam.cli.app import app

# the names of lidarslam.io.export.EXPORT_FORMATS, spelt out so that --help needs no numpy
# (tests/cli/test_export_cli.py holds them equal)
FORMAT_NAMES = ("pcd", "las", "laz", "glb", "gltf", "kitti")


@app.command("export", short_help="Convert a run folder: PCD, LAS/LAZ, glTF/GLB, KITTI.")
def export_command(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR", help="A run folder of slam2d or map3d.")],
    formats: Annotated[list[str] | None, typer.Option(
        "--format", metavar="FORMAT", help=f"One of {', '.join(FORMAT_NAMES)}; repeat it or separate by commas "
        "(default: every format whose source the folder holds).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write here instead of into RUN_DIR.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the files written as JSON.")] = False,
) -> None:
    """Convert a finished run folder: map.ply to map.pcd / map.las / map.laz, mesh.ply or mesh.obj to mesh.glb /
    mesh.gltf, trajectory.tum to trajectory.kitti (with times.txt)."""
    from lidarslam.io.export import export_run

    names = [n.strip() for f in formats or () for n in f.split(",") if n.strip()]
    written = export_run(run_dir, names, out_dir=out)
    if as_json:
        typer.echo(json.dumps({"written": [str(p) for p in written]}))
        return
    for path in written:
        typer.echo(str(path))
