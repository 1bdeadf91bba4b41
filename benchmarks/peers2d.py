"""Peer libraries' 2D scan matchers on one scan pair, for the benchmarks.

Each ``run_<peer>(ref_pts, cur_pts, initial) -> (T_ref_cur, ms)`` aligns ``cur_pts`` (M, 2) to
``ref_pts`` (N, 2), both laser-frame points in beam order (metres), from the guess ``initial``,
and returns the estimate with the wall time of everything the peer needs for that pair
(building its map or tree, lifting to 3D, estimating normals, the registration itself).
:func:`available_peers` wraps them as ``(ref: LaserScan, cur: LaserScan, initial) -> SE2``
callables for ``lidarslam.experiments.bench2d`` and says why any peer is unavailable.

Peers:
- ``karto``: OpenKarto's correlative matcher (``karto-scanmatcher``, module ``karto_scanmatcher``):
  ``Wrapper(ScanMatcherConfig()).match_scan(query, [base], penalize, do_fine)`` on
  ``LocalizedRangeScan(LaserScanConfig(min_angle, max_angle, angle_increment, min_range, max_range,
  range_threshold, name), ranges, odom_pose, corrected_pose, num, time)``; the query's corrected pose
  is the initial guess, ``best_pose`` the answer (the base scan sits at the origin). Its native
  defaults (0.3 m search, 1 cm grid, 0.03 m smear, ±20° coarse at 2°, 0.2° fine); ``range_threshold``
  is set to the pair's reach (karto's correlation grid is sized by it: 40 m would be 8000² cells).
  Invalid beams must be NaN/inf: karto turns a 0 into a point at the sensor.
- ``open3d_p2p`` / ``open3d_p2l``: Open3D ``registration_icp`` point-to-point and point-to-plane on the
  scans lifted to 3D. For point-to-plane the reference is lifted as two layers (z = ±0.1 m), so that
  Open3D's own normal estimation sees vertical walls and returns in-plane normals (a single z = 0
  layer has no defined normal); the current scan is lifted to z = 0. 0.5 m correspondence distance.
- ``kiss_icp``: KISS-ICP's ``KissICP`` pipeline on the pair: the reference registered as the first
  frame (it becomes the voxel map), the guess set as the constant-velocity prediction, then the current
  frame registered. Tuned for 2D indoor ranges: 0.3 m voxels (KISS-ICP finds neighbours only in
  adjacent voxels, so the voxel bounds its basin), a fixed 0.3 m threshold (the adaptive one has
  no motion history on a single pair), no deskewing, one thread. It thins a 2D scan hard (the source
  is voxelised at 1.5 voxels), which caps its accuracy on 2D data.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

# single-threaded like this project's matchers (Open3D and KISS-ICP would use every core)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.types.scan import LaserScan

FloatArray = NDArray[np.float64]
PeerRun = Callable[[FloatArray, FloatArray, SE2], tuple[SE2, float]]
ScanMatchFn = Callable[[LaserScan, LaserScan, SE2], SE2]


class PeerUnavailableError(RuntimeError):
    """A peer library that cannot run here; the message says why."""


def _se2_matrix4(T: SE2) -> FloatArray:
    m = np.eye(4)
    m[:2, :2] = T.rotation
    m[:2, 3] = T.translation
    return m


def _se2_from_matrix4(m: FloatArray) -> SE2:
    return SE2(float(m[0, 3]), float(m[1, 3]), math.atan2(float(m[1, 0]), float(m[0, 0])))


def _lift(points: FloatArray, z: float = 0.0) -> FloatArray:
    return np.column_stack((points, np.full(points.shape[0], z)))


# --------------------------------------------------------------------------- karto


def _karto():  # type: ignore[no-untyped-def]
    try:
        import karto_scanmatcher
    except ImportError as err:
        raise PeerUnavailableError(f"karto-scanmatcher is not installed ({err})") from err
    return karto_scanmatcher


def beams_from_points(points: FloatArray) -> tuple[FloatArray, float, float]:
    """Laser-frame points (M, 2) back to a regular beam layout: (ranges (B,), angle_min, increment).

    The points of a scan lie on its beam angles; the increment is the most common angular step
    between consecutive points, and beams without a point read NaN (no return).
    """
    angles = np.arctan2(points[:, 1], points[:, 0])
    ranges = np.hypot(points[:, 0], points[:, 1])
    order = np.argsort(angles)
    angles, ranges = angles[order], ranges[order]
    steps = np.diff(angles)
    steps = steps[steps > 1e-6]
    if steps.size == 0:
        raise PeerUnavailableError("karto needs at least two beams at distinct angles")
    increment = float(np.median(steps))
    index = np.rint((angles - angles[0]) / increment).astype(np.intp)
    beams = np.full(int(index[-1]) + 1, np.nan)
    beams[index] = ranges
    return beams, float(angles[0]), increment


def _karto_match(
    ref_beams: tuple[FloatArray, float, float], cur_beams: tuple[FloatArray, float, float], initial: SE2
) -> SE2:
    k = _karto()
    reach = max(float(np.nanmax(ref_beams[0])), float(np.nanmax(cur_beams[0])))
    range_threshold = float(min(40.0, math.ceil(reach) + 1.0))

    def scan(beams: tuple[FloatArray, float, float], pose: SE2, num: int):  # type: ignore[no-untyped-def]
        ranges, angle_min, inc = beams
        angle_max = angle_min + inc * (ranges.size - 1)
        cfg = k.LaserScanConfig(angle_min, angle_max, inc, 0.0, range_threshold + 1.0, range_threshold, "laser")
        p = k.Pose2(pose.x, pose.y, pose.theta)
        return k.LocalizedRangeScan(cfg, ranges.tolist(), p, k.Pose2(pose.x, pose.y, pose.theta), num, 0.0)

    matcher = k.Wrapper(k.ScanMatcherConfig())
    result = matcher.match_scan(scan(cur_beams, initial, 1), [scan(ref_beams, SE2.identity(), 0)], True, True)
    best = result.best_pose
    return SE2(float(best.x), float(best.y), float(best.yaw))


def run_karto(ref_pts: FloatArray, cur_pts: FloatArray, initial: SE2) -> tuple[SE2, float]:
    """OpenKarto's scan matcher on points turned back into beams."""
    _karto()
    t = time.perf_counter()
    T = _karto_match(beams_from_points(ref_pts), beams_from_points(cur_pts), initial)
    return T, (time.perf_counter() - t) * 1e3


def _scan_beams(scan: LaserScan) -> tuple[FloatArray, float, float]:
    """A scan's own beams when its angles are regular (invalid returns as NaN), else from its points."""
    inc = np.diff(scan.angles)
    if scan.angles.size > 1 and np.allclose(inc, inc[0], rtol=1e-6, atol=1e-9) and inc[0] > 0:
        return np.where(scan.valid_mask(), scan.ranges, np.nan), float(scan.angles[0]), float(inc[0])
    return beams_from_points(scan.points())


# --------------------------------------------------------------------------- Open3D


def _open3d():  # type: ignore[no-untyped-def]
    try:
        import open3d
    except ImportError as err:
        raise PeerUnavailableError(f"open3d is not installed ({err})") from err
    return open3d


def run_open3d_p2p(
    ref_pts: FloatArray, cur_pts: FloatArray, initial: SE2, max_distance_m: float = 0.5
) -> tuple[SE2, float]:
    """Open3D point-to-point ICP on the scans lifted to z = 0."""
    o3d = _open3d()
    reg = o3d.pipelines.registration
    t = time.perf_counter()
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_lift(ref_pts)))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_lift(cur_pts)))
    result = reg.registration_icp(
        source,
        target,
        max_distance_m,
        _se2_matrix4(initial),
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=60),
    )
    ms = (time.perf_counter() - t) * 1e3
    return _se2_from_matrix4(np.asarray(result.transformation)), ms


def run_open3d_p2l(
    ref_pts: FloatArray, cur_pts: FloatArray, initial: SE2, max_distance_m: float = 0.5
) -> tuple[SE2, float]:
    """Open3D point-to-plane ICP; the reference lifted as two layers so that its normals lie in the plane."""
    o3d = _open3d()
    reg = o3d.pipelines.registration
    t = time.perf_counter()
    walls = np.vstack((_lift(ref_pts, -0.1), _lift(ref_pts, 0.1)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(walls))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=20))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_lift(cur_pts)))
    result = reg.registration_icp(
        source,
        target,
        max_distance_m,
        _se2_matrix4(initial),
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=60),
    )
    ms = (time.perf_counter() - t) * 1e3
    # z, roll and pitch are free for vertical walls: keep the planar part
    return _se2_from_matrix4(np.asarray(result.transformation)), ms


# --------------------------------------------------------------------------- KISS-ICP


def run_kiss_icp(
    ref_pts: FloatArray,
    cur_pts: FloatArray,
    initial: SE2,
    voxel_size_m: float = 0.3,
    threshold_m: float = 0.3,
) -> tuple[SE2, float]:
    """KISS-ICP's pipeline on one pair: reference frame first, then the current one from the guess."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as err:
        raise PeerUnavailableError(f"kiss-icp is not installed ({err})") from err
    reach = float(max(np.hypot(*ref_pts.T).max(), np.hypot(*cur_pts.T).max()))
    t = time.perf_counter()
    config = KISSConfig(
        data=DataConfig(max_range=reach + 1.0, min_range=0.0, deskew=False),
        mapping=MappingConfig(voxel_size=voxel_size_m, max_points_per_voxel=100),
        registration=RegistrationConfig(max_num_threads=1),
        adaptive_threshold=AdaptiveThresholdConfig(fixed_threshold=threshold_m),
    )
    odometry = KissICP(config)
    odometry.register_frame(_lift(ref_pts), np.zeros(ref_pts.shape[0]))
    # the reference frame is the origin; the guess becomes KISS-ICP's motion prediction
    odometry.last_delta = _se2_matrix4(initial)
    odometry.register_frame(_lift(cur_pts), np.zeros(cur_pts.shape[0]))
    ms = (time.perf_counter() - t) * 1e3
    return _se2_from_matrix4(np.asarray(odometry.last_pose)), ms


# --------------------------------------------------------------------------- registry

#: peer name -> point-level runner
PEERS: dict[str, PeerRun] = {
    "karto": run_karto,
    "open3d_p2p": run_open3d_p2p,
    "open3d_p2l": run_open3d_p2l,
    "kiss_icp": run_kiss_icp,
}


def _scan_fn(name: str, run: PeerRun) -> ScanMatchFn:
    if name == "karto":

        def karto_scans(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
            return _karto_match(_scan_beams(ref), _scan_beams(cur), initial)

        return karto_scans

    def scans(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
        return run(ref.points(), cur.points(), initial)[0]

    return scans


def available_peers() -> tuple[dict[str, ScanMatchFn], list[str]]:
    """The peers that run here as ``(ref, cur, initial) -> T_ref_cur`` on scans, and why others do not."""
    rng = np.random.default_rng(0)
    ref = np.column_stack((np.linspace(-2.0, 2.0, 60), np.full(60, 2.0)))
    ref = np.vstack((ref, np.column_stack((np.full(40, 2.0), np.linspace(-1.0, 1.9, 40)))))
    ref = ref + rng.normal(0.0, 0.002, ref.shape)
    fns: dict[str, ScanMatchFn] = {}
    notes: list[str] = []
    for name, run in PEERS.items():
        try:
            run(ref, ref, SE2(0.02, -0.01, 0.01))
        except PeerUnavailableError as err:
            notes.append(f"{name}: unavailable: {err}")
            continue
        except Exception as err:  # a peer that crashes on a trivial pair is reported, not fatal
            notes.append(f"{name}: failed its smoke test: {type(err).__name__}: {err}")
            continue
        fns[name] = _scan_fn(name, run)
    return fns, notes
