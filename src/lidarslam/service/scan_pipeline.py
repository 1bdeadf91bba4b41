"""The pipeline of a 2D scan session (kind ``lidar2d``): its session parameters, its core
(:class:`lidarslam.slam2d.pipeline.Slam2D`, or a core in a saved map), its stored scans (layout ``ls2d-v1``)
read into :class:`lidarslam.types.LaserScan`, its point map and occupancy grid."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import LidarSlamError, ServiceError
from lidarslam.geometry import SE2
from lidarslam.service.codec import SCAN_ENCODING, UploadError, check_finite, decode_scan
from lidarslam.service.config_bounds import check_grid_cells
from lidarslam.service.in_map import BaseMap, core_in_map
from lidarslam.service.live_map import ScanLiveMap
from lidarslam.service.pipeline_base import FramePipeline


def se2_to_matrix4(T: SE2) -> NDArray[np.float64]:
    """An SE(2) pose as a (4, 4) SE(3) matrix in the z = 0 plane."""
    out = np.eye(4)
    c, s = math.cos(T.theta), math.sin(T.theta)
    out[:2, :2] = [[c, -s], [s, c]]
    out[0, 3], out[1, 3] = T.x, T.y
    return out


# -------------------------------------------------------------------- session parameters
def _beam_layout(params: dict[str, Any], max_beams: int) -> dict[str, Any]:
    """The beam angles: a list, or angle_min + angle_increment * (0 .. beam_count-1), or neither."""
    angles = params.get("angles")
    if angles is not None:
        if not isinstance(angles, list) or not 0 < len(angles) <= max_beams:
            raise UploadError(f"angles must be a list of 1..{max_beams} radians", 422, "angles")
        return {"angles": [check_finite(a, "angles") for a in angles]}
    if params.get("angle_min") is None:
        return {}
    n = params.get("beam_count")
    if isinstance(n, bool) or not isinstance(n, int) or not 0 < n <= max_beams:
        raise UploadError(f"beam_count must be an integer in 1..{max_beams}", 422, "beam_count")
    amin = check_finite(params["angle_min"], "angle_min")
    inc = check_finite(params.get("angle_increment"), "angle_increment")
    if inc == 0 or abs(amin) > 4 * math.pi or abs(amin + inc * n) > 4 * math.pi:
        raise UploadError("angle_min/angle_increment must span a field of view within ±4π", 422, "angles")
    return {"angle_min": amin, "angle_increment": inc, "beam_count": n}


def check_scan_params(params: dict[str, Any], *, max_beams: int, max_pixels: int) -> dict[str, Any]:
    """The 2D sensor parameters of a new session, normalised (beam layout, range limits, T_base_laser). Raises
    UploadError (422)."""
    out = _beam_layout(params, max_beams)
    rmin = check_finite(params.get("range_min", 0.0), "range_min")
    rmax = check_finite(params.get("range_max", 1000.0), "range_max")
    if not 0 <= rmin < rmax:
        raise UploadError(f"range_min {rmin} and range_max {rmax} must satisfy 0 <= min < max", 422, "range_max")
    out.update(range_min=rmin, range_max=rmax)
    tbl = params.get("T_base_laser")
    if tbl is not None:
        if not isinstance(tbl, list) or len(tbl) != 3:
            raise UploadError("T_base_laser must be [x, y, theta]", 422, "T_base_laser")
        out["T_base_laser"] = [check_finite(v, "T_base_laser") for v in tbl]
    dt = check_finite(params.get("time_increment", 0.0), "time_increment")
    beams = len(out["angles"]) if "angles" in out else out.get("beam_count", 0)
    if abs(dt) * beams > 1.0:
        raise UploadError(f"time_increment {dt} s makes a sweep of {beams} beams longer than a second", 422,
                          "time_increment")  # fmt: skip
    if dt:
        out["time_increment"] = dt
    return out


def _session_angles(params: dict[str, Any]) -> NDArray[np.float64] | None:
    """The session's beam angles (None: every scan brings its own)."""
    if "angles" in params:
        return np.asarray(params["angles"], dtype=np.float64)
    if "angle_min" in params:
        n = int(params["beam_count"])
        return params["angle_min"] + params["angle_increment"] * np.arange(n, dtype=np.float64)
    return None


# -------------------------------------------------------------------- the pipeline
class ScanPipeline(FramePipeline):
    """A 2D scan session's mapping state (in the map ``base`` when given: its core localizes in it or continues
    it). A ConfigError when the session's config does not build a core."""

    KIND = "lidar2d"
    ENCODING = SCAN_ENCODING
    TRACKER = ScanLiveMap
    check_params = staticmethod(check_scan_params)

    def __init__(self, params: dict[str, Any], base: BaseMap | None = None) -> None:
        from lidarslam.slam2d.config import Slam2DConfig
        from lidarslam.slam2d.pipeline import Slam2D

        self._start(params)
        if base is not None:
            self.core: Any = core_in_map(self.KIND, base, params.get("config"))
        else:
            self.core = Slam2D(Slam2DConfig.from_dict(params.get("config") or {}, source="session config"))
        self._angles = _session_angles(params)

    def _add_payload(self, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        from lidarslam.types import LaserScan

        up = decode_scan(payload)
        if up.angles is not None:
            angles = up.angles.astype(np.float64)
        elif self._angles is not None and self._angles.size == up.ranges.size:
            angles = self._angles
        else:
            raise ServiceError(f"scan seq {up.seq}: {up.ranges.size} ranges but no matching beam angles")
        tbl = self.params.get("T_base_laser")
        scan = LaserScan(
            ranges=up.ranges.astype(np.float64),
            angles=angles,
            stamp=up.stamp,
            range_min=float(self.params.get("range_min", 0.0)),
            range_max=float(self.params.get("range_max", 1000.0)),
            odom=SE2(*up.odom) if up.odom is not None else None,
            T_base_laser=SE2(*tbl) if tbl is not None else SE2.identity(),
            time_increment=float(self.params.get("time_increment", 0.0)),
        )
        pose = self.core.add_scan(scan)
        self._localization()
        return up.stamp, None if pose is None else se2_to_matrix4(pose)

    # ---------------------------------------------------------------- outputs
    def map_points(self) -> NDArray[np.float64]:
        """The map as (N, 3) points, metres, at z = 0."""
        pts = np.asarray(self.core.point_map(), dtype=np.float64).reshape(-1, 2)
        return np.column_stack((pts, np.zeros(len(pts))))

    def occupancy_grid(self) -> Any:
        """The occupancy grid; UploadError 413 when it would hold more than MAX_GRID_CELLS cells (its extent: the
        beam end points within grid.max_range_m of the trajectory, as the grid clips them)."""
        grid = self.core.config.grid
        try:
            xy = np.asarray(self.core.trajectory().positions, dtype=np.float64)[:, :2]
        except LidarSlamError:  # nothing mapped yet: the grid says so itself
            xy = np.zeros((0, 2))
        if len(xy):
            pts = np.asarray(self.core.point_map(), dtype=np.float64).reshape(-1, 2)
            reach_lo, reach_hi = xy.min(axis=0) - grid.max_range_m, xy.max(axis=0) + grid.max_range_m
            if len(pts):
                pts = pts[np.all((pts >= reach_lo) & (pts <= reach_hi), axis=1)]
            both = np.vstack([xy, pts])
            extent = both.max(axis=0) - both.min(axis=0) + 2 * grid.margin_m
            check_grid_cells((float(extent[0]), float(extent[1])), grid.resolution_m)
        return self.core.occupancy_grid()
