"""Simulated scans: exact ray casting, then the sensor's noise, limits and no-return convention."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.sim.sensors import SensorModel
from lidarslam.sim.world import World
from lidarslam.types import LaserScan


def _moved(twist: NDArray[np.float64], t: float) -> SE2:
    """The base's motion over ``t`` seconds at the constant body ``twist`` (vx, vy, omega): an exact arc."""
    th = float(twist[2]) * t
    a, b = (math.sin(th) / th, (1.0 - math.cos(th)) / th) if abs(th) > 1e-9 else (1.0, 0.0)
    vx, vy = float(twist[0]) * t, float(twist[1]) * t
    return SE2(a * vx - b * vy, b * vx + a * vy, th)


def simulate_scan(
    world: World,
    sensor: SensorModel,
    T_world_base: SE2,
    rng: np.random.Generator | None,
    stamp: float = 0.0,
    *,
    odom: SE2 | None = None,
    twist: NDArray[np.float64] | None = None,
    time_increment: float = 0.0,
) -> LaserScan:
    """One scan of ``world`` taken by ``sensor`` on a robot base at ``T_world_base``.

    Ranges are exact distances to the walls plus Gaussian noise of ``sensor.range_sigma`` (none when ``rng``
    is None); beams that hit nothing, land outside ``[range_min, range_max]`` or drop out read
    ``sensor.no_return``. The scan's ``pose`` is the exact ``T_world_base``; ``odom`` is passed through.
    With a ``twist`` (vx, vy, omega of the base in its own frame, m/s and rad/s) and a ``time_increment``
    (s), the robot moves during the sweep: beam i is cast from ``T_world_base @ exp(twist * i * time_increment)``,
    as a spinning scanner takes its beams, and the scan carries that ``time_increment``.
    """
    if twist is not None and time_increment != 0.0:
        xi = np.asarray(twist, dtype=np.float64)
        times = np.arange(sensor.beam_count) * time_increment
        T_world_lasers = [T_world_base @ _moved(xi, float(t)) @ sensor.T_base_laser for t in times]
        origins = np.array([(T.x, T.y) for T in T_world_lasers])
        headings = np.array([T.theta for T in T_world_lasers])
        true_ranges = world.cast_rays(origins, sensor.angles + headings)
    else:
        T_world_laser = T_world_base @ sensor.T_base_laser
        true_ranges = world.cast_rays((T_world_laser.x, T_world_laser.y), sensor.angles + T_world_laser.theta)
    ranges = true_ranges.copy()
    hit = np.isfinite(true_ranges)
    if rng is not None:
        sigma = sensor.range_sigma(np.where(hit, true_ranges, 0.0))
        ranges[hit] += sigma[hit] * rng.standard_normal(int(np.count_nonzero(hit)))
        if sensor.dropout > 0.0:
            hit &= rng.random(ranges.size) >= sensor.dropout
    valid = hit & (ranges >= max(sensor.range_min, 1e-9)) & (ranges <= sensor.range_max)
    ranges[~valid] = sensor.no_return
    return LaserScan(
        ranges=ranges,
        angles=sensor.angles.copy(),
        stamp=float(stamp),
        range_min=sensor.range_min,
        range_max=sensor.range_max,
        odom=odom,
        pose=T_world_base,
        T_base_laser=sensor.T_base_laser,
        time_increment=time_increment,
    )


def noisy_odometry(
    poses: Sequence[SE2],
    rng: np.random.Generator,
    *,
    sigma_xy_per_m: float = 0.02,
    sigma_theta_per_rad: float = 0.05,
    sigma_theta_per_m: float = math.radians(0.5),
) -> list[SE2]:
    """Dead-reckoned odometry poses (same length as ``poses``) drifting from the truth.

    Each true increment ``T_prev_cur`` is corrupted with zero-mean Gaussian noise proportional to its
    length (metres) and rotation (rad), then chained from the first true pose.
    """
    if len(poses) == 0:
        return []
    out = [poses[0]]
    for prev, cur in itertools.pairwise(poses):
        step = prev.between(cur)
        dist = step.translation_norm
        sig_xy = sigma_xy_per_m * dist
        sig_th = sigma_theta_per_rad * abs(step.theta) + sigma_theta_per_m * dist
        noisy = SE2(
            step.x + sig_xy * float(rng.standard_normal()),
            step.y + sig_xy * float(rng.standard_normal()),
            step.theta + sig_th * float(rng.standard_normal()),
        )
        out.append(out[-1] @ noisy)
    return out


def simulate_sequence(
    world: World,
    sensor: SensorModel,
    poses: Sequence[SE2],
    rng: np.random.Generator,
    *,
    with_odometry: bool = True,
) -> list[LaserScan]:
    """Scans along ``poses`` (T_world_base each) at the sensor's rate, with drifting odometry when asked."""
    if len(poses) == 0:
        raise ScanError("simulate_sequence needs at least one pose")
    odoms: Sequence[SE2 | None] = noisy_odometry(poses, rng) if with_odometry else [None] * len(poses)
    dt = 1.0 / sensor.rate_hz
    return [
        simulate_scan(world, sensor, pose, rng, stamp=i * dt, odom=odom)
        for i, (pose, odom) in enumerate(zip(poses, odoms, strict=True))
    ]
