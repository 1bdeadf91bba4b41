"""ImuSamples.accel_sign: a source's declared accelerometer convention, which the mapper follows."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.errors import DepthError
from lidarslam.sim.depth_camera import sweep_imu, synthetic_frames
from lidarslam.types.depth import ImuSamples


def _samples(sign: float | None) -> ImuSamples:
    t = np.linspace(0.0, 1.0, 11)
    return ImuSamples(t, np.tile([0.0, 9.81, 0.0], (11, 1)), np.zeros((11, 3)), np.eye(3), sign)


def test_the_sign_is_checked_and_kept_by_every_slice() -> None:
    with pytest.raises(DepthError, match="accel_sign"):
        _samples(2.0)
    imu = _samples(1.0)
    assert imu.chunk(0.2, 0.6).accel_sign == 1.0 and imu.since(0.5).accel_sign == 1.0
    assert imu.chunk(0.0, 0.5).appended(imu.chunk(0.5, 1.0)).accel_sign == 1.0
    with pytest.raises(DepthError, match="accel_sign"):
        imu.appended(_samples(-1.0))


def _run(frames: list, imu: ImuSamples, config: MapperConfig) -> np.ndarray:
    mapper = Mapper3D(config, imu=imu)
    for f in frames:
        mapper.add_frame(f)
    return mapper.trajectory().poses


def test_the_mapper_follows_the_declared_sign_over_its_config() -> None:
    frames = synthetic_frames(20, rate_hz=10.0, noise_m=0.002, seed=1)  # 10 Hz: the accelerometer prior acts
    core_motion = sweep_imu(frames)  # CoreMotion's convention, undeclared: motion.accel_sign = -1 applies
    ros = dataclasses.replace(core_motion, accel=-core_motion.accel, accel_sign=1.0)  # the same force as REP 145
    config = MapperConfig()
    reference = _run(frames, core_motion, config)
    np.testing.assert_array_equal(_run(frames, ros, config), reference)
    flipped = dataclasses.replace(config, motion=dataclasses.replace(config.motion, accel_sign=1.0))
    np.testing.assert_array_equal(_run(frames, ros, flipped), reference)  # the declaration wins
    undeclared = dataclasses.replace(ros, accel_sign=None)  # read with the config's -1: gravity upside down
    assert not np.array_equal(_run(frames, undeclared, config), reference)
