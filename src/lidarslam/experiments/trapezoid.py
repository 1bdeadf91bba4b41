"""The seed's trapezoid experiment in simulation (Ren, Liu & He 2021, their real-world test).

Ten RPLIDAR A2 scans of :func:`lidarslam.sim.worlds.trapezoid_platform` from random viewpoints around it,
nine aligned to the first by each method, merged in the first scan's frame; the platform's edge lengths are
measured from the merged points (:func:`lidarslam.eval.segments.measure_polygon_edges`) and compared with
the truth. A ``ground_truth`` row merges the scans at their exact poses: the floor the sensor noise leaves.

The measurement knows what a surveyor of the real platform would: its topology (which edge follows which)
and a rough guess of its vertices (the true ones each moved by up to ``guess_error_m`` per axis, seeded,
the same guess for every method); it assigns the points to the edges by its own passes over the merged
cloud, never by the true polygon, and weighs each return by the sensor's noise at its range and incidence.

The issue's protocol is that pairwise one (``rows``). With ``TrapezoidConfig.refine`` set, every method's
nine pairwise estimates are then refined and measured again (``refined``), by the same method's matcher:
a second protocol reported beside the first, never in its place. A :class:`PoseGraphConfig` matches
every overlapping pair and solves the SE(2) least squares
(:func:`lidarslam.experiments.pairgraph.refine_by_pose_graph`);
a :class:`MultiViewConfig` re-aligns each scan to a virtual scan of the other nine merged
(:func:`lidarslam.experiments.multiview.refine_to_others`). Scan 0 stays fixed in both.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from lidarslam.errors import EvalError, LidarSlamError
from lidarslam.eval.segments import EdgeLengthConfig, EdgeLengthResult, measure_polygon_edges
from lidarslam.experiments.multiview import MultiViewConfig, MultiViewResult, refine_to_others
from lidarslam.experiments.pairgraph import PoseGraphConfig, PoseGraphResult, refine_by_pose_graph
from lidarslam.experiments.pairs import METHODS, laser_pose, perturbed, reference_relative
from lidarslam.geometry import SE2
from lidarslam.scan2d.matcher import MatchFn, estimate_of, library_matcher
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.types.scan import LaserScan


@dataclass(frozen=True)
class TrapezoidConfig:
    """scans: how many scans (the first is the reference); noise: the initial-guess offset (as the bench);
    min_edge_points: viewpoints are redrawn until every edge gets this many points in the merged scans;
    view_clearance_m: the viewpoints' distance to the platform's nearest edge (a user walking around it);
    guess_error_m: how far (per axis, uniform) each vertex of the measurement's rough guess is from the
    truth; edges: the measurement (its noise model is the sensor's data sheet, 1 % of the range);
    refine: when set, the refinement run after the pairwise alignments (a second protocol; module docstring);
    warmup: one untimed call per method first (compiled kernels, caches), as the match bench does."""

    methods: tuple[str, ...] = METHODS
    scans: int = 10
    noise_xy_m: float = 0.1
    noise_theta_deg: float = 5.0
    min_edge_points: int = 30
    max_redraws: int = 50
    view_clearance_m: tuple[float, float] = (0.8, 3.0)
    guess_error_m: float = 0.05
    edges: EdgeLengthConfig = field(default_factory=EdgeLengthConfig)
    refine: PoseGraphConfig | MultiViewConfig | None = None
    warmup: bool = True


#: The protocols a row can come from: the issue's nine pairwise alignments to scan 0, or those refined by
#: a pose graph over all overlapping pairs, or by re-alignment to virtual scans of the others.
PAIRWISE, POSE_GRAPH, VIRTUAL_SCAN = "pairwise", "pose_graph", "virtual_scan"


@dataclass(frozen=True)
class TrapezoidRow:
    """median_ms: the median matcher call of this protocol (a multi-view call includes building its
    virtual scan); total_ms: all the alignment this row's poses took (a multi-view row includes the
    pairwise stage it starts from); failures: matcher calls that raised (their pose kept)."""

    method: str
    mean_rel_err: float
    max_rel_err: float
    worst_edge: int
    measured_edges: int
    median_ms: float
    edges: EdgeLengthResult = field(repr=False)
    protocol: str = PAIRWISE
    total_ms: float = 0.0
    failures: int = 0

    def as_dict(self) -> dict[str, object]:
        return {
            "method": self.method, "mean_rel_err": self.mean_rel_err, "max_rel_err": self.max_rel_err,
            "worst_edge": self.worst_edge, "worst_edge_true_m": float(self.edges.true_m[self.worst_edge])
            if self.worst_edge >= 0 else None, "measured_edges": self.measured_edges, "median_ms": self.median_ms,
            "protocol": self.protocol, "total_ms": self.total_ms, "failures": self.failures,
        }  # fmt: skip


@dataclass(frozen=True)
class TrapezoidResult:
    """rows: one per method, plus ``ground_truth`` (the scans merged at their exact poses: the floor the
    sensor noise alone leaves). scans: the simulated scans; estimates: per method the T_ref_cur of scans
    0..n-1 in scan 0's laser frame (scan 0 the identity). refined / refined_estimates: the same after the
    refinement (one row per method, no ``ground_truth``), empty unless ``config.refine``."""

    rows: tuple[TrapezoidRow, ...]
    scans: tuple[LaserScan, ...]
    estimates: dict[str, tuple[SE2, ...]]
    true_lengths_m: np.ndarray
    refined: tuple[TrapezoidRow, ...] = ()
    refined_estimates: dict[str, tuple[SE2, ...]] = field(default_factory=dict)


def _merged_world_points(
    scans: Sequence[LaserScan], T_0_k: Sequence[SE2]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All scans' returns placed by scan 0's true laser pose and the relative poses: points (N, 2) in the
    world frame, their ranges (N,) metres and unit beam directions (N, 2) in that frame."""
    T_world_0 = laser_pose(scans[0], "ground_truth", 0)
    pts, ranges, dirs = [], [], []
    for s, T in zip(scans, T_0_k, strict=True):
        T_world_k = T_world_0 @ T
        ok = s.valid_mask()
        bearing = s.angles[ok] + T_world_k.theta
        pts.append(T_world_k.apply(s.points()))
        ranges.append(s.ranges[ok])
        dirs.append(np.column_stack((np.cos(bearing), np.sin(bearing))))
    return np.concatenate(pts), np.concatenate(ranges), np.concatenate(dirs)


def _measure(
    scans: Sequence[LaserScan], T_0_k: Sequence[SE2], guess: np.ndarray, true_m: np.ndarray,
    config: EdgeLengthConfig,
) -> EdgeLengthResult:
    pts, ranges, dirs = _merged_world_points(scans, T_0_k)
    return measure_polygon_edges(pts, guess, config, ranges=ranges, directions=dirs, true_lengths_m=true_m)


# the viewpoint check (trapezoid_scans): the first measurement's single pass around the true polygon, so
# that the scans drawn for a seed do not depend on the measurement's settings
_COVERAGE = EdgeLengthConfig(gate_m=0.15, first_gate_m=0.15, first_trim_m=0.05, end_trim_m=0.05, passes=1)


def trapezoid_scans(seed: int, config: TrapezoidConfig | None = None) -> list[LaserScan]:
    """The experiment's scans: RPLIDAR A2 scans of :func:`worlds.trapezoid_platform` from random viewpoints
    around it, redrawn (seeded) until every edge of the platform is seen well enough to be measured."""
    cfg = config or TrapezoidConfig()
    world = worlds.trapezoid_platform()
    assert world.polygon is not None
    rng = np.random.default_rng(seed)
    for _ in range(cfg.max_redraws):
        near, far = cfg.view_clearance_m
        poses = worlds.trapezoid_viewpoints(cfg.scans, rng, min_clearance_m=near, max_distance_m=far)
        scans = [simulate_scan(world, sensors.RPLIDAR_A2, p, rng, stamp=0.1 * k) for k, p in enumerate(poses)]
        exact = [laser_pose(scans[0], "ground_truth", 0).inverse() @ laser_pose(s, "ground_truth", k)
                 for k, s in enumerate(scans)]  # fmt: skip
        edges = measure_polygon_edges(_merged_world_points(scans, exact)[0], world.polygon, _COVERAGE)
        if edges.measured_count == world.polygon.shape[0] and edges.points_per_edge.min() >= cfg.min_edge_points:
            return scans
    raise EvalError(f"no viewpoint set in {cfg.max_redraws} draws (seed {seed}) sees every edge of the platform")


def run_trapezoid(
    seed: int = 0,
    config: TrapezoidConfig | None = None,
    *,
    matchers: Mapping[str, MatchFn] | None = None,
) -> TrapezoidResult:
    """The seed's trapezoid experiment (see the module docstring). The seed does not say how its nine scans
    were initialised; here each starts from its true pose relative to scan 0 plus the bench's uniform offset
    (default +-0.1 m per axis, +-5 deg), seeded by ``seed``."""
    cfg = config or TrapezoidConfig()
    scans = trapezoid_scans(seed, cfg)
    polygon = worlds.trapezoid_platform().polygon
    assert polygon is not None
    rng = np.random.default_rng(seed + 7919)
    true_m = np.hypot(*(np.roll(polygon, -1, axis=0) - polygon).T)
    guess = polygon + np.random.default_rng(seed + 104729).uniform(-cfg.guess_error_m, cfg.guess_error_m, polygon.shape)
    truths = [reference_relative(scans, 0, k, "ground_truth") for k in range(len(scans))]
    initials = [truths[0]] + [perturbed(T, rng, cfg.noise_xy_m, cfg.noise_theta_deg) for T in truths[1:]]
    fns: dict[str, MatchFn] = {m: library_matcher(m) for m in cfg.methods}
    fns.update(matchers or {})
    def row(name: str, T_0_k: Sequence[SE2], times: Sequence[float], protocol: str = PAIRWISE,
            total_ms: float = 0.0, failures: int = 0) -> TrapezoidRow:  # fmt: skip
        edges = _measure(scans, T_0_k, guess, true_m, cfg.edges)
        return TrapezoidRow(
            method=name, mean_rel_err=edges.mean_rel_err, max_rel_err=edges.max_rel_err,
            worst_edge=edges.worst_edge, measured_edges=edges.measured_count, median_ms=float(np.median(times)),
            edges=edges, protocol=protocol, total_ms=total_ms, failures=failures,
        )  # fmt: skip

    rows = [row("ground_truth", truths, [0.0])]
    estimates: dict[str, tuple[SE2, ...]] = {"ground_truth": tuple(truths)}
    refined: list[TrapezoidRow] = []
    refined_estimates: dict[str, tuple[SE2, ...]] = {}
    for name, fn in fns.items():
        if cfg.warmup and len(scans) > 1:
            with contextlib.suppress(LidarSlamError):
                fn(scans[0], scans[1], initials[1])
        est, times, failures = [SE2.identity()], [], 0
        for k in range(1, len(scans)):
            t0 = time.perf_counter()
            try:
                T, _, _ = estimate_of(fn(scans[0], scans[k], initials[k]))
            except LidarSlamError:
                T, failures = initials[k], failures + 1
            times.append((time.perf_counter() - t0) * 1000.0)
            est.append(T)
        estimates[name] = tuple(est)
        rows.append(row(name, est, times, total_ms=float(np.sum(times)), failures=failures))
        if cfg.refine is not None:
            if isinstance(cfg.refine, PoseGraphConfig):
                out: PoseGraphResult | MultiViewResult = refine_by_pose_graph(scans, est, fn, cfg.refine)
            else:
                out = refine_to_others(scans, est, fn, cfg.refine)
            protocol = POSE_GRAPH if isinstance(out, PoseGraphResult) else VIRTUAL_SCAN
            refined_estimates[name] = out.poses
            total = float(np.sum(times) + np.sum(out.ms))
            refined.append(row(name, out.poses, out.ms or [0.0], protocol, total, failures + out.failures))
    return TrapezoidResult(
        tuple(rows), tuple(scans), estimates, rows[0].edges.true_m, tuple(refined), refined_estimates
    )

