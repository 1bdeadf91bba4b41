"""Returns that ride with the robot (its body, a mast): learnt on the first moving scans, masked from then on."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.self_hits import SelfHits
from lidarslam.types import LaserScan

MAST_DEG, MAST_M = 40.0, 0.15  # a cable 15 cm from the laser, seen by the beams within 4 deg of 40 deg


def _with_mast(scan: LaserScan) -> LaserScan:
    ranges = scan.ranges.copy()
    ranges[np.abs(np.degrees(scan.angles) - MAST_DEG) < 4.0] = MAST_M
    return replace(scan, ranges=ranges)


def _scans(n: int, mast: bool) -> list[LaserScan]:
    out = simulate_sequence(worlds.office(), sensors.RPLIDAR_A2, worlds.office_path(n), np.random.default_rng(4))
    return [_with_mast(s) for s in out] if mast else out


def test_the_mast_is_learnt_and_the_world_kept() -> None:
    hits = SelfHits()
    scans = _scans(40, mast=True)
    for k, scan in enumerate(scans):
        assert hits.cells is None or k >= hits.scans_needed  # nothing masked before 20 moving scans
        hits.observe(scan.points_in_base(), scan.pose)  # type: ignore[arg-type]
    assert hits.cells is not None and hits.fixed >= 1
    last = scans[-1].points_in_base()
    own = hits.own(last)
    assert own is not None
    mast = np.abs(np.hypot(last[:, 0], last[:, 1]) - MAST_M) < 1e-6
    assert np.array_equal(own, mast)  # every mast return, no world return


def test_a_robot_standing_still_learns_nothing() -> None:
    hits = SelfHits()
    scan = _scans(1, mast=True)[0]
    for _ in range(100):
        hits.observe(scan.points_in_base(), SE2(1.0, 2.0, 0.3))
    assert hits.cells is None and hits.scans == 1


def test_slam_maps_without_the_mast_and_leaves_a_clean_log_alone() -> None:
    clean = _scans(80, mast=False)
    on = {"frontend": {"self_hits": True}}  # off by default
    default = Slam2D(Slam2DConfig.from_dict(on))
    off = Slam2D(Slam2DConfig.from_dict({"frontend": {"self_hits": False}}))
    for scan in clean:
        default.add_scan(scan)
        off.add_scan(scan)
    assert default.metrics_dict()["self_hit_cells"] == 0
    assert [p.as_vector().tolist() for p in default.poses()] == [p.as_vector().tolist() for p in off.poses()]

    masted = Slam2D(Slam2DConfig.from_dict(on))
    for scan in _scans(80, mast=True):
        masted.add_scan(scan)
    assert masted.metrics_dict()["self_hit_cells"] >= 1
    late = [kf for kf in masted.keyframes if kf.scan_index > 40]
    assert late and all(np.min(np.hypot(kf.full_points[:, 0], kf.full_points[:, 1])) > 0.3 for kf in late)


def test_a_wall_beside_a_straight_run_is_not_the_robot() -> None:
    """Driving straight 0.4 m from a wall, its returns stay in the same base-frame cells: not masked until the robot
    has faced three ways (radish freiburg-079 has such a wall at 0.95 m for its first scans)."""
    world = worlds.corridor(length_m=40.0, width_m=0.8)
    path = [SE2(1.0 + 0.1 * k, 0.0, 0.0) for k in range(80)]
    scans = simulate_sequence(world, sensors.RPLIDAR_A2, path, np.random.default_rng(2), with_odometry=False)
    hits = SelfHits()
    for scan, pose in zip(scans, path, strict=True):
        hits.observe(scan.points_in_base(), pose)
    assert hits.scans == 80 and hits.cells is None
    assert hits.own(scans[-1].points_in_base()) is None
