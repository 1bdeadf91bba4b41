"""2D SLAM in one object: ``Slam2D(config).add_scan(scan) -> SE2``, then ``.finish()``.

Each scan is registered against the local map of recent keyframes; a scan that moved far enough
becomes a keyframe, a node of the pose graph; every few keyframes older keyframes near the estimate
are tried as loop closures, and an accepted closure triggers a batch optimisation whose every edge
must stay consistent. Non-keyframe scans keep their pose relative to their keyframe, so the
trajectory has one pose per scan that follows the optimised graph.

The whole object pickles (plain numpy/python state; GTSAM objects, k-d trees and likelihood grids
are rebuilt on demand) and an unpickled copy continues to the identical result.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.scan2d.features import FeatureSet
from lidarslam.slam2d.config import Slam2DConfig
from lidarslam.slam2d.deskew import (
    InterlaceCalibration,
    at_sweep_end,
    beam_points,
    beam_times,
    deskew,
    interlace_times,
)
from lidarslam.slam2d.frontend import FrontEnd, extract_scan_features
from lidarslam.slam2d.graph import Edge, PoseGraph, information_from_covariance
from lidarslam.slam2d.grid import OccupancyGrid, build_occupancy_grid
from lidarslam.slam2d.localmap import PointMap, estimate_normals, voxel_downsample
from lidarslam.slam2d.loop_closure import LoopCandidateResult, LoopCloser
from lidarslam.slam2d.mapfile import MapKeyframe, SavedMap2D
from lidarslam.slam2d.motion_model import ClosedLoop, MotionModel, SigmaScale, loop_scales
from lidarslam.slam2d.refine import ScanChain, cross_pass_edges, refine_scans
from lidarslam.slam2d.self_hits import SelfHits
from lidarslam.types import LaserScan

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass
class Keyframe:
    """A keyframe: its scan, stamp, map points and normals (own frame), the full scan for the grid."""

    scan_index: int
    stamp: float
    points: FloatArray
    normals: FloatArray
    full_points: FloatArray
    laser_origin: FloatArray
    features: FeatureSet | None = None  # lines and corners (own frame), kept when frontend.feature_initial
    odom: SE2 | None = None  # the odometry pose of the keyframe's scan, systematic errors corrected as learnt
    logged_odom: SE2 | None = None  # the same as logged
    odometry_jumps: int = 0  # the front end's count of implausible odometry steps when the keyframe was made


@dataclass
class Slam2DMetrics:
    """Counters and timings of a run."""

    scans_in: int = 0
    scans_used: int = 0
    keyframes: int = 0
    closures_accepted: int = 0
    closures_rejected: int = 0
    closures_rejected_by_graph: int = 0
    closure_reasons: dict[str, int] = field(default_factory=dict)
    fallbacks: int = 0
    odometry_jumps: int = 0
    poor_matches: int = 0
    odometry_edges: int = 0
    optimized_at: int = -1  # the keyframe count at the last optimisation
    time_total_s: float = 0.0
    time_loop_closure_s: float = 0.0
    time_optimize_s: float = 0.0
    time_refine_s: float = 0.0
    refine: dict[str, float] = field(default_factory=dict)
    closure_checks: list[dict[str, Any]] = field(default_factory=list)
    odometry_loop_scales: list[float] | None = None  # the odometry edges' final factors from the closed loops
    first_stamp: float | None = None
    last_stamp: float | None = None
    warnings: list[str] = field(default_factory=list)


class Slam2D:
    """The 2D SLAM pipeline (see the module docstring)."""

    def __init__(self, config: Slam2DConfig | None = None) -> None:
        self.config = config or Slam2DConfig()
        o = self.config.odometry
        self.motion_model = MotionModel(o.base_xy_m, o.xy_per_m, o.base_theta_rad, o.theta_per_m, o.theta_per_rad)
        self.frontend = FrontEnd(self.config.frontend, motion_model=self.motion_model)
        self.edge_scale = SigmaScale(min_scale=o.edge_min_scale)  # the keyframe steps' odometry against matches
        self._confident_track = False  # the last scan's match was confident and had plausible odometry
        self._fit_ok = False  # the last scan's registration against the local map held (enough inliers, not degenerate)
        self._scan_only: SE2 | None = None  # the last scan's pose by its scan alone (the odometry prior's pull out)
        self._scan_only_steps: dict[int, SE2] = {}  # keyframe k: its step from k - 1 by its scan alone
        self._scan_only_tracked: dict[int, SE2] = {}  # tracked edge n: the scan in its keyframe by the scan alone
        self.graph = PoseGraph()
        self.closer = LoopCloser(self.config.loop_closure)
        self.interlace = InterlaceCalibration(self.config.frontend)
        self.self_hits = SelfHits()
        self.keyframes: list[Keyframe] = []
        self.scan_stamps: list[float] = []
        self.scan_keyframe: list[int] = []
        self.scan_T_kf: list[SE2] = []
        self.loop_results: list[LoopCandidateResult] = []
        self.chain = ScanChain(self.config.refine)
        self.keyframe_scan: list[int] = []  # the used-scan index of every keyframe
        self.tracked_edges: list[Edge] = []  # keyframe scan -> scan, as tracked (used-scan indices)
        self.metrics = Slam2DMetrics()
        self.graph_version = 0
        self._skipped_stamps: list[int] = []  # scans whose stamp did not increase
        self._skipped_before_start: list[int] = []  # scans too sparse to start the map
        self.map_keyframes = 0  # keyframes 0..map_keyframes-1 come from a saved map this run continues

    @staticmethod
    def continuing(saved: SavedMap2D, start: SE2, config: Slam2DConfig | None = None) -> Slam2D:
        """A run that continues the saved map: its keyframes and pose graph come first, in its frame.

        The first scan added starts at ``start`` (its pose in the map, e.g. from
        :class:`lidarslam.slam2d.localize.Localizer`; :class:`lidarslam.slam2d.continuation.Continuation` finds
        it) and is registered against the saved keyframes around it; the first keyframe of the run is tied to
        the nearest saved one by that fit. From there the run goes on as any: the local map also holds the
        saved keyframes around the robot, loop closures search old and new keyframes alike, and the graph,
        the refinement, the grid and the map file are of the one map. The trajectory holds this run's scans.
        The saved edges are taken at the saved poses (see below).
        """
        slam = Slam2D(config or saved.slam2d_config())
        for kf in saved.keyframes:
            slam.keyframes.append(Keyframe(kf.scan_index, kf.stamp, kf.points, kf.normals, kf.full_points,
                                           kf.laser_origin))  # fmt: skip
            slam.graph.add_node(kf.pose)
        poses = saved.keyframe_poses()
        for e in saved.edges:
            # Each saved edge as its final refinement left it (the scan-to-scan and cross-pass edges that made those
            # poses are not saved): the saved map is at rest in the graph, as stiff as its edges made it.
            slam.graph.add_edge(Edge(e.i, e.j, poses[e.i].between(poses[e.j]), e.information, e.kind, e.robust_k))
        slam.map_keyframes = len(saved.keyframes)
        # A saved keyframe's scan is not among this run's: in the refinement it is a node of its own, which
        # scan indices below zero name (saved keyframe k is scan k - map_keyframes).
        slam.keyframe_scan = list(range(-slam.map_keyframes, 0))
        slam.metrics.keyframes = slam.map_keyframes
        slam.frontend.start_pose = start
        slam._rebuild_local_map(start)
        return slam

    # ---------------------------------------------------------------- the story
    def add_scan(self, scan: LaserScan) -> SE2:
        """Track one scan and return its world pose ``T_world_base`` (later closures may still move it)."""
        index = self.metrics.scans_in
        self.metrics.scans_in += 1
        if self.config.frontend.deskew_sweep:
            scan = at_sweep_end(scan)  # a spinning scanner's pose is for the end of its sweep
        self._check_stamp(scan.stamp, index)
        start = time.perf_counter()
        cfg = self.config.frontend
        # Preprocess: valid ranges in the base frame, moved to one instant by the predicted motion (a spinning
        # scanner's sweep, or interlaced sweeps), thinned for registration.
        raw, odd = beam_points(scan, cfg.min_range_m, cfg.max_range_m)
        times = self._sweep_times(scan, odd)
        measured = raw
        if cfg.self_hits and (own := self.self_hits.own(raw)) is not None:
            raw, odd = raw[~own], odd[~own]
            times = times[~own] if times is not None else None
        points = deskew(raw, times, self.frontend.predicted_twist(scan.stamp, scan.odom))
        keep = voxel_downsample(points, cfg.scan_voxel_m)
        thin = points[keep]
        last_pose, last_stamp = self.frontend.last_pose, self.frontend.last_stamp
        if thin.shape[0] < cfg.min_points and len(self.keyframes) == self.map_keyframes:
            # Nothing to anchor the map yet: the scan gets no pose (counted in a warning by finish()).
            self._skipped_before_start.append(index)
            return SE2.identity()
        track_pose = self._track(index, scan, thin)  # against the local map, or by the prediction alone
        if last_pose is not None and last_stamp is not None and scan.stamp > last_stamp:
            # The tracked motion (not the prediction) places the returns for the map and the refinement: a
            # de-skew of its own, not the first one again (on mit-csail the two differ in every scan, by up to 14 cm).
            twist = last_pose.between(track_pose).as_vector() / (scan.stamp - last_stamp)
            if scan.time_increment == 0.0:
                self.interlace.observe(raw, odd, twist)
            elif times is not None and self._fit_ok:
                # A spinning scanner's sweep moved by the predicted motion was registered; moved by the tracked
                # one it is registered once more (the same fit from its pose), as KISS-ICP-like pipelines iterate.
                track_pose = self.frontend.refit_last(deskew(raw, times, twist)[keep], last_pose, last_stamp)
                twist = last_pose.between(track_pose).as_vector() / (scan.stamp - last_stamp)
            if times is not None:
                points = deskew(raw, times, twist)
                thin = points[keep]
        if cfg.self_hits:
            self.self_hits.observe(measured, track_pose)
        T_world_scan = self._place(index, scan, track_pose, points, thin)  # a keyframe, or a pose in the last one
        self.metrics.time_total_s += time.perf_counter() - start
        return T_world_scan

    def _sweep_times(self, scan: LaserScan, odd: BoolArray) -> FloatArray | None:
        """Each return's time (s) after the instant its scan's pose is for: the scan's own beam timing before the
        end of its sweep (see :func:`at_sweep_end`), else the interlaced sweeps' measured delay about the mid
        time; None: the scan is taken as one instant."""
        cfg = self.config.frontend
        if scan.time_increment != 0.0:
            return beam_times(scan, cfg.min_range_m, cfg.max_range_m) if cfg.deskew_sweep else None
        delay = self.interlace.delay_s or 0.0
        return interlace_times(odd, delay) if delay else None

    def _track(self, index: int, scan: LaserScan, thin: FloatArray) -> SE2:
        """The scan's tracked world pose: registered against the local map (odometry as initial guess and prior),
        or, with too few returns, the front end's prediction."""
        cfg = self.config.frontend
        if thin.shape[0] < cfg.min_points:
            self._warn_once("few_points", f"scan {index}: only {thin.shape[0]} usable returns; pose from prediction")
            self._confident_track = False
            self._fit_ok = False
            self._scan_only = None
            return self.frontend.predict_only(scan.stamp, scan.odom)
        tracked = self.frontend.track(thin, scan.stamp, scan.odom)
        track_pose = tracked.T_world_scan
        details = tracked.match.details if tracked.match is not None and tracked.method == "map" else {}
        # The scan's own pose, where it holds every direction (in a corridor its covariance claims more along it
        # than the scan shows: mit-csail's scans 1577-1581 moved 4-5 cm at a claimed 1-2 cm, bending a closure).
        scan_only = details.get("T_scan_only") if tracked.match is not None and not tracked.match.degenerate else None
        self._scan_only = scan_only if isinstance(scan_only, SE2) and tracked.odometry == "used" else None
        self._fit_ok = (tracked.method == "map" and tracked.score >= cfg.min_inlier_fraction
                        and not (tracked.match is not None and tracked.match.degenerate))
        self._confident_track = self._fit_ok and tracked.odometry == "used"
        if not math.isfinite(track_pose.x):
            raise SlamError(f"scan {index}: registration diverged")
        return track_pose

    def _place(self, index: int, scan: LaserScan, track_pose: SE2, points: FloatArray, thin: FloatArray) -> SE2:
        """Keep the scan: a keyframe when the robot moved or turned enough since the last one, else its pose
        relative to the last keyframe; the final refinement's edges. Its world pose, following the graph."""
        # A keyframe when the robot moved or turned enough since the last one.
        is_keyframe = self._is_keyframe(track_pose, scan.stamp) and points.shape[0] >= self.config.frontend.min_points
        if is_keyframe:
            self.keyframe_scan.append(len(self.scan_stamps))
            self._add_keyframe(index, scan, points, track_pose)
        # Every scan keeps its pose relative to its keyframe.
        kf = len(self.keyframes) - 1
        self.scan_stamps.append(scan.stamp)
        self.scan_keyframe.append(kf)
        # A keyframe scan is its node (the graph may have moved it already, closing a loop).
        self.scan_T_kf.append(SE2.identity() if is_keyframe else self.graph.poses[kf].between(track_pose))
        self.metrics.scans_used += 1
        T_world_scan = self.graph.poses[kf] @ self.scan_T_kf[-1]
        if self.config.refine.enabled:
            # The final refinement's edges: the tracked pose in its keyframe, and scan-to-scan.
            used = len(self.scan_stamps) - 1
            if not is_keyframe:
                rcfg = self.config.refine
                info = information_from_covariance(
                    _in_frame(self.frontend.last_match_covariance, self.graph.poses[kf]),
                    rcfg.tracked_floor_xy_m,
                    rcfg.tracked_floor_theta_rad,
                )
                self.tracked_edges.append(Edge(self.keyframe_scan[kf], used, self.scan_T_kf[-1], info, "tracked"))
                if self._scan_only is not None:
                    self._scan_only_tracked[len(self.tracked_edges) - 1] = self.graph.poses[kf].between(self._scan_only)
            if self.config.refine.scan_to_scan:
                self.chain.add(used, T_world_scan, points, thin)
        return T_world_scan

    def finish(self) -> None:
        """Close the run (the graph is already optimised after every accepted closure)."""
        self.metrics.fallbacks = self.frontend.fallbacks
        self.metrics.odometry_jumps = self.frontend.odometry_jumps
        self.metrics.poor_matches = self.frontend.poor_matches
        if self._skipped_stamps and not any(w.startswith("[stamps]") for w in self.metrics.warnings):
            self.metrics.warnings.append(
                f"[stamps] {len(self._skipped_stamps)} scans have a stamp not after their predecessor's "
                f"(first: {self._skipped_stamps[:10]}); they were used, the trajectory is stamped by scan index"
            )
        if self._skipped_before_start and not any(w.startswith("[start]") for w in self.metrics.warnings):
            self.metrics.warnings.append(
                f"[start] {len(self._skipped_before_start)} scans before the first usable one were skipped and have "
                f"no pose (first: {self._skipped_before_start[:10]}); fewer than "
                f"{self.config.frontend.min_points} usable returns each"
            )
        if not self.keyframes:
            raise SlamError(
                f"no usable scans: none of the {self.metrics.scans_in} scans had "
                f"{self.config.frontend.min_points} valid returns within "
                f"[{self.config.frontend.min_range_m}, {self.config.frontend.max_range_m}] m to start the map"
            )
        ocfg = self.config.odometry
        changed = self._has_odometry_edges and ocfg.recorrect_at_end and self._recorrect_odometry_edges()
        if self._has_odometry_edges and ocfg.loop_weighting:
            changed = self._reweigh_odometry_by_loops() or changed
        if changed:
            self._optimize_with([])
        elif self._has_odometry_edges and self.metrics.optimized_at != len(self.keyframes) - 1:
            self._optimize_with([])  # the odometry edges since the last optimisation
        if self.config.refine.enabled and len(self.scan_stamps) > 1:
            self._refine()

    def _refine(self) -> None:
        """The final refinement over every scan (:mod:`lidarslam.slam2d.refine`); keyframes follow their scans."""
        start = time.perf_counter()
        rcfg = self.config.refine
        cross = []
        if rcfg.cross_pass:
            clouds = [(kf.points, kf.normals) for kf in self.keyframes]
            cross = cross_pass_edges(self.graph.poses, clouds, rcfg)
        keyframe_edges = [e for e in self.graph.edges if rcfg.odometry_edges or e.kind != "odometry"]
        # A continued map's saved keyframes are nodes of their own ahead of this run's scans (see continuing()).
        n = self.map_keyframes
        tracked = self.tracked_edges
        if self.metrics.odometry_loop_scales is not None:  # the odometry weighed by its edges: the scans' own
            tracked = [Edge(e.i, e.j, self._scan_only_tracked.get(m, e.T_i_j), e.information, e.kind, e.robust_k)
                       for m, e in enumerate(tracked)]  # fmt: skip
        scan_edges = [Edge(e.i + n, e.j + n, e.T_i_j, e.information, e.kind, e.robust_k)
                      for e in [*self.chain.edges.values(), *tracked]]  # fmt: skip
        keyframe_scans = [s + n for s in self.keyframe_scan]
        result = refine_scans(
            [*self.graph.poses[:n], *self.poses()], keyframe_scans, keyframe_edges, scan_edges, cross,
            unlinked=range(1, n + 1),
        )
        self.graph.poses = [result.poses[i] for i in keyframe_scans]
        self.scan_T_kf = [
            self.graph.poses[k].between(T) for k, T in zip(self.scan_keyframe, result.poses[n:], strict=True)
        ]
        self.frontend.reanchor(result.poses[-1])
        self.metrics.refine = {
            "scan_edges": result.scan_edges,
            "scan_edges_rejected": self.chain.rejected,
            "cross_edges": result.cross_edges,
            "keyframe_edges": result.keyframe_edges,
            "max_chi2": result.max_chi2,
        }
        # Every accepted closure checked once more against the refined graph (scan chain, cross-pass edges).
        loops = [e for e in self.graph.edges if e.kind == "loop"]
        self.metrics.closure_checks = [
            {
                "keyframes": [e.i, e.j],
                "scans": [self.keyframe_scan[e.i], self.keyframe_scan[e.j]],
                "chi2_final": chi2,
                "consistent": chi2 <= self.config.loop_closure.max_chi2,
            }
            for e, chi2 in zip(loops, result.loop_chi2, strict=True)
        ]
        elapsed = time.perf_counter() - start
        self.metrics.time_refine_s += elapsed
        self.metrics.time_total_s += elapsed

    # ---------------------------------------------------------------- steps
    def _check_stamp(self, stamp: float, index: int) -> None:
        """Record stamps that do not increase (the scan is still used) and gaps in time."""
        last = self.metrics.last_stamp
        if last is not None and stamp <= last:
            self._skipped_stamps.append(index)
        elif last is not None and stamp - last > self.config.frontend.max_time_gap_s:
            self.metrics.warnings.append(f"scan {index}: {stamp - last:.1f} s gap in time before it")
        if self.metrics.first_stamp is None:
            self.metrics.first_stamp = stamp
        self.metrics.last_stamp = max(stamp, last) if last is not None else stamp

    def _warn_once(self, key: str, message: str) -> None:
        tag = f"[{key}]"
        if not any(w.startswith(tag) for w in self.metrics.warnings):
            self.metrics.warnings.append(f"{tag} {message}")

    def _is_keyframe(self, pose: SE2, stamp: float) -> bool:
        if len(self.keyframes) == self.map_keyframes:
            return True  # the run's first keyframe
        cfg = self.config.keyframes
        step = self.graph.poses[-1].between(pose)
        return (
            step.translation_norm >= cfg.distance_m
            or abs(step.theta) >= cfg.angle_rad
            or stamp - self.keyframes[-1].stamp >= cfg.max_interval_s
        )

    def _add_keyframe(self, index: int, scan: LaserScan, points: FloatArray, pose: SE2) -> None:
        fcfg = self.config.frontend
        # Thin first (beam order is kept) so the normals' neighbourhoods span similar lengths at any density.
        thin = points[voxel_downsample(points, fcfg.map_voxel_m)]
        normals, ok = estimate_normals(thin, fcfg.normal_window)
        # A keyframe made while the odometry's reading stood still (a stall) has no reading of its own pose.
        odom = self.frontend.corrected_odom if fcfg.use_odometry and not self.frontend.odometry_stalled else None
        kf = Keyframe(index, scan.stamp, thin[ok], normals[ok], points, scan.T_base_laser.translation,
                      odom=odom, logged_odom=scan.odom if odom is not None else None,
                      odometry_jumps=self.frontend.odometry_jumps)
        if fcfg.feature_initial:
            kf.features = extract_scan_features(points)
        first_of_run = len(self.keyframes) == self.map_keyframes
        if self.keyframes and not first_of_run:
            prev = self.graph.poses[-1]
            cov = _in_frame(self.frontend.last_match_covariance, prev)
        self.keyframes.append(kf)
        k = self.graph.add_node(pose)
        if k > 0 and first_of_run:
            self._tie_to_saved_map(k)
        elif k > 0:
            kcfg = self.config.keyframes
            odometry = self._odometry_edge(k)
            floors = (kcfg.match_floor_xy_m, kcfg.match_floor_theta_rad)
            if odometry is not None:
                floors = (kcfg.match_floor_with_odometry_xy_m, kcfg.match_floor_with_odometry_theta_rad)
            info = information_from_covariance(cov, *floors)
            self.graph.add_edge(Edge(k - 1, k, self.graph.poses[k - 1].between(pose), info))
            if odometry is not None and self._scan_only is not None:
                # The same step by the scan alone, for when the odometry edges get their weight from the loops.
                self._scan_only_steps[k] = self.graph.poses[k - 1].between(self._scan_only)
            if odometry is not None:
                self.graph.add_edge(odometry)
                self.metrics.odometry_edges += 1
        self.metrics.keyframes = len(self.keyframes)
        lcfg = self.config.loop_closure
        closing = lcfg.enabled and k % lcfg.every_n_keyframes == 0
        if closing:
            self._close_loops(k)
        every = self.config.odometry.optimize_every_keyframes
        if every > 0 and k % every == 0 and self._has_odometry_edges and self.metrics.optimized_at != k:
            self._optimize_with([])
        self._rebuild_local_map()

    def _tie_to_saved_map(self, k: int) -> None:
        """The run's first keyframe to the nearest saved keyframe, by its fit to the saved map around it."""
        saved = np.array([(p.x, p.y) for p in self.graph.poses[: self.map_keyframes]])
        pose = self.graph.poses[k]
        near = int(np.argmin(np.hypot(saved[:, 0] - pose.x, saved[:, 1] - pose.y)))
        lcfg = self.config.loop_closure
        cov = _in_frame(self.frontend.last_match_covariance, self.graph.poses[near])
        info = information_from_covariance(cov, lcfg.sigma_floor_xy_m, lcfg.sigma_floor_theta_rad)
        self.graph.add_edge(Edge(near, k, self.graph.poses[near].between(pose), info, "session", lcfg.huber_k))

    @property
    def _has_odometry_edges(self) -> bool:
        return self.metrics.odometry_edges > 0

    def _odometry_edge(self, k: int) -> Edge | None:
        """The logged odometry between keyframes k-1 and k as an edge, weighed by the calibrated motion model."""
        ocfg = self.config.odometry
        prev, cur = self.keyframes[k - 1], self.keyframes[k]
        if not ocfg.graph_edges or prev.odom is None or cur.odom is None:
            return None
        if cur.odometry_jumps != prev.odometry_jumps:
            return None  # an implausible odometry step lies between them
        step = prev.odom.between(cur.odom)
        sxy, sth = self.motion_model.sigmas(step)
        kxy, kth = self.edge_scale.scales()
        if self._confident_track:
            self.edge_scale.observe(self.motion_model, step, self.graph.poses[k - 1].between(self.graph.poses[k]))
        return Edge(k - 1, k, step, _scaled_information(sxy, sth, kxy, kth), "odometry", ocfg.huber_k)

    def _recorrect_odometry_edges(self) -> bool:
        """Every odometry edge's step corrected again with the systematic errors fitted to the whole run.

        The early edges were corrected with what had been learnt by then (nothing, at first); a wheel's radius
        and a wheelbase do not change during a run, and the whole run's fit is not swayed by its last metres.
        False when the fit found no systematic error (nothing changed).
        """
        cal = self.frontend.calibration
        fit = cal.run_fit()
        if fit == (1.0, 0.0, 0.0):
            return False
        out = []
        for e in self.graph.edges:
            a, b = self.keyframes[e.i].logged_odom, self.keyframes[e.j].logged_odom
            if e.kind == "odometry" and a is not None and b is not None:
                e = Edge(e.i, e.j, cal.correct_with_run_fit(a.between(b), fit), e.information, e.kind, e.robust_k)
            out.append(e)
        self.graph.edges = out
        return True

    def _reweigh_odometry_by_loops(self) -> bool:
        """The odometry edges weighed by what the odometry got wrong over the run's closed loops
        (motion_model.loop_scales); False (nothing changed) with too few loops. Gaps in the odometry are bridged by
        the matches' steps. This run's edges only: a continued map's saved edges stay as saved."""
        first = self.map_keyframes
        odometry = {e.j: e for e in self.graph.edges if e.kind == "odometry" and e.j == e.i + 1 and e.i >= first}
        matched = {e.j: e for e in self.graph.edges if e.kind == "sequential" and e.j == e.i + 1 and e.i >= first}
        steps: dict[int, tuple[SE2, FloatArray | None]] = {
            k: (e.T_i_j, _covariance(e)) for k, e in matched.items()  # a gap in the odometry
        }
        steps.update({k: (e.T_i_j, None) for k, e in odometry.items()})
        loops = [
            ClosedLoop([steps[k] for k in range(e.i + 1, e.j + 1)], e.T_i_j, _covariance(e))
            for e in self.graph.edges
            if e.kind == "loop" and first <= e.i < e.j and all(k in steps for k in range(e.i + 1, e.j + 1))
        ]
        scales = loop_scales(loops, self.motion_model, self.config.odometry.loop_min_closures)
        if scales is None:
            return False
        # Where the loops do not tell: the heading's, the steps' own comparison with the matches (an upper bound: it
        # holds the matches' noise too); the translation's, that bound, and no worse than the heading's (over a
        # loop a heading error hides a wheel's slip).
        step_xy, step_th = self.edge_scale.scales()
        kth = scales[1] if scales[1] is not None else step_th
        kxy = scales[0] if scales[0] is not None else min(kth, step_xy)
        self.metrics.odometry_loop_scales = [kxy, kth]
        out = []
        for e in self.graph.edges:
            if e.kind == "odometry" and e.i >= first:
                info = _scaled_information(*self.motion_model.sigmas(e.T_i_j), kxy, kth)
                e = Edge(e.i, e.j, e.T_i_j, info, e.kind, e.robust_k)
            elif e.kind == "sequential" and e.j == e.i + 1 and e.j in self._scan_only_steps:
                # the odometry now weighed once, by its edge: the match's step without its prior's pull
                e = Edge(e.i, e.j, self._scan_only_steps[e.j], e.information, e.kind, e.robust_k)
            out.append(e)
        self.graph.edges = out
        return True

    def _close_loops(self, current: int) -> None:
        start = time.perf_counter()
        clouds = [(kf.points, kf.normals) for kf in self.keyframes]
        accepted: list[Edge] = []
        lcfg = self.config.loop_closure
        for cand, travel_m in self.closer.candidates(self.graph.poses, current, self.graph.edges):
            res = self.closer.verify(self.graph.poses, clouds, cand, current, self.graph_version, travel_m)
            self.loop_results.append(res)
            self.metrics.closure_reasons[res.reason] = self.metrics.closure_reasons.get(res.reason, 0) + 1
            if not res.accepted or res.T_cand_cur is None or res.covariance is None:
                self.metrics.closures_rejected += 1
                continue
            info = information_from_covariance(res.covariance, lcfg.sigma_floor_xy_m, lcfg.sigma_floor_theta_rad)
            accepted.append(Edge(cand, current, res.T_cand_cur, info, "loop", lcfg.huber_k))
        self.metrics.time_loop_closure_s += time.perf_counter() - start
        if accepted:
            self._optimize_with(accepted)

    def _optimize_with(self, new_edges: list[Edge]) -> None:
        """Add closures, optimise, and drop any closure the optimised graph disagrees with."""
        start = time.perf_counter()
        if new_edges and self._has_odometry_edges and self.metrics.optimized_at != len(self.keyframes) - 1:
            # Odometry edges hold the chain against the matches: the tension a closure adds is measured
            # from the graph optimised without it.
            self.graph.optimize()
        before = list(self.graph.poses)
        sequential = [e for e in self.graph.edges if e.kind == "sequential"]
        tension = self.graph.chi2_many(sequential)
        lcfg = self.config.loop_closure
        pending = list(new_edges)
        while pending:
            for e in pending:
                self.graph.add_edge(e)
            self.graph.optimize()
            worst = max(pending, key=self.graph.chi2)
            # The sequential edges' added tension (those of the graph before the closures; none are new).
            seq_worst = float(np.max(self.graph.chi2_many(sequential) - tension, initial=0.0))
            if self.graph.chi2(worst) <= lcfg.max_chi2 and seq_worst <= 4.0 * lcfg.max_chi2:
                break
            for e in pending:
                self.graph.remove_edge(e)
            pending.remove(worst)
            self.graph.poses = list(before)
            self.metrics.closures_rejected += 1
            self.metrics.closures_rejected_by_graph += 1
            self.metrics.closure_reasons["inconsistent with the graph"] = (
                self.metrics.closure_reasons.get("inconsistent with the graph", 0) + 1
            )
        if not new_edges:
            self.graph.optimize()  # the odometry edges alone
            self.graph_version += 1
            self.frontend.reanchor(self.graph.poses[-1])
        self.metrics.optimized_at = len(self.keyframes) - 1
        if pending:
            self.metrics.closures_accepted += len(pending)
            self._drop_contradicted_closures(keep=pending)
            self.graph_version += 1
            self.frontend.reanchor(self.graph.poses[-1])
        self.metrics.time_optimize_s += time.perf_counter() - start

    def _drop_contradicted_closures(self, keep: list[Edge]) -> None:
        """Drop earlier closures the graph has come to disagree with, worst first, re-optimising after each.

        A closure accepted early, when little of the graph could contradict it, may be wrong (a corridor
        matched a few metres off); the closures found since pull against it under their robust kernels until
        its error passes the consistency gate. ``keep``: the closures just accepted, already checked.
        """
        gate = self.config.loop_closure.contradicted_chi2
        while True:
            older = [e for e in self.graph.edges if e.kind == "loop" and all(e is not k for k in keep)]
            if not older:
                return
            worst = max(older, key=self.graph.chi2)
            if self.graph.chi2(worst) <= gate:
                return
            self.graph.remove_edge(worst)
            self.graph.optimize()
            self.metrics.closures_accepted -= 1
            self.metrics.closures_rejected += 1
            self.metrics.closures_rejected_by_graph += 1
            reason = "contradicted by later closures"
            self.metrics.closure_reasons[reason] = self.metrics.closure_reasons.get(reason, 0) + 1

    def _rebuild_local_map(self, around: SE2 | None = None) -> None:
        """The last keyframes' points; continuing a saved map, also its keyframes nearest to ``around`` (by
        default the last keyframe)."""
        n = self.config.frontend.local_map_keyframes
        first = max(self.map_keyframes, len(self.keyframes) - n)
        chosen = list(range(first, len(self.keyframes)))
        if self.map_keyframes:
            at = around if around is not None else self.graph.poses[-1]
            saved = np.array([(p.x, p.y) for p in self.graph.poses[: self.map_keyframes]])
            d = np.hypot(saved[:, 0] - at.x, saved[:, 1] - at.y)
            near = np.argsort(d)[:n]
            chosen += [int(k) for k in near if d[k] <= self.config.frontend.saved_map_radius_m and k < first]
        parts = [(self.graph.poses[k], self.keyframes[k].points, self.keyframes[k].normals) for k in sorted(chosen)]
        self.frontend.set_local_map(PointMap.merge(parts, self.config.frontend.map_voxel_m))
        if self.config.frontend.feature_initial:
            first = max(0, len(self.keyframes) - self.config.frontend.feature_keyframes)
            self.frontend.local_features = FeatureSet.concat([
                kf.features.transformed(self.graph.poses[k])
                for k, kf in enumerate(self.keyframes[first:], start=first) if kf.features is not None
            ])

    # ---------------------------------------------------------------- results
    def poses(self) -> list[SE2]:
        """One world pose per used scan, following the optimised graph."""
        return [self.graph.poses[k] @ T for k, T in zip(self.scan_keyframe, self.scan_T_kf, strict=True)]

    def trajectory(self) -> Trajectory:
        """The trajectory: one pose per used scan, stamps = the scans' stamps."""
        if not self.scan_stamps:
            raise SlamError("no scans were used: the trajectory is empty")
        stamps = np.array(self.scan_stamps)
        if self._skipped_stamps:
            # Stamps that do not increase cannot stamp a trajectory (the metrics carry a warning).
            stamps = np.arange(stamps.size, dtype=np.float64)
        return Trajectory.from_se2(stamps, self.poses())

    def keyframe_poses(self) -> list[SE2]:
        return list(self.graph.poses)

    def graph_edges(self) -> list[Edge]:
        return list(self.graph.edges)

    def saved_map(self) -> SavedMap2D:
        """The map of the run, to save and load back: its keyframes at their optimised poses and its pose graph."""
        if not self.keyframes:
            raise SlamError("no keyframes: no map to save")
        poses = self.keyframe_poses()
        keyframes = tuple(
            MapKeyframe(kf.scan_index, kf.stamp, pose, kf.points, kf.normals, kf.full_points,
                        np.asarray(kf.laser_origin, dtype=np.float64).reshape(2))
            for kf, pose in zip(self.keyframes, poses, strict=True)
        )  # fmt: skip
        return SavedMap2D(self.config.to_dict(), keyframes, tuple(self.graph_edges()))

    def point_map(self) -> FloatArray:
        """(N, 2) world points of every keyframe, thinned on the map voxel, metres."""
        parts = [(self.graph.poses[k], kf.points, kf.normals) for k, kf in enumerate(self.keyframes)]
        return PointMap.merge(parts, self.config.frontend.map_voxel_m).points

    def occupancy_grid(self) -> OccupancyGrid:
        """The log-odds occupancy grid of every keyframe scan at its optimised pose."""
        if not self.keyframes:
            raise SlamError("no keyframes: nothing to map")
        origins = [self.graph.poses[k].apply(kf.laser_origin[None, :])[0] for k, kf in enumerate(self.keyframes)]
        clouds = [self.graph.poses[k].apply(kf.full_points) for k, kf in enumerate(self.keyframes)]
        return build_occupancy_grid(origins, clouds, self.config.grid)

    def metrics_dict(self) -> dict[str, Any]:
        m = self.metrics
        span = (m.last_stamp - m.first_stamp) if m.first_stamp is not None and m.last_stamp is not None else 0.0
        if self._skipped_stamps:
            span = float("nan")
        return {
            "scans_in": m.scans_in,
            "scans_used": m.scans_used,
            "keyframes": m.keyframes,
            "closures_accepted": m.closures_accepted,
            "closures_rejected": m.closures_rejected,
            "closures_rejected_by_graph": m.closures_rejected_by_graph,
            "closure_attempts": self.closer.attempts,
            "closure_reasons": dict(m.closure_reasons),
            "optimizations": self.graph.optimizations,
            "odometry_loop_scales": m.odometry_loop_scales,
            "frontend_fallbacks": self.frontend.fallbacks,
            "odometry_jumps_ignored": self.frontend.odometry_jumps,
            "odometry_stalled_scans": self.frontend.odometry_stalled_scans,
            "poor_matches": self.frontend.poor_matches,
            "feature_guesses": self.frontend.feature_guesses,
            "interlace_delay_s": self.interlace.delay_s,
            "self_hit_cells": self.self_hits.fixed,
            "interlace_samples": self.interlace.samples,
            "map_keyframes": self.map_keyframes,
            "time_total_s": m.time_total_s,
            "time_frontend_s": m.time_total_s - m.time_loop_closure_s - m.time_optimize_s - m.time_refine_s,
            "time_loop_closure_s": m.time_loop_closure_s,
            "time_optimize_s": m.time_optimize_s,
            "time_refine_s": m.time_refine_s,
            "refine": dict(m.refine),
            "closure_checks": [dict(c) for c in m.closure_checks],
            "data_duration_s": span,
            "warnings": list(m.warnings),
        }


def _scaled_information(sxy: float, sth: float, kxy: float, kth: float) -> FloatArray:
    """The information of a motion-model step of sigmas (sxy, sth) scaled by (kxy, kth)."""
    return np.diag([1.0 / (kxy * sxy) ** 2, 1.0 / (kxy * sxy) ** 2, 1.0 / (kth * sth) ** 2])


def _covariance(edge: Edge) -> FloatArray:
    return np.asarray(np.linalg.inv(edge.information), dtype=np.float64)


def _in_frame(cov_world: FloatArray, T_world_frame: SE2) -> FloatArray:
    """A (3, 3) world-frame pose covariance expressed in the frame ``T_world_frame`` (x, y rotated)."""
    R = np.eye(3)
    R[:2, :2] = T_world_frame.rotation.T
    return np.asarray(R @ cov_world @ R.T, dtype=np.float64)
