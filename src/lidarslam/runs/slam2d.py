"""The run folder of a 2D SLAM run: trajectory.tum, map.pgm/.yaml/.png (ROS map_server), map.ply, graph.g2o,
map2d.npz (the map that loads back: :mod:`lidarslam.slam2d.mapfile`), config.json and metrics.json, written whole
or not at all (:mod:`lidarslam.runs.folder`); the map.* grid files alone for a merged map."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.io.g2o import G2oEdge, write_g2o
from lidarslam.io.map_server import write_map_server
from lidarslam.io.pointcloud import write_ply
from lidarslam.io.tum import write_tum
from lidarslam.runs.folder import staged_run_folder, write_json
from lidarslam.slam2d.grid import OccupancyGrid
from lidarslam.slam2d.mapfile import SavedMap2D
from lidarslam.slam2d.pipeline import Slam2D

SLAM2D_FILES = ("trajectory.tum", "map.pgm", "map.yaml", "map.png", "map.ply", "graph.g2o", "map2d.npz",
                "map_trajectory.png", "config.json", "metrics.json")  # fmt: skip
MERGED_FILES = ("map2d.npz", "map.pgm", "map.yaml", "map.png", "map.ply", "graph.g2o", "config.json", "metrics.json")


def write_slam2d_run(slam: Slam2D, out: Path, *, read_s: float, run_s: float, plot: bool = False,
              scans_total: int | None = None, odometry: str | None = None,
              reader_warnings: Sequence[str] = ()) -> dict[str, Any]:  # fmt: skip
    """Write the run folder of a :class:`Slam2D`; returns the metrics written to metrics.json.

    ``scans_total`` marks a partial run (stopped before the end of a log of that many scans, not finished):
    metrics.json then says ``"partial": true``. ``odometry`` (:func:`lidarslam.cli.slam2d.odometry_mode`) becomes its
    ``"odometry"``; ``reader_warnings`` come first in its ``"warnings"``. The folder appears whole or not at all.
    """
    with staged_run_folder(out, outputs=SLAM2D_FILES) as stage:
        write_tum(stage / "trajectory.tum", slam.trajectory())
        grid_start = time.perf_counter()
        grid = slam.occupancy_grid()
        write_grid(stage, grid)
        grid_s = time.perf_counter() - grid_start
        pts = slam.point_map()
        write_ply(stage / "map.ply", np.column_stack((pts, np.zeros(len(pts)))))
        edges = [G2oEdge(e.i, e.j, e.T_i_j, e.information) for e in slam.graph_edges()]
        write_g2o(stage / "graph.g2o", slam.keyframe_poses(), edges)
        slam.saved_map().save(stage)  # map2d.npz: the map that loads back
        slam.config.save(stage / "config.json")
        metrics = slam.metrics_dict()
        duration = metrics["data_duration_s"]
        metrics.update(
            {
                **({} if odometry is None else {"odometry": odometry}),
                "warnings": [*reader_warnings, *metrics["warnings"]],
                "partial": scans_total is not None,
                "time_read_s": read_s,
                "time_slam_s": run_s,
                "time_grid_s": grid_s,
                "scans_per_s": metrics["scans_used"] / max(run_s, 1e-9),
                "real_time_factor": duration / max(run_s, 1e-9),
                "grid_cells": list(grid.shape),
            }
        )
        if scans_total is not None:
            metrics["scans_in_log"] = scans_total
        if plot:  # matplotlib only when asked
            from lidarslam.viz.slam2d_plots import plot_slam2d

            plot_slam2d(stage / "map_trajectory.png", grid, slam.poses(), slam.keyframe_poses(), slam.graph_edges())
        write_json(stage / "metrics.json", metrics)
    return metrics


def write_grid(folder: Path, grid: OccupancyGrid) -> None:
    """An :class:`lidarslam.slam2d.grid.OccupancyGrid` as ROS map_server files: map.pgm + map.yaml, and map.png."""
    probs, seen = grid.probabilities(), grid.observed()
    write_map_server(folder / "map.yaml", probs, grid.resolution_m, grid.origin, observed=seen)
    write_map_server(folder / "map_png.yaml", probs, grid.resolution_m, grid.origin, observed=seen,
                     image_format="png")  # fmt: skip
    (folder / "map_png.png").replace(folder / "map.png")
    (folder / "map_png.yaml").unlink()


def write_merged_map(out: Path, saved: SavedMap2D, metrics: dict[str, Any]) -> None:
    """The map folder of ``lidarslam merge``: map2d.npz, the grid files, map.ply, graph.g2o, config.json (the
    first map's) and metrics.json, whole or not at all."""
    with staged_run_folder(out, outputs=MERGED_FILES) as stage:
        saved.save(stage)
        write_grid(stage, saved.occupancy_grid())
        pts = saved.world_points()
        write_ply(stage / "map.ply", np.column_stack((pts, np.zeros(len(pts)))))
        write_g2o(stage / "graph.g2o", saved.keyframe_poses(),
                  [G2oEdge(e.i, e.j, e.T_i_j, e.information) for e in saved.edges])  # fmt: skip
        saved.slam2d_config().save(stage / "config.json")
        write_json(stage / "metrics.json", metrics)
