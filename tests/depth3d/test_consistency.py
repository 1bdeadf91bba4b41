"""The depth-reference check: the depth's own optimum started at a reference stays there when the reference is the
truth, and says how far off a stretched or noisy reference is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.consistency import depth_reference_agreement
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.motion import se3_exp
from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.sim.depth_camera import synthetic_frames


@pytest.fixture(scope="module")
def mapped() -> tuple[Mapper3D, np.ndarray]:
    frames = synthetic_frames(40, noise_m=0.002, seed=1)
    cfg = MapperConfig()
    cfg = dataclasses.replace(cfg, keyframes=dataclasses.replace(cfg.keyframes, translation_m=0.03, rotation_deg=3.0))
    mapper = Mapper3D(cfg)
    for f in frames:
        mapper.add_frame(f)
    T0 = se3_inverse(frames[0].T_world_camera)
    truth = {f.index: T0 @ f.T_world_camera for f in frames}
    assert len(mapper.keyframes) >= 5
    return mapper, np.stack([truth[kf.frame_index] for kf in mapper.keyframes])


def test_at_the_truth_the_depth_agrees_and_the_keyframes_stay(mapped: tuple[Mapper3D, np.ndarray]) -> None:
    mapper, truth = mapped
    before = [kf.T_world_camera.copy() for kf in mapper.keyframes]
    got = depth_reference_agreement(mapper.keyframes, truth, mapper._registration(), mapper.config.refine,
                                    min_step_m=0.01)
    assert got.keyframes == len(mapper.keyframes) and got.consecutive_pairs == len(mapper.keyframes) - 1
    assert got.refined_ate_m < 0.003 and got.refined_sim3_ate_m <= got.refined_ate_m + 1e-9
    assert got.consecutive_translation_m < 0.003 and got.consecutive_rotation_deg < 0.2
    assert abs(got.along_step_excess) < 0.02 and got.along_steps >= 5
    assert all(np.array_equal(a, kf.T_world_camera) for a, kf in zip(before, mapper.keyframes, strict=True))


def test_a_reference_walking_5_percent_too_far_reads_as_shorter_depth_steps(
        mapped: tuple[Mapper3D, np.ndarray]) -> None:
    mapper, truth = mapped
    stretched = truth.copy()
    stretched[:, :3, 3] *= 1.05
    got = depth_reference_agreement(mapper.keyframes, stretched, mapper._registration(), mapper.config.refine,
                                    min_step_m=0.01)
    assert got.along_step_excess == pytest.approx(1 / 1.05 - 1, abs=0.012)
    assert got.refined_sim3_ate_m < got.refined_ate_m  # a scale: Sim(3) takes most of it out


def test_a_noisy_reference_shows_in_the_consecutive_pairs(mapped: tuple[Mapper3D, np.ndarray]) -> None:
    mapper, truth = mapped
    rng = np.random.default_rng(3)
    noisy = np.stack([T @ se3_exp(np.concatenate([rng.normal(0, 0.003, 3), rng.normal(0, 0.01, 3)])) for T in truth])
    got = depth_reference_agreement(mapper.keyframes, noisy, mapper._registration(), mapper.config.refine)
    assert got.consecutive_translation_m > 0.005
    with pytest.raises(DepthError, match="one reference pose each"):
        depth_reference_agreement(mapper.keyframes, truth[:2], mapper._registration(), mapper.config.refine)
