"""Streaming inertial samples into the 3D mapper (``Mapper3D.add_imu``): the same trajectory, to the bit, as the
mapper given every sample up front, and a pickled streaming mapper resumes to the same result."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.errors import DepthError
from lidarslam.sim.depth_camera import sweep_imu as synthetic_imu
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame, ImuSamples


def sweep_imu(frames: list[DepthFrame]) -> ImuSamples:
    """200 Hz samples of the exact sweep from 0.1 s before the first frame to 0.1 s after the last."""
    return synthetic_imu(frames, rate_hz=200.0, before_s=0.1, after_s=0.1, seed=3)


def first_after(imu: ImuSamples, stamp: float) -> float:
    """The stamp of the first sample after ``stamp`` (what a phone waits for before sending the frame)."""
    i = int(np.searchsorted(imu.stamps, stamp, side="right"))
    return float(imu.stamps[min(i, len(imu.stamps) - 1)])


def stream(mapper: Mapper3D, frames: list[DepthFrame], imu: ImuSamples, cut: float = -np.inf) -> float:
    """Feed each frame after the samples since the previous chunk up to the first one after the frame."""
    for f in frames:
        until = first_after(imu, f.stamp)
        mapper.add_imu(imu.chunk(cut, until))
        cut = until
        mapper.add_frame(f)
    return cut


def offline(frames: list[DepthFrame], imu: ImuSamples) -> Mapper3D:
    mapper = Mapper3D(MapperConfig(), imu=imu)
    for f in frames:
        mapper.add_frame(f)
    return mapper


def test_streamed_imu_gives_the_offline_trajectory_bitwise_and_resumes_from_a_pickle() -> None:
    frames = synthetic_frames(24, shape=(48, 64), rate_hz=10.0, noise_m=0.003, seed=4)
    imu = sweep_imu(frames)
    reference = offline(frames, imu).trajectory()
    streamed = Mapper3D(MapperConfig())
    cut = stream(streamed, frames[:11], imu)
    resumed = pickle.loads(pickle.dumps(streamed))
    stream(streamed, frames[11:], imu, cut)
    stream(resumed, frames[11:], imu, cut)
    np.testing.assert_array_equal(streamed.trajectory().poses, reference.poses)
    np.testing.assert_array_equal(resumed.trajectory().poses, reference.poses)
    np.testing.assert_array_equal(streamed.trajectory().stamps, reference.stamps)
    # it held only what later frames read: the samples from the last one before the last frame on
    assert streamed.imu is not None and len(streamed.imu.stamps) < 0.1 * len(imu.stamps)
    # and the prior mattered: without the IMU the sweep comes out otherwise
    blind = Mapper3D(MapperConfig())
    for f in frames:
        blind.add_frame(f)
    assert not np.array_equal(blind.trajectory().poses, reference.poses)


def test_a_frame_sent_without_the_sample_after_it_gets_no_gyro_prior_until_it_arrives() -> None:
    frames = synthetic_frames(6, shape=(48, 64), rate_hz=10.0, seed=1)
    imu = sweep_imu(frames)
    mapper = Mapper3D(MapperConfig())
    mapper.add_imu(imu.chunk(-np.inf, frames[1].stamp))  # up to the frame's stamp only: it cannot be integrated to
    mapper.add_frame(frames[0])
    assert mapper.imu is not None and mapper.imu.rotation_between(frames[0].stamp, frames[1].stamp + 1e-3) is None
    mapper.add_imu(imu.chunk(frames[1].stamp, first_after(imu, frames[1].stamp)))
    assert mapper.imu.rotation_between(frames[0].stamp, frames[1].stamp) is not None


def test_add_imu_drops_a_resent_overlap_and_refuses_another_imu_frame() -> None:
    frames = synthetic_frames(4, shape=(48, 64), rate_hz=10.0, seed=1)
    imu = sweep_imu(frames)
    mapper = Mapper3D(MapperConfig())
    mapper.add_imu(imu.chunk(-np.inf, 0.2))
    mapper.add_imu(imu.chunk(0.1, 0.3))  # 0.1..0.2 again
    assert mapper.imu is not None
    np.testing.assert_array_equal(mapper.imu.stamps, imu.chunk(-np.inf, 0.3).stamps)
    np.testing.assert_array_equal(mapper.imu.gyro, imu.chunk(-np.inf, 0.3).gyro)
    turned = ImuSamples(imu.stamps[-3:], imu.accel[-3:], imu.gyro[-3:], np.diag([1.0, -1.0, -1.0]))
    with pytest.raises(DepthError, match="R_camera_imu"):
        mapper.add_imu(turned)


def test_since_keeps_every_integral_from_its_time_on() -> None:
    frames = synthetic_frames(8, shape=(48, 64), rate_hz=10.0, seed=1)
    imu = sweep_imu(frames)
    t = 0.333
    cut = imu.since(t)
    assert cut.stamps[0] <= t < cut.stamps[1] and len(cut.stamps) < len(imu.stamps)
    for t0, t1 in ((t, 0.5), (0.41, 0.7), (0.5, 0.5 + 1e-4)):
        R_full, R_cut = imu.rotation_between(t0, t1), cut.rotation_between(t0, t1)
        assert R_full is not None and R_cut is not None
        np.testing.assert_array_equal(R_full, R_cut)
        a, b = imu.interval(t0, t1), cut.interval(t0, t1)
        assert a is not None and b is not None
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    assert imu.since(-1.0) is imu


@pytest.mark.realdata
def test_stray_office_streamed_at_10_hz_equals_the_offline_run(shared_data: Path) -> None:
    from lidarslam.io.depth_registry import read_capture

    path = shared_data / "depth" / "stray-office-a"
    if not (path / "imu.csv").is_file():
        pytest.skip(f"{path / 'imu.csv'} is absent")
    cap = read_capture(path).subsampled(10.0)
    assert cap.imu is not None
    frames = [cap.frames[i] for i in range(30)]  # 3 s, the IMU starts 0.1 s after the first frame
    reference = offline(frames, cap.imu)
    streamed = Mapper3D(MapperConfig())
    stream(streamed, frames, cap.imu)
    np.testing.assert_array_equal(streamed.trajectory().poses, reference.trajectory().poses)
    assert streamed.stats() == reference.stats()
