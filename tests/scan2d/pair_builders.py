"""Synthetic scan pairs with exact ground truth, shared by the matcher tests."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lidarslam.eval.pose import pose_error
from lidarslam.geometry import SE2
from lidarslam.sim import SensorModel, World, simulate_scan, worlds


def laser_pair(
    sensor: SensorModel, pose_ref: SE2, pose_cur: SE2, seed: int = 0, world: World | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], SE2]:
    """Points of two simulated scans (laser frames) and the true T_ref_cur between the laser frames."""
    rng = np.random.default_rng(seed)
    world = world or worlds.office()
    ref = simulate_scan(world, sensor, pose_ref, rng)
    cur = simulate_scan(world, sensor, pose_cur, rng)
    truth = (pose_ref @ sensor.T_base_laser).between(pose_cur @ sensor.T_base_laser)
    return ref.points(), cur.points(), truth


def pose_errors(truth: SE2, estimate: SE2) -> tuple[float, float]:
    """Translation (m) and rotation (deg) error of ``estimate``."""
    err = pose_error(estimate, truth)
    return err.trans_m, err.rot_deg
