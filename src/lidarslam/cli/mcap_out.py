"""``--mcap FILE`` of ``slam2d`` and ``map3d``: a finished run gathered into a :class:`McapRun` and written by
:func:`lidarslam.io.mcap_run.write_mcap_run` (the writer lives in the library; this only collects arrays)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from lidarslam.errors import ConfigError

if TYPE_CHECKING:  # the options are imported with the commands (--help); numpy and the writer only to write
    import numpy as np
    from numpy.typing import NDArray

    from lidarslam.io.mcap_run import ScanRecord
    from lidarslam.types import LaserScan

MCAP_HELP = "Also write the run as MCAP for Foxglove (scans or keyframe clouds, /tf, trajectory, map, loop closures)."
ENCODING_HELP = "MCAP encoding: foxglove (Foxglove protobuf schemas) or ros2 (a ROS 2 bag of ROS types, CDR)."

McapOption = typer.Option("--mcap", help=MCAP_HELP, metavar="FILE")
EncodingOption = typer.Option("--mcap-encoding", help=ENCODING_HELP)


def check_encoding(encoding: str) -> None:
    from lidarslam.io.mcap_run import ENCODINGS

    if encoding not in ENCODINGS:
        raise ConfigError(f"--mcap-encoding: {' or '.join(ENCODINGS)}, got {encoding!r}")


def _lift(T2: NDArray[np.float64]) -> NDArray[np.float64]:
    import numpy as np

    T = np.eye(4)
    T[:2, :2], T[:2, 3] = T2[:2, :2], T2[:2, 2]
    return T


def scan_record(scan: LaserScan, stamp_s: float) -> ScanRecord:
    """The scan with its beams taken as evenly spaced from the first to the last angle, invalid returns NaN, at
    ``stamp_s`` (its trajectory stamp: a timed scan's sweep end) with its beams' timing."""
    import numpy as np

    from lidarslam.io.mcap_run import ScanRecord

    n = len(scan.ranges)
    step = float(scan.angles[-1] - scan.angles[0]) / max(n - 1, 1)
    r = scan.ranges.copy()
    r[~(np.isfinite(r) & (r > scan.range_min) & (r <= scan.range_max))] = np.nan
    return ScanRecord(stamp_s, r, float(scan.angles[0]), step, scan.range_min, min(scan.range_max, 1e6),
                      time_increment_s=scan.time_increment)


def write_slam2d_mcap(path: Path, slam: Any, scans_fed: Sequence[LaserScan], encoding: str) -> None:
    """A :class:`lidarslam.slam2d.Slam2D` run: the scans it used (leading ones that anchored nothing have no pose)
    at their trajectory stamps, the occupancy grid, the point map and the accepted loop closures."""
    import numpy as np

    from lidarslam.io.mcap_run import GridRecord, McapRun, write_mcap_run

    traj = slam.trajectory()
    used = scans_fed[len(scans_fed) - len(traj):]
    grid = slam.occupancy_grid()
    keyframes = [_lift(T.as_matrix()) for T in slam.keyframe_poses()]
    loops = [e for e in slam.graph_edges() if e.kind == "loop"]
    starts = np.array([keyframes[e.i][:3, 3] for e in loops]).reshape(-1, 3)
    ends = np.array([keyframes[e.j][:3, 3] for e in loops]).reshape(-1, 3)
    run = McapRun(
        traj, scans=[scan_record(s, float(t)) for s, t in zip(used, traj.stamps, strict=True)],
        T_body_laser=_lift(used[0].T_base_laser.as_matrix()),
        grid=GridRecord(grid.probabilities(), grid.observed(), grid.resolution_m, tuple(grid.origin)),
        map_points_m=slam.point_map(), closures=(starts, ends))
    write_mcap_run(path, run, encoding=encoding)


def write_map3d_mcap(path: Path, mapper: Any, map_points: NDArray[np.float64], encoding: str,
                     mesh: Any = None) -> None:
    """A :class:`lidarslam.depth3d.mapper.Mapper3D` run: each keyframe's map points in the camera frame at its
    stamp, the point map, the accepted loop closures between keyframes, and the TSDF mesh (an Open3D TriangleMesh)
    when given."""
    import numpy as np

    from lidarslam.io.mcap_run import McapRun, write_mcap_run

    kfs = mapper.keyframes
    loops = [e for e in mapper.edges if e.loop]
    starts = np.array([kfs[e.i].T_world_camera[:3, 3] for e in loops]).reshape(-1, 3)
    ends = np.array([kfs[e.j].T_world_camera[:3, 3] for e in loops]).reshape(-1, 3)
    run = McapRun(mapper.trajectory(), body_frame="camera", clouds=[(kf.stamp, kf.map_points) for kf in kfs],
                  map_points_m=map_points, closures=(starts, ends),
                  mesh=None if mesh is None else (np.asarray(mesh.vertices), np.asarray(mesh.triangles)))
    write_mcap_run(path, run, encoding=encoding)
