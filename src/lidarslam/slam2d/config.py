"""Configuration of the 2D SLAM pipeline: one frozen dataclass per stage under :class:`Slam2DConfig`.

The defaults are the ones benchmarked on every real 2D log of the project; no log has its own.
A config file (JSON or TOML) holds any subset of the fields, nested by section::

    {"frontend": {"max_range_m": 30.0}, "loop_closure": {"enabled": false}}
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lidarslam.configfile import override, read_config_file


@dataclass(frozen=True)
class FrontEndConfig:
    """Scan-to-local-map registration.

    Ranges outside [min_range_m, max_range_m] are dropped (mit-csail's no-return value is 81.9 m).
    The local map holds the points of the last ``local_map_keyframes`` keyframes. Interlaced scans (odd
    beams a sweep later than the even ones) are moved to their mid time by the tracked motion.
    """

    min_range_m: float = 0.05
    max_range_m: float = 40.0
    scan_voxel_m: float = 0.05
    map_voxel_m: float = 0.03
    local_map_keyframes: int = 20
    normal_window: int = 3
    max_correspondence_m: float = 0.5
    min_correspondence_m: float = 0.1
    icp_iterations: int = 30
    icp_tolerance: float = 3e-4
    requery_m: float = 0.0  # correspondences searched again after this motion (0: every iteration)
    requery_rad: float = 0.0
    min_inlier_fraction: float = 0.5
    min_points: int = 20
    odom_sigma_xy_m: float = 0.1
    odom_sigma_theta_rad: float = 0.05
    motion_sigma_xy_m: float = 0.2
    motion_sigma_theta_rad: float = 0.1
    use_odometry: bool = True
    odom_max_step_m: float = 0.3
    odom_max_step_rad: float = 0.2
    odom_max_speed_mps: float = 3.0
    odom_max_turn_rate_rps: float = 1.5
    fallback_window_m: float = 0.6
    fallback_window_rad: float = 0.7
    fallback_resolution_m: float = 0.1
    fallback_margin: float = 0.1
    odometry_fallback_score: float = 0.2
    max_time_gap_s: float = 5.0
    # The project's feature matcher (lines and corners, scan2d.feature_matcher) against the local map's
    # features as the first guess of the point-to-line registration. Off: on mit-csail it changed the relation
    # errors by under 1 % and doubled the front end's time (see docs/BENCHMARKS.md, 2D SLAM).
    feature_initial: bool = False
    feature_keyframes: int = 6
    # Interlaced sweeps (slam2d/deskew.py): the odd beams' delay, < 0 to measure it on the first moving scans.
    interlace_delay_s: float = -1.0
    interlace_samples: int = 40
    interlace_min_speed_mps: float = 0.3  # speed plus turn rate at 1 m for a scan to count


@dataclass(frozen=True)
class KeyframeConfig:
    """A scan becomes a keyframe once the robot travelled or turned enough since the last one."""

    distance_m: float = 0.4
    angle_rad: float = 0.2
    max_interval_s: float = 30.0


@dataclass(frozen=True)
class LoopClosureConfig:
    """Loop candidates, the wide-window branch-and-bound verification and the rejection tests."""

    enabled: bool = True
    min_keyframe_gap: int = 40
    every_n_keyframes: int = 3
    max_candidates: int = 2
    base_radius_m: float = 1.0
    radius_per_m: float = 0.05
    max_radius_m: float = 5.0
    base_window_rad: float = 0.2
    window_rad_per_m: float = 0.01
    max_window_rad: float = 0.5
    submap_half_width: int = 6
    query_keyframes: int = 6
    resolution_m: float = 0.1
    likelihood_sigma_m: float = 0.1
    query_voxel_m: float = 0.1
    angular_step_rad: float = 0.0  # 0: one grid cell at the query's 90th-percentile range
    refine_correspondence_m: float = 0.05
    min_score: float = 0.55
    min_inlier_fraction: float = 0.65
    max_rmse_m: float = 0.06
    min_constraint_eigen: float = 0.15
    huber_k: float = 1.345
    max_chi2: float = 16.0
    sigma_floor_xy_m: float = 0.02
    sigma_floor_theta_rad: float = 0.005


@dataclass(frozen=True)
class RefineConfig:
    """The final refinement over every scan (:mod:`lidarslam.slam2d.refine`), run by ``Slam2D.finish``.

    Scan-to-scan edges: each scan's ``scan_voxel`` points (the front end's) registered point-to-line to
    its predecessor's full returns, normals over ±``normal_window`` beams. Cross-pass edges: each
    keyframe registered to up to ``cross_neighbours`` keyframes of other passes within ``cross_radius_m``.
    """

    enabled: bool = True
    scan_to_scan: bool = True
    scan_voxel_m: float = 0.1  # the scan's points thinned again for its scan-to-scan edge
    normal_window: int = 2
    max_correspondence_m: float = 0.3
    min_correspondence_m: float = 0.05
    iterations: int = 5
    requery_m: float = 0.002
    requery_rad: float = 0.001
    min_score: float = 0.3
    max_shift_m: float = 0.2
    sigma_floor_xy_m: float = 0.01
    sigma_floor_theta_rad: float = 0.002
    tracked_floor_xy_m: float = 0.005
    tracked_floor_theta_rad: float = 0.001
    cross_pass: bool = True
    cross_radius_m: float = 4.0
    cross_neighbours: int = 8
    cross_stride: int = 2  # every n-th keyframe gets cross-pass edges
    cross_min_gap: int = 20
    cross_map_voxel_m: float = 0.03
    cross_min_score: float = 0.6
    cross_max_shift_m: float = 0.3
    cross_floor_xy_m: float = 0.01
    cross_floor_theta_rad: float = 0.002
    huber_k: float = 1.345


@dataclass(frozen=True)
class GridConfig:
    """The log-odds occupancy grid rendered after optimisation."""

    resolution_m: float = 0.05
    log_odds_hit: float = 0.85
    log_odds_miss: float = -0.4
    log_odds_min: float = -2.0
    log_odds_max: float = 3.5
    max_range_m: float = 30.0
    margin_m: float = 1.0
    keyframes_only: bool = True


@dataclass(frozen=True)
class Slam2DConfig:
    """The root config of :class:`lidarslam.slam2d.pipeline.Slam2D`."""

    frontend: FrontEndConfig = field(default_factory=FrontEndConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any], *, source: str = "config") -> Slam2DConfig:
        """Defaults overridden by the sections and fields in ``data``; unknown names raise ConfigError."""
        return override(Slam2DConfig(), data, source)

    @staticmethod
    def load(path: str | Path) -> Slam2DConfig:
        """Read a JSON (``.json``) or TOML (``.toml``) file."""
        return Slam2DConfig.from_dict(read_config_file(path), source=str(path))

    def save(self, path: str | Path) -> None:
        """Write the config as JSON (the ``config.json`` beside every output)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
