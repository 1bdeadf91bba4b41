"""De-skew: simulated SICK scans whose odd beams are taken a known delay after the even ones, and simulated
RPLIDAR sweeps taken while the robot turns."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lidarslam.eval.trajectory import ate
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.deskew import (
    InterlaceCalibration,
    at_sweep_end,
    beam_points,
    beam_times,
    deskew,
    interlace_times,
)
from lidarslam.types import LaserScan

DELAY_S = 1.0 / 75.0


def _interlaced_scan(T_mid: SE2, twist: np.ndarray, delay_s: float, rng: np.random.Generator | None) -> LaserScan:
    """Even beams seen from the pose ``delay/2`` before ``T_mid``, odd beams from ``delay/2`` after it."""
    world = worlds.office()
    before = simulate_scan(world, sensors.SICK_LMS, T_mid @ SE2.from_vector(-0.5 * delay_s * twist), rng)
    after = simulate_scan(world, sensors.SICK_LMS, T_mid @ SE2.from_vector(0.5 * delay_s * twist), rng)
    ranges = before.ranges.copy()
    ranges[1::2] = after.ranges[1::2]
    return LaserScan(ranges=ranges, angles=before.angles, range_max=before.range_max, pose=T_mid)


def _wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance (N,) of world points (N, 2) to the nearest wall segment of the office."""
    seg = worlds.office().segments
    a, d = seg[:, 0, :], seg[:, 1, :] - seg[:, 0, :]
    q = points[:, None, :] - a[None, :, :]
    u = np.clip((q * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[None], 0.0, 1.0)
    return np.asarray(np.linalg.norm(q - u[..., None] * d[None], axis=-1).min(axis=1))


def test_deskew_moves_both_sweeps_to_the_mid_pose() -> None:
    twist = np.array([1.2, 0.0, 1.0])  # 1.2 m/s and 57 deg/s: the halves are 1.6 cm and 0.76 deg apart
    T_mid = SE2(2.0, 1.0, 0.3)
    scan = _interlaced_scan(T_mid, twist, DELAY_S, None)
    raw, odd = beam_points(scan, 0.05, 40.0)
    fixed = deskew(raw, interlace_times(odd, DELAY_S), twist)
    # Every point seen from the mid pose lies on a wall: its distance to the nearest wall segment.
    walls_raw = _wall_distance(T_mid.apply(raw))
    walls_fixed = _wall_distance(T_mid.apply(fixed))
    for half in (odd, ~odd):
        assert np.median(walls_raw[half]) > 0.004
        assert np.median(walls_fixed[half]) < 0.05 * np.median(walls_raw[half])


@pytest.mark.parametrize(("delay_s", "expect_on"), [(DELAY_S, True), (0.0, False)])
def test_calibration_measures_the_delay(delay_s: float, expect_on: bool) -> None:
    rng = np.random.default_rng(3)
    cal = InterlaceCalibration(FrontEndConfig(interlace_samples=30))
    path = worlds.office_path(60)
    for k, T in enumerate(path):
        twist = np.array([1.0, 0.0, 0.8 if k % 2 else -0.6])
        scan = _interlaced_scan(T, twist, delay_s, rng)
        cal.observe(*beam_points(scan, 0.05, 40.0), twist)
        if cal.delay_s is not None:
            break
    assert cal.delay_s is not None and cal.samples == 30
    if expect_on:
        assert cal.delay_s == pytest.approx(delay_s, rel=0.15)
    else:
        assert cal.delay_s == 0.0 or abs(cal.delay_s) < 1e-3


def test_a_fixed_delay_skips_the_calibration() -> None:
    cal = InterlaceCalibration(FrontEndConfig(interlace_delay_s=0.01))
    assert cal.delay_s == 0.01
    slam = Slam2D(Slam2DConfig.from_dict({"frontend": {"interlace_delay_s": 0.0}}))
    assert slam.interlace.delay_s == 0.0


# --- a spinning scanner's sweep ------------------------------------------------------------------------

RPLIDAR_SWEEP_S = 0.1  # an RPLIDAR A2 at 10 Hz: its 800 beams over one turn
TURNING = np.array([1.0, 0.0, np.radians(80.0)])  # 1 m/s and 80 deg/s: the turn is 8 deg within one sweep


def _arc(T: SE2, twist: np.ndarray, t: float) -> SE2:
    """``T`` moved for ``t`` seconds at the constant body ``twist``: an exact arc."""
    th = twist[2] * t
    a, b = (np.sin(th) / th, (1.0 - np.cos(th)) / th) if abs(th) > 1e-12 else (1.0, 0.0)
    vx, vy = twist[0] * t, twist[1] * t
    return T @ SE2(a * vx - b * vy, b * vx + a * vy, th)


def _timed_scan(T: SE2, twist: np.ndarray, rng: np.random.Generator | None, stamp: float = 0.0) -> LaserScan:
    sensor = sensors.RPLIDAR_A2
    return simulate_scan(worlds.office(), sensor, T, rng, stamp=stamp, twist=twist,
                         time_increment=RPLIDAR_SWEEP_S / sensor.beam_count)  # fmt: skip


def test_a_sweep_is_moved_to_the_pose_at_its_end() -> None:
    T = SE2(2.0, 1.0, 0.3)
    scan = _timed_scan(T, TURNING, None, stamp=5.0)
    end = at_sweep_end(scan)
    span = (scan.beam_count - 1) * scan.time_increment
    assert end.stamp == pytest.approx(5.0 + span) and at_sweep_end(LaserScan.from_fov([1.0], 0.0, 0.1)).stamp == 0.0
    raw, _ = beam_points(scan, 0.05, 40.0)
    times = beam_times(scan, 0.05, 40.0)
    assert times.max() <= 0.0 and times.min() >= -span
    T_end = _arc(T, TURNING, span)
    walls_raw = _wall_distance(T_end.apply(raw))
    walls_fixed = _wall_distance(T_end.apply(deskew(raw, times, TURNING)))
    assert np.median(walls_raw) > 0.03  # up to 8 deg and 10 cm apart: walls drawn twice
    assert np.median(walls_fixed) < 0.003 and np.percentile(walls_fixed, 90) < 0.01
    assert deskew(raw, None, TURNING) is raw


def _ate_m(poses: list[SE2], truth: list[SE2]) -> float:
    """ATE rmse (m) after SE(2) alignment, paired by index."""
    stamps = np.arange(len(poses), dtype=np.float64)
    return ate(Trajectory.from_se2(stamps, poses), Trajectory.from_se2(stamps, truth), alignment="se2").rmse_m


def test_slam_takes_a_fast_turning_sweep_apart() -> None:
    """A handheld RPLIDAR turning up to 80 deg/s along the office, no odometry: with the sweep's timing the
    trajectory is about half as far off as with each scan taken as one instant (1.5 against 2.7 cm here; the
    same scans simulated without the skew: 0.6 cm)."""
    path = worlds.office_path(121, step_m=0.1, max_turn_deg=8.0)
    dt = 0.1
    twists = [a.between(b).as_vector() / dt for a, b in itertools.pairwise(path)]
    rng = np.random.default_rng(0)
    scans = [_timed_scan(path[i], twists[i], rng, stamp=i * dt) for i in range(120)]
    ends = [_arc(path[i], twists[i], (scans[i].beam_count - 1) * scans[i].time_increment) for i in range(120)]

    def run(config: dict[str, object] | None) -> list[SE2]:
        slam = Slam2D(Slam2DConfig.from_dict(config) if config else None)
        for s in scans:
            slam.add_scan(s)
        slam.finish()
        return slam.poses()

    deskewed = _ate_m(run(None), ends)
    as_instant = run({"frontend": {"deskew_sweep": False}})
    mids = [_arc(path[i], twists[i], 0.5 * RPLIDAR_SWEEP_S) for i in range(120)]
    instant = min(_ate_m(as_instant, ref) for ref in (path[:120], mids, ends))  # at whichever time suits it best
    assert deskewed < 0.02 and deskewed < 0.6 * instant, (deskewed, instant)
