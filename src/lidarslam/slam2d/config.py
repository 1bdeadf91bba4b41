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
    saved_map_radius_m: float = 5.0  # continuing a saved map: its keyframes this near the robot join the local map
    normal_window: int = 3
    max_correspondence_m: float = 0.5
    min_correspondence_m: float = 0.1
    icp_iterations: int = 30
    icp_tolerance: float = 3e-4
    # Steps this long or turns this wide start the registration from a correlative search (slam2d/frontend.py).
    correlative_guess: bool = True
    correlative_min_step_m: float = 0.3
    correlative_min_step_rad: float = 0.15
    restarts: int = 0  # registrations restarted from their optimum with the full gate
    requery_m: float = 0.0  # correspondences searched again after this motion (0: every iteration)
    requery_rad: float = 0.0
    min_inlier_fraction: float = 0.5
    min_points: int = 20
    # Floors of the odometry prior's sigmas (the motion model of the ``odometry`` section gives the rest).
    odom_sigma_xy_m: float = 0.0
    odom_sigma_theta_rad: float = 0.0
    # Until the log's odometry is calibrated (motion_model.OdometryCalibration.fitted) the prior's heading sigma
    # is the nominal model's times this: the nominal model is good odometry's, and an unknown log's may drift
    # degrees per metre (issue 12 (b): the heading error of the first tens of scans stayed in the map).
    uncalibrated_theta_scale: float = 2.0
    # A poor fit (score below min_inlier_fraction) more than this many sigmas (Mahalanobis) from the calibrated
    # odometry's prediction is not believed: the odometry step is kept (0: no gate). A correlative restart or
    # fallback that far from it is not taken over a fit within it. After a confident fit kept beyond the gate
    # the next scan is not gated (its prediction starts from that pose; the fit may be the one coming back).
    prior_gate: float = 8.0
    point_sigma_m: float = 0.07  # each point-to-line residual's standard deviation against the prior
    prior_huber_k: float = 2.0  # the odometry prior under a Huber kernel (Mahalanobis units; 0: plain)
    motion_sigma_xy_m: float = 0.6  # the constant-velocity prior without odometry
    motion_sigma_theta_rad: float = 0.3
    # ... except along a direction the scan leaves free (a corridor): there a fit is registered again from the
    # prediction with the prior this tight along it, so it keeps the motion instead of sliding (0: no hold).
    motion_hold_sigma_m: float = 0.1
    use_odometry: bool = True
    # A reading repeated while the tracked motion says the robot moves is a stall (the odometry's messages stopped
    # coming; slam2d/frontend.py) when the constant-velocity fit's inlier share beats the odometry's by this.
    stall_margin: float = 0.1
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
    # Returns that move with the robot (its body, a mast: slam2d/self_hits.py), learnt on the first moving scans.
    # Off: on ydlidar-x4 193828 (its body in 15 % of its returns) the map got crisper but without odometry the
    # trajectory of a robot that moved 0.8 m spread over 5.7 m instead of under 3 (docs/BENCHMARKS.md, 2D SLAM).
    self_hits: bool = False
    # A spinning scanner's sweep (slam2d/deskew.py): every return moved to the pose at the end of the sweep,
    # where the scan gives its beams' timing (LaserScan.time_increment). Such a scan skips the interlace below.
    deskew_sweep: bool = True
    # Interlaced sweeps (slam2d/deskew.py): the odd beams' delay, < 0 to measure it on the first moving scans.
    interlace_delay_s: float = -1.0
    interlace_samples: int = 40
    interlace_min_speed_mps: float = 0.3  # speed plus turn rate at 1 m for a scan to count


@dataclass(frozen=True)
class OdometryConfig:
    """The odometry motion model (:mod:`lidarslam.slam2d.motion_model`) and the graph's odometry edges.

    Between consecutive keyframes the logged odometry becomes a pose-graph edge beside the scan match,
    weighed by the motion model (sigma grows with distance and turn) under a Huber kernel, so where the scans
    leave a direction free (a corridor) the odometry holds it, and a slipping wheel cannot bend the map.
    """

    graph_edges: bool = True
    # The nominal model of good odometry; the front end scales it by what the log's odometry shows
    # against confident scan matches (motion_model.OdometryCalibration).
    base_xy_m: float = 0.01
    xy_per_m: float = 0.02
    base_theta_rad: float = 0.004
    theta_per_m: float = 0.015
    theta_per_rad: float = 0.02
    huber_k: float = 1.345
    # The odometry edges' sigmas are the model's scaled by how far the keyframe steps' odometry strays from
    # their confident matches (motion_model.SigmaScale), down to this: odometry better than the scans
    # (a calibrated robot, or a log's SLAM-corrected poses) holds the graph where the matches drift.
    edge_min_scale: float = 0.1
    # At the end of a run with at least loop_min_closures closures (fewer: too noisy a median), the odometry's
    # edges are weighed by what it got wrong over those loops (motion_model.loop_scales) and the matches' edges
    # become the scans' own steps (the prior's pull taken out): the odometry counts once, as the loops weigh it.
    loop_weighting: bool = True
    loop_min_closures: int = 10
    recorrect_at_end: bool = True  # the odometry edges corrected again with the run's final calibration
    optimize_every_keyframes: int = 0  # optimise the graph every n keyframes (0: at closures and the end only)


@dataclass(frozen=True)
class KeyframeConfig:
    """A scan becomes a keyframe once the robot travelled or turned enough since the last one."""

    distance_m: float = 0.4
    angle_rad: float = 0.2
    max_interval_s: float = 30.0
    # Floors on the scan match's covariance of the edge between consecutive keyframes (matchers are
    # overconfident); beside an odometry edge higher ones, so the two are weighed against each other.
    match_floor_xy_m: float = 0.005
    match_floor_theta_rad: float = 0.001
    match_floor_with_odometry_xy_m: float = 0.01
    match_floor_with_odometry_theta_rad: float = 0.003


@dataclass(frozen=True)
class LoopClosureConfig:
    """Loop candidates, the wide-window branch-and-bound verification and the rejection tests."""

    enabled: bool = True
    min_keyframe_gap: int = 40
    every_n_keyframes: int = 3
    max_candidates: int = 2
    base_radius_m: float = 1.0
    radius_per_m: float = 0.1
    max_radius_m: float = 10.0
    base_window_rad: float = 0.2
    window_rad_per_m: float = 0.02
    max_window_rad: float = 0.8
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
    # A closure in a corridor (a direction below min_constraint_eigen) is kept across the corridor and in
    # heading, with this sigma along it (0: rejected): along it the match says nothing (fhw (b) seed 5, aces (b)
    # seed 2: corridor closures 10.7 and 7.5 m wrong along their corridors pulled the map at 5 m).
    corridor_sigma_m: float = 100.0
    huber_k: float = 1.345
    max_chi2: float = 16.0
    # An accepted closure whose error in the re-optimised graph later passes this (chi2, 3 dof) is dropped:
    # the closures found since contradict it. Looser than max_chi2, which a true closure may just pass.
    contradicted_chi2: float = 64.0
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
    odometry_edges: bool = True  # the keyframe graph's odometry edges in the solve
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
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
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
