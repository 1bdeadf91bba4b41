"""Odometry that stops coming or leaps: a repeated reading while the robot moves (a stall: mit-csail's froze three
times for 4 scans) is no news, and an implausible step (a jump) is no prior, where a corridor leaves the scans
free along it (slam2d/frontend.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.types import LaserScan

STALL = range(24, 28)  # scans whose odometry repeats the reading of scan 23 (in a turn, 5 deg a scan)
PATH = worlds.office_path(200, step_m=0.2)


def _run(scans: list[LaserScan], config: Slam2DConfig) -> tuple[Slam2D, list[SE2]]:
    slam = Slam2D(config)
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    return slam, slam.poses()


def _errors_m(poses: list[SE2], truth: list[SE2], scans: range) -> np.ndarray:
    """Each scan's position error after the first pose of both is laid on the other (the run starts at the origin)."""
    offset = truth[0] @ poses[0].inverse()
    return np.array([(offset @ poses[k]).between(truth[k]).translation_norm for k in scans])


def test_a_stalled_odometry_is_no_news_and_its_catch_up_no_prior() -> None:
    truth = PATH
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, truth, np.random.default_rng(3))
    frozen = [replace(s, odom=scans[STALL[0] - 1].odom) if k in STALL else s for k, s in enumerate(scans)]
    config = Slam2DConfig()
    slam, poses = _run(frozen, config)
    assert slam.metrics_dict()["odometry_stalled_scans"] >= len(STALL) - 1  # the first may still fit the reading
    held = _errors_m(poses, truth, range(STALL[0] - 1, STALL[-1] + 4))
    # Taken at its word (a stall never believed), the reading holds the robot back while it turns on.
    never = replace(config, frontend=replace(config.frontend, stall_margin=2.0))
    _, stuck = _run(frozen, never)
    assert _errors_m(stuck, truth, range(STALL[0] - 1, STALL[-1] + 4)).max() > 0.1  # 0.17 m
    assert held.max() < 0.05, held  # 0.03 m


def test_a_robot_that_stops_keeps_its_odometry() -> None:
    # The same path standing still for the scans of the stall: the repeated reading is the truth, no stall.
    path = PATH
    truth = path[: STALL[0]] + [path[STALL[0] - 1]] * len(STALL) + path[STALL[0]:]
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, truth, np.random.default_rng(3))
    still = [replace(s, odom=scans[STALL[0] - 1].odom) if k in STALL else s for k, s in enumerate(scans)]
    slam, poses = _run(still, Slam2DConfig())
    assert slam.metrics_dict()["odometry_stalled_scans"] == 0
    assert _errors_m(poses, truth, range(STALL[0] - 1, STALL[-1] + 4)).max() < 0.05


def test_an_odometry_jump_in_a_corridor_keeps_the_motion_along_it() -> None:
    # Straight down a corridor at 5 cm a scan (1.9 m/s); at scan 40 the odometry leaps 2 m ahead (and stays offset).
    # The scans say nothing along the corridor: the constant velocity holds there, not the leap.
    truth = [SE2(-5.0 + 0.05 * k, 0.0, 0.0) for k in range(80)]
    scans = simulate_sequence(worlds.corridor(), sensors.SICK_LMS, truth, np.random.default_rng(5))
    leap = SE2(2.0, 0.0, 0.0)
    jumped = [replace(s, odom=s.odom @ leap) if k >= 40 and s.odom is not None else s for k, s in enumerate(scans)]
    slam, poses = _run(jumped, Slam2DConfig())
    assert slam.metrics_dict()["odometry_jumps_ignored"] >= 1
    step = poses[39].between(poses[40])
    assert abs(step.x - 0.05) < 0.02, step
