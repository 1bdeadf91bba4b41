"""``lidarslam slam2d LOG --out DIR`` (the ``eval`` commands live in :mod:`lidarslam.cli.evaluate`).

A thin shell over :class:`lidarslam.slam2d.Slam2D`: read the log, feed the scans with a progress bar,
write the run folder (trajectory.tum, map.pgm/.yaml/.png, map.ply, graph.g2o, metrics.json, config.json).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from lidarslam.cli.app import app
from lidarslam.cli.jsonout import json_safe
from lidarslam.errors import ReaderError, SlamError
from lidarslam.scan2d import LaserScan


def read_log(path: Path) -> list[LaserScan]:
    """Every scan of a 2D log, by the project's reader registry (CARMEN alone while it is missing)."""
    if not path.exists():
        raise ReaderError(f"{path}: no such file or folder")
    from lidarslam.io.registry import read_scans

    scans = list(read_scans(path))
    if not scans:
        raise SlamError(f"{path}: the log holds no scans")
    return scans


@app.command("slam2d")
def slam2d_command(
    log: Annotated[Path, typer.Argument(help="A 2D lidar log (CARMEN .clf/.log/.gz, ROS bag, Hokuyo/YDLIDAR .dat).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    config: Annotated[Path | None, typer.Option("--config", help="JSON or TOML config overriding defaults.")] = None,
    plot: Annotated[bool, typer.Option("--plot", help="Also write map_trajectory.png with the graph.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
) -> None:
    """2D SLAM of a log: trajectory, occupancy map, point map, pose graph and metrics."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from lidarslam.slam2d import Slam2D, Slam2DConfig

    cfg = Slam2DConfig.load(config) if config is not None else Slam2DConfig()
    read_start = time.perf_counter()
    scans = read_log(log)
    read_s = time.perf_counter() - read_start
    slam = Slam2D(cfg)
    start = time.perf_counter()
    with Progress(
        TextColumn("[bold]slam2d[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]:>7.1f} scans/s"),
        TimeRemainingColumn(),
        disable=as_json,
        transient=True,
    ) as progress:
        task = progress.add_task("scans", total=len(scans), rate=0.0)
        for k, scan in enumerate(scans):
            slam.add_scan(scan)
            if k % 10 == 9 or k == len(scans) - 1:
                rate = (k + 1) / max(time.perf_counter() - start, 1e-9)
                progress.update(task, completed=k + 1, rate=rate)
    slam.finish()
    run_s = time.perf_counter() - start
    metrics = write_run(slam, out, read_s=read_s, run_s=run_s, plot=plot)
    if as_json:
        typer.echo(json.dumps(json_safe(metrics), allow_nan=False))
    else:
        typer.echo(
            f"{metrics['scans_used']} scans, {metrics['keyframes']} keyframes, "
            f"{metrics['closures_accepted']} closures accepted / {metrics['closures_rejected']} rejected, "
            f"{metrics['scans_per_s']:.1f} scans/s, {metrics['real_time_factor']:.1f}x real time -> {out}"
        )
        for warning in metrics["warnings"]:
            typer.echo(f"warning: {warning}", err=True)


def write_run(slam: Any, out: Path, *, read_s: float, run_s: float, plot: bool = False) -> dict[str, Any]:
    """Write the run folder of a finished :class:`Slam2D`; returns the metrics written to metrics.json."""
    from lidarslam.io.g2o import G2oEdge, write_g2o
    from lidarslam.io.map_server import write_map_server
    from lidarslam.io.pointcloud import write_ply
    from lidarslam.io.tum import write_tum

    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", slam.trajectory())
    grid_start = time.perf_counter()
    grid = slam.occupancy_grid()
    probs, seen = grid.probabilities(), grid.observed()
    write_map_server(out / "map.yaml", probs, grid.resolution_m, grid.origin, observed=seen)
    write_map_server(out / "map_png.yaml", probs, grid.resolution_m, grid.origin, observed=seen, image_format="png")
    (out / "map_png.png").replace(out / "map.png")
    (out / "map_png.yaml").unlink()
    grid_s = time.perf_counter() - grid_start
    pts = slam.point_map()
    write_ply(out / "map.ply", np.column_stack((pts, np.zeros(len(pts)))))
    edges = [G2oEdge(e.i, e.j, e.T_i_j, e.information) for e in slam.graph_edges()]
    write_g2o(out / "graph.g2o", slam.keyframe_poses(), edges)
    slam.config.save(out / "config.json")
    metrics = slam.metrics_dict()
    duration = metrics["data_duration_s"]
    metrics.update(
        {
            "time_read_s": read_s,
            "time_slam_s": run_s,
            "time_grid_s": grid_s,
            "scans_per_s": metrics["scans_used"] / max(run_s, 1e-9),
            "real_time_factor": duration / max(run_s, 1e-9),
            "grid_cells": list(grid.shape),
        }
    )
    if plot:
        from lidarslam.viz.slam2d_plots import plot_slam2d

        plot_slam2d(out / "map_trajectory.png", grid, slam.poses(), slam.keyframe_poses(), slam.graph_edges())
    (out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2, allow_nan=False) + "\n")
    return metrics
