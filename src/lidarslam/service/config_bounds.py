"""Bounds on a session's pipeline ``config`` overrides: the service runs what anyone sends, so every field is bounded
before a pipeline is built from it (a frame's work and a map's size must stay bounded).

Every numeric field gets a generic bound from its default (integers in [0, max(10 x default, 50)], other numbers
within ±max(100 x |default|, 10)); the fields that set how much work a frame or a map costs (iterations, windows,
map sizes, voxel and cell sizes) get the tighter ranges of :data:`BOUNDS_2D` and :data:`BOUNDS_DEPTH`. A value
outside is an UploadError 422 naming the field (``config.frontend.icp_iterations``); :func:`check_grid_cells`
bounds an occupancy grid's cells before it is rendered.
"""

from __future__ import annotations

import math
from dataclasses import fields, is_dataclass
from typing import Any

from lidarslam.service.upload_checks import UploadError

MAX_GRID_CELLS = 16_000_000  # 200 m x 200 m at 5 cm: 64 MB of log-odds, 128 MB of probabilities while rendered
MAX_STR = 64
PI = math.pi
Bound = tuple[float, float, bool]  # lowest, highest, 0 also allowed

# section.field: (lowest, highest, 0 also allowed). Slam2DConfig's and MapperConfig's sections.
BOUNDS_2D: dict[str, Bound] = {
    "frontend.icp_iterations": (1, 50, False),
    "frontend.restarts": (0, 2, False),
    "frontend.local_map_keyframes": (1, 50, False),
    "frontend.normal_window": (1, 10, False),
    "frontend.scan_voxel_m": (0.02, 1.0, False),
    "frontend.map_voxel_m": (0.02, 1.0, False),
    "frontend.min_range_m": (0.0, 10.0, False),
    "frontend.max_range_m": (0.1, 200.0, False),
    "frontend.max_correspondence_m": (0.01, 5.0, False),
    "frontend.fallback_window_m": (0.0, 3.0, False),
    "frontend.fallback_window_rad": (0.0, PI, False),
    "frontend.fallback_resolution_m": (0.02, 1.0, False),
    "frontend.feature_keyframes": (1, 20, False),
    "frontend.interlace_samples": (1, 200, False),
    "frontend.min_points": (1, 10_000, False),
    "odometry.optimize_every_keyframes": (10, 100_000, True),
    "keyframes.distance_m": (0.0, 100.0, False),
    "loop_closure.every_n_keyframes": (1, 100_000, False),
    "loop_closure.min_keyframe_gap": (10, 100_000, False),
    "loop_closure.radius_per_m": (0.0, 1.0, False),
    "loop_closure.window_rad_per_m": (0.0, 0.2, False),
    "loop_closure.max_candidates": (0, 4, False),
    "loop_closure.base_radius_m": (0.0, 20.0, False),
    "loop_closure.max_radius_m": (0.0, 20.0, False),
    "loop_closure.base_window_rad": (0.0, 1.0, False),
    "loop_closure.max_window_rad": (0.0, 1.0, False),
    "loop_closure.submap_half_width": (1, 15, False),
    "loop_closure.query_keyframes": (1, 15, False),
    "loop_closure.resolution_m": (0.05, 1.0, False),
    "loop_closure.query_voxel_m": (0.05, 1.0, False),
    "loop_closure.angular_step_rad": (0.005, 0.5, True),
    "refine.iterations": (0, 20, False),
    "refine.normal_window": (1, 20, False),
    "refine.scan_voxel_m": (0.01, 1.0, False),
    "refine.cross_radius_m": (0.0, 20.0, False),
    "refine.cross_neighbours": (0, 32, False),
    "refine.cross_stride": (1, 100_000, False),
    "refine.cross_map_voxel_m": (0.01, 1.0, False),
    "grid.resolution_m": (0.01, 1.0, False),
    "grid.max_range_m": (0.1, 100.0, False),
    "grid.margin_m": (0.0, 10.0, False),
}
BOUNDS_DEPTH: dict[str, Bound] = {
    "preprocess.stride": (2, 16, True),
    "preprocess.track_stride": (1, 16, False),
    "preprocess.dense_track_stride": (1, 16, False),
    "preprocess.voxel_m": (0.03, 1.0, False),
    "preprocess.dense_voxel_m": (0.03, 1.0, False),
    "preprocess.max_depth_m": (0.1, 20.0, False),
    "preprocess.min_points": (1, 100_000, False),
    "registration.max_iterations": (1, 50, False),
    "registration.num_neighbors": (1, 20, False),
    "registration.num_threads": (1, 1, False),
    "registration.max_correspondence_m": (0.001, 2.0, False),
    "registration.vgicp_voxel_m": (0.02, 2.0, False),
    "motion.prior_iterations": (0, 20, False),
    "tracking.relocalize_keyframes": (0, 30, False),
    "tracking.prior_rescue_iterations": (0, 30, False),
    "keyframes.local_map_size": (1, 30, False),
    "keyframes.local_map_every": (1, 100, False),
    "keyframes.target_voxel_m": (0.02, 1.0, False),
    "loop.coarse_iterations": (1, 30, False),
    "loop.radius_m": (0.0, 5.0, False),
    "loop.max_angle_deg": (0.0, 180.0, False),
    "loop.min_keyframe_gap": (5, 100_000, False),
    "loop.coarse_stride": (1, 64, False),
    "loop.max_queued": (0, 16, False),
    "map.voxel_m": (0.015, 1.0, False),
    "map.tsdf_voxel_m": (0.015, 1.0, False),
    "map.tsdf_truncation_m": (0.01, 1.0, False),
    "map.sor_neighbors": (1, 32, False),
    "map.radius_min_neighbors": (0, 32, False),
    "map.radius_m": (0.0, 1.0, False),
    "seed.filter_every": (1, 100_000, False),
    "seed.map_voxel_m": (0.015, 1.0, False),
    "seed.sor_neighbors": (1, 64, False),
}


def default_config(kind: str) -> Any:
    if kind == "lidar2d":
        from lidarslam.slam2d.config import Slam2DConfig

        return Slam2DConfig()
    from lidarslam.depth3d.config import MapperConfig

    return MapperConfig()


def check_config(kind: str, config: Any) -> dict[str, Any]:
    """``config`` (the session's overrides, nested sections of fields) checked against the pipeline's config
    dataclasses and bounded; returns it unchanged. Raises UploadError 422 naming ``config.<section>.<field>``."""
    if not isinstance(config, dict):
        raise UploadError("config must be an object of sections", 422, "config")
    bounds = BOUNDS_2D if kind == "lidar2d" else BOUNDS_DEPTH
    _check_section(default_config(kind), config, "", bounds)
    return config


def _check_section(default: Any, data: dict[str, Any], prefix: str, bounds: dict[str, Bound]) -> None:
    known = {f.name for f in fields(default)}
    for key, value in data.items():
        path = f"{prefix}{key}"
        where = f"config.{path}"
        if key not in known:
            raise UploadError(f"{where} is not a config field (known: {', '.join(sorted(known))})", 422, where)
        current = getattr(default, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise UploadError(f"{where} must be an object (a config section)", 422, where)
            _check_section(current, value, f"{path}.", bounds)
        else:
            _check_value(current, value, where, bounds.get(path))


def _check_value(current: Any, value: Any, where: str, bound: Bound | None) -> None:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise UploadError(f"{where} must be true or false", 422, where)
        return
    if isinstance(current, str):
        if not isinstance(value, str) or len(value) > MAX_STR:
            raise UploadError(f"{where} must be a string of at most {MAX_STR} characters", 422, where)
        return
    if not isinstance(current, int | float):
        raise UploadError(f"{where} cannot be overridden", 422, where)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UploadError(f"{where} must be a number, got {type(value).__name__}", 422, where)
    if isinstance(current, int) and not isinstance(value, int):
        raise UploadError(f"{where} must be an integer, got {value!r}", 422, where)
    if isinstance(value, float) and not math.isfinite(value):
        raise UploadError(f"{where} must be finite, got {value}", 422, where)
    if bound is not None:
        lo, hi, zero_ok = bound
    elif isinstance(current, int):
        lo, hi, zero_ok = 0, max(10 * current, 50), False
    else:
        hi = max(100 * abs(current), 10.0)
        lo, zero_ok = -hi, False
    # Compared as they are: an int of 400 digits is out of range here, never float()-ed (OverflowError).
    if not (lo <= value <= hi or (zero_ok and value == 0)):
        shown = value if abs(value) < 1e15 else f"a number of {len(str(int(value)))} digits"
        also = " (or 0)" if zero_ok else ""
        raise UploadError(f"{where} = {shown} is outside [{lo:g}, {hi:g}]{also}", 422, where)


def check_grid_cells(extent_m: tuple[float, float], resolution_m: float, where: str = "config.grid.resolution_m"
                     ) -> None:
    """An occupancy grid of ``extent_m`` (width, height) metres at ``resolution_m``: at most MAX_GRID_CELLS cells."""
    w = int(extent_m[0] / resolution_m) + 2
    h = int(extent_m[1] / resolution_m) + 2
    if w * h > MAX_GRID_CELLS:
        raise UploadError(
            f"the occupancy grid would be {w} x {h} = {w * h} cells at {resolution_m:g} m, beyond the limit of"
            f" {MAX_GRID_CELLS}; create the session with a coarser grid.resolution_m",
            413,
            where,
        )
