"""Simulated 2D worlds and lidars with exact ground truth, for tests and demos.

Typical use: ``scan = simulate_scan(worlds.office(), sensors.RPLIDAR_A2, worlds.office_path(1)[0], rng)``;
``scan.pose`` is the exact pose of the robot base in the world.
"""

from lidarslam.sim import sensors, worlds
from lidarslam.sim.odometry import degrade_odometry
from lidarslam.sim.sensors import SensorModel
from lidarslam.sim.simulate import noisy_odometry, simulate_scan, simulate_sequence
from lidarslam.sim.world import World, box_segments, polygon_segments

__all__ = [
    "SensorModel",
    "World",
    "box_segments",
    "degrade_odometry",
    "noisy_odometry",
    "polygon_segments",
    "sensors",
    "simulate_scan",
    "simulate_sequence",
    "worlds",
]
