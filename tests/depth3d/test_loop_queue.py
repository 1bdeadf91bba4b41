"""Loop closure with a bounded cost per frame: a sweep out and back through the box room closes loops,
at most one candidate verified per frame, the queue bounded, and a mapper pickled while candidates wait
continues to the identical result."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from lidarslam.depth3d.config import LoopConfig, MapperConfig
from lidarslam.depth3d.loop_closure import LoopVerifier
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame

CONFIG = MapperConfig(loop=LoopConfig(min_keyframe_gap=8))


@pytest.fixture(scope="module")
def out_and_back() -> list[DepthFrame]:
    out = synthetic_frames(30, noise_m=0.002, seed=3)
    back = [dataclasses.replace(f, stamp=(len(out) + k) / 30.0, index=len(out) + k) for k, f in enumerate(out[::-1])]
    return out + back


def truth(frames: list[DepthFrame]) -> Trajectory:
    T0 = se3_inverse(frames[0].T_world_camera)
    return Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))


def test_the_return_sweep_closes_loops_one_candidate_a_frame(out_and_back: list[DepthFrame],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    verify = LoopVerifier.verify
    monkeypatch.setattr(LoopVerifier, "verify", lambda self, *a: calls.append(1) or verify(self, *a))
    mapper = Mapper3D(CONFIG)
    per_frame = []
    for f in out_and_back:
        before = len(calls)
        mapper.add_frame(f)
        per_frame.append(len(calls) - before)
        assert len(mapper.loop_queue) <= CONFIG.loop.max_queued
    assert max(per_frame) == 1 and sum(per_frame) >= 2
    assert mapper.stats().loop_closures >= 1
    assert mapper.stats().lost_frames == 0
    assert ate(mapper.trajectory(), truth(out_and_back)).rmse_m < 0.02


def test_a_mapper_pickled_with_queued_candidates_resumes_identically(out_and_back: list[DepthFrame]) -> None:
    straight = Mapper3D(CONFIG)
    for f in out_and_back:
        straight.add_frame(f)
    half = Mapper3D(CONFIG)
    cut = next(i for i, f in enumerate(out_and_back) if half.add_frame(f) is not None and half.loop_queue) + 1
    copy = pickle.loads(pickle.dumps(half))
    assert copy.loop_queue
    for f in out_and_back[cut:]:
        copy.add_frame(f)
    assert copy.stats() == straight.stats()
    np.testing.assert_array_equal(copy.trajectory().poses, straight.trajectory().poses)
