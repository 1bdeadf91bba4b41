"""Peer 2D SLAM / odometry pipelines run over a whole log, for ``bench_slam2d.py``.

Each ``run_<peer>(scans) -> PeerRun`` returns one pose per scan (T_world_base) and the wall time.

- ``yag_slam``: yag-slam 0.3 (OpenKarto's correlative matcher and loop closure, SPA optimisation),
  its own defaults (``GraphSlam(Scan2DMatcherCpp(), Scan2DMatcherCpp(loop=True))``). Like Karto, a scan enters
  the graph only after 0.2 m or 10 deg of odometry; the scans in between get the last graph pose composed
  with the odometry since it. A log without odometry (``scan.odom`` None) gives no travel to gate on: every
  scan enters the graph, each matched from the last graph pose. Poses are read back from the optimised graph
  at the end; ``closures`` counts the scans whose loop closure it accepted (it does not count rejections).
- ``kiss_icp``: KISS-ICP as 2D odometry: each scan lifted to two layers z = ±0.1 m and registered by the
  ``KissICP`` pipeline (0.3 m voxels, a fixed 0.3 m correspondence threshold as in ``peers2d.py``, no
  deskewing, one thread); no loop closure.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.types import LaserScan


@dataclass(frozen=True)
class PeerRun:
    name: str
    poses: list[SE2]
    seconds: float
    note: str = ""
    closures: int | None = None


def _regular_beams(scan: LaserScan) -> tuple[np.ndarray, float, float]:
    inc = float(np.median(np.diff(scan.angles)))
    ranges = np.where(scan.valid_mask(), scan.ranges, np.nan)
    return ranges, float(scan.angles[0]), inc


def run_yag_slam(scans: list[LaserScan], *, min_travel_m: float = 0.2, min_turn_rad: float = 0.175) -> PeerRun:
    from yag_slam.graph_slam import GraphSlam
    from yag_slam.models import LocalizedRangeScan
    from yag_slam.scan_matching import Scan2DMatcherCpp

    start = time.perf_counter()
    slam = GraphSlam(Scan2DMatcherCpp({}), Scan2DMatcherCpp({}, loop=True))
    added: list[tuple[int, LocalizedRangeScan]] = []
    last_odom: SE2 | None = None
    owner: list[tuple[int, SE2]] = []  # (index into added, odometry increment since that scan)
    closures = 0
    for scan in scans:
        odom = scan.odom or SE2()
        step = last_odom.between(odom) if last_odom is not None else None
        moved = step is None or step.translation_norm >= min_travel_m or abs(step.theta) >= min_turn_rad
        if scan.odom is None or moved:
            ranges, amin, inc = _regular_beams(scan)
            reach = float(np.nanmax(ranges)) if np.any(np.isfinite(ranges)) else 1.0
            thr = float(min(20.0, reach))
            amax = amin + inc * (ranges.size - 1)
            rng = np.where(np.isfinite(ranges), ranges, thr + 1.0)
            lrs = LocalizedRangeScan(rng.tolist(), amin, amax, inc, 0.0, thr + 1.0, thr, odom.x, odom.y, odom.theta)
            _, closed = slam.process_scan(lrs)
            closures += bool(closed)
            added.append((len(owner), lrs))
            last_odom = odom
            owner.append((len(added) - 1, SE2()))
        else:
            owner.append((len(added) - 1, step or SE2()))
    graph_poses = []
    for _, lrs in added:
        p = lrs.corrected_pose
        graph_poses.append(SE2(float(p.x), float(p.y), float(p.euler[-1])))
    poses = [graph_poses[k] @ inc for k, inc in owner]
    seconds = time.perf_counter() - start
    return PeerRun("yag-slam (OpenKarto)", poses, seconds, f"{len(added)} scans in its graph", closures)


def run_kiss_icp(
    scans: list[LaserScan], *, voxel_size_m: float = 0.3, threshold_m: float | None = 0.3
) -> PeerRun:
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
    from kiss_icp.kiss_icp import KissICP

    reach = max(float(s.ranges[s.valid_mask()].max()) for s in scans[:50] if s.valid_mask().any())
    config = KISSConfig(
        data=DataConfig(max_range=min(reach, 40.0) + 1.0, min_range=0.0, deskew=False),
        mapping=MappingConfig(voxel_size=voxel_size_m),
        registration=RegistrationConfig(max_num_threads=1),
        adaptive_threshold=AdaptiveThresholdConfig(fixed_threshold=threshold_m),
    )
    odometry = KissICP(config)
    start = time.perf_counter()
    poses: list[SE2] = []
    for scan in scans:
        pts = scan.points_in_base()
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= 40.0]
        # Two layers (z = +-0.1 m) hold z, roll and pitch, which a single plane leaves free.
        lifted = np.vstack([np.column_stack((pts, np.full(len(pts), z))) for z in (-0.1, 0.1)])
        odometry.register_frame(lifted, np.zeros(len(lifted)))
        m = np.asarray(odometry.last_pose)
        poses.append(SE2(float(m[0, 3]), float(m[1, 3]), math.atan2(m[1, 0], m[0, 0])))
    return PeerRun("KISS-ICP (2D odometry)", poses, time.perf_counter() - start)
