"""``lidarslam map3d CAPTURE --map DIR --out OUT``: localization only, in a saved 3D map, the map left unchanged.

A thin shell over :class:`lidarslam.depth3d.relocalize.Relocalizer`: load ``DIR`` (a ``lidarslam map3d`` run
folder: its ``map.ply``, the ``config.json`` whose preprocessing turns depth into points, the ``trajectory.tum``
whose camera positions orient the map's normals), read the capture, localize every frame without an initial
pose, and write ``OUT/trajectory.tum`` (the localized frames, T_map_camera at their stamps, in the map's frame:
its first camera, not the capture's world frame) and ``OUT/localization.json`` (per frame: status, pose as
x y z qx qy qz qw, score, RMSE, covariance, why not localized; and a summary). The camera's intrinsics come from
the capture. Ctrl-C writes the frames done so far, marked ``"partial": true``, and exits 130.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.cli.interrupt import INTERRUPTED, Interrupted, stop_on_ctrl_c
from lidarslam.cli.localization_report import report_localization
from lidarslam.cli.progress import progress_bar
from lidarslam.errors import ConfigError, DepthError, LidarSlamError, ReaderError

RUN_FILES = ("trajectory.tum", "localization.json")
MAP_FILES = ("map.ply", "config.json", "trajectory.tum")


def check_localize_options(given: dict[str, bool]) -> None:
    """Options of map3d that mean nothing without mapping (``given``: option name -> whether it was given)."""
    refused = [name for name, on in given.items() if on]
    if refused:
        raise ConfigError(f"{', '.join(refused)}: not with --map (localization only: the map is not changed)")


def load_map_folder(map_dir: Path) -> tuple[Any, Any]:
    """(the RelocalizationMap of a map3d run folder, its MapperConfig); one line naming the folder when it is
    not one."""
    from lidarslam.depth3d.config import config_from_dict
    from lidarslam.depth3d.relocalize import RelocalizationMap
    from lidarslam.io.pointcloud import read_ply
    from lidarslam.io.tum import read_tum

    if not map_dir.is_dir():
        raise ReaderError(f"{map_dir}: no such map folder (give a lidarslam map3d run folder)")
    missing = [name for name in MAP_FILES if not (map_dir / name).is_file()]
    if missing:
        raise ReaderError(f"{map_dir}: not a lidarslam map3d run folder (no {', '.join(missing)})")
    try:
        config = config_from_dict(json.loads((map_dir / "config.json").read_text()))
    except (ValueError, LidarSlamError) as err:
        raise ReaderError(f"{map_dir / 'config.json'}: not a map3d config: {err}") from err
    points = read_ply(map_dir / "map.ply").points
    viewpoints = read_tum(map_dir / "trajectory.tum").poses[:, :3, 3]
    try:
        return RelocalizationMap(points, viewpoints=viewpoints), config
    except DepthError as err:
        raise ReaderError(f"{map_dir / 'map.ply'}: {err}") from err


def localize_capture(capture: Path, map_dir: Path, out: Path, *, rate: float | None, depth_topic: str | None,
                     as_json: bool) -> None:  # fmt: skip
    """Localize every frame of ``capture`` in ``map_dir``'s map; write ``out``; print one line or the summary."""
    import open3d as o3d

    from lidarslam.cli.logs import read_capture_or_name_inside
    from lidarslam.depth3d.preprocess import frame_points, frame_stride
    from lidarslam.depth3d.relocalize import Relocalizer

    relocalization_map, config = load_map_folder(map_dir)
    pre = config.preprocess
    try:  # Open3D's warnings (a RANSAC falling back from its mutual filter) would land on stdout, amid --json
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), \
                progress_bar("localize", "frames", enabled=not as_json) as bar:  # fmt: skip
            if depth_topic is not None:
                from lidarslam.io.rosbag.depth import read_depth_rosbag

                cap = read_depth_rosbag(capture, depth_topic=depth_topic).subsampled(rate)
            else:
                cap = read_capture_or_name_inside(capture).subsampled(rate)
            localizer = Relocalizer(relocalization_map)
            task = bar.add_task(capture.name, total=len(cap.frames), rate=0.0)
            rows: list[dict[str, Any]] = []
            rays: dict[Any, Any] = {}
            start = time.perf_counter()
            with stop_on_ctrl_c() as stop:
                for k in range(len(cap.frames)):
                    if stop.requested:
                        break
                    frame = cap.frames[k]
                    t = time.perf_counter()
                    res = localizer.localize(frame_points(frame, pre, frame_stride(frame, pre), rays))
                    rows.append(_row(k, frame.stamp, res, time.perf_counter() - t))
                    bar.update(task, completed=k + 1, rate=(k + 1) / max(time.perf_counter() - start, 1e-9))
            summary = _summary(rows, len(cap.frames), time.perf_counter() - start, map_dir)
            _write(out, rows, summary)
    except KeyboardInterrupt:
        raise Interrupted(f"{INTERRUPTED}: nothing written") from None
    report_localization(summary, unit="frame", done=len(rows), total=len(cap.frames), out=out, as_json=as_json,
                        rate_digits=1)  # fmt: skip


def _row(index: int, stamp: float, res: Any, seconds: float) -> dict[str, Any]:
    from lidarslam.geometry.se3 import quaternion_from_matrix

    pose = None
    if res.pose is not None:
        t, q = quaternion_from_matrix(res.pose)
        pose = [*t.tolist(), *q.tolist()]
    cov = None if res.covariance is None else res.covariance.tolist()
    return {"frame": index, "stamp": stamp, "status": res.status, "pose": pose, "score": res.score,
            "rmse_m": res.rmse_m, "covariance": cov, "reason": res.reason, "seconds": seconds}  # fmt: skip


def _summary(rows: list[dict[str, Any]], total: int, seconds: float, map_dir: Path) -> dict[str, Any]:
    localized = [r for r in rows if r["pose"] is not None]
    return {
        "map": str(map_dir), "frames": total, "frames_done": len(rows), "partial": len(rows) < total,
        "localized": len(localized), "first_localized_frame": localized[0]["frame"] if localized else None,
        "statuses": {s: sum(r["status"] == s for r in rows) for s in ("global", "tracked", "lost", "not localized")},
        "time_s": seconds, "frames_per_s": len(rows) / max(seconds, 1e-9),
        "pose_format": "x y z qx qy qz qw, T_map_camera (the map's frame: its first camera)",
    }  # fmt: skip


def _write(out: Path, rows: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    from lidarslam.geometry.se3 import matrix_from_quaternion
    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.io.tum import write_tum
    from lidarslam.runs.folder import json_safe, staged_run_folder

    with staged_run_folder(out, outputs=RUN_FILES) as stage:
        done = [r for r in rows if r["pose"] is not None]
        stamps = np.array([r["stamp"] for r in done], dtype=np.float64)
        poses = np.array([matrix_from_quaternion(r["pose"][:3], r["pose"][3:]) for r in done]).reshape(-1, 4, 4)
        write_tum(stage / "trajectory.tum", Trajectory(stamps, poses))
        body = {"summary": summary, "frames": rows}
        (stage / "localization.json").write_text(json.dumps(json_safe(body), indent=1, allow_nan=False) + "\n")
