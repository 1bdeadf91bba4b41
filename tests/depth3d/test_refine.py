"""The final refinement: pair edges between overlapping keyframes pull perturbed keyframes back to the truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.motion import se3_exp
from lidarslam.depth3d.refine import RefineConfig, overlapping_pairs
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.sim.depth_camera import synthetic_frames


def test_overlapping_pairs_join_near_keyframes_and_always_consecutive_ones() -> None:
    poses = np.stack([np.eye(4)] * 4)
    poses[:, 0, 3] = [0.0, 0.5, 1.0, 5.0]
    pairs = overlapping_pairs(poses, RefineConfig(radius_m=0.6, max_neighbours=8))
    assert pairs == [(0, 1), (1, 2), (2, 3)]
    assert (0, 2) in overlapping_pairs(poses, RefineConfig(radius_m=1.2, max_neighbours=8))


def test_refinement_brings_perturbed_keyframes_back() -> None:
    frames = synthetic_frames(40, noise_m=0.002, seed=1)
    cfg = MapperConfig(refine=RefineConfig(when="always", rounds=3))
    cfg = dataclasses.replace(cfg, keyframes=dataclasses.replace(cfg.keyframes, translation_m=0.03, rotation_deg=3.0))
    mapper = Mapper3D(cfg)
    for f in frames:
        mapper.add_frame(f)
    assert len(mapper.keyframes) >= 5
    T0 = se3_inverse(frames[0].T_world_camera)
    truth = {f.index: T0 @ f.T_world_camera for f in frames}
    rng = np.random.default_rng(0)
    for kf in mapper.keyframes[1:]:  # 1-2 cm and ~0.5 degree off each
        kf.T_world_camera = kf.T_world_camera @ se3_exp(np.concatenate([rng.normal(0, 0.008, 3),
                                                                        rng.normal(0, 0.012, 3)]))

    def error_m() -> float:
        return float(np.mean([np.linalg.norm(kf.T_world_camera[:3, 3] - truth[kf.frame_index][:3, 3])
                              for kf in mapper.keyframes[1:]]))

    before = error_m()
    edges = mapper.finish()
    assert edges >= len(mapper.keyframes) - 1 and mapper.refined_edges == edges
    assert error_m() < 0.3 * before
    assert error_m() == pytest.approx(0.0, abs=0.005)


def test_by_default_only_a_run_without_imu_is_refined() -> None:
    from lidarslam.errors import ConfigError
    from lidarslam.sim.depth_camera import sweep_imu

    frames = synthetic_frames(12, noise_m=0.002, seed=1)
    plain, inertial = Mapper3D(MapperConfig()), Mapper3D(MapperConfig(), imu=sweep_imu(frames))
    for f in frames:
        plain.add_frame(f)
        inertial.add_frame(f)
    assert len(plain.keyframes) >= 3 and plain.finish() > 0
    before = [kf.T_world_camera.copy() for kf in inertial.keyframes]
    assert inertial.finish() == 0
    assert all(np.array_equal(a, kf.T_world_camera) for a, kf in zip(before, inertial.keyframes, strict=True))
    with pytest.raises(ConfigError, match=r"refine\.when"):
        MapperConfig(refine=RefineConfig(when="sometimes"))


def test_along_what_a_pair_leaves_free_the_tracking_step_holds() -> None:
    # a corridor along the camera's z: the pair fixes x and y (it says x = 0.1 m), barely z (it says 0.3 m);
    # the tracking's step (held to its prediction there) walked 0.5 m along z
    from lidarslam.depth3d.refine import PairEdge, hold_free_directions, optimize_pairs

    tracked = np.stack([np.eye(4), np.eye(4)])
    tracked[1, :3, 3] = [0.0, 0.0, 0.5]
    T_pair = np.eye(4)
    T_pair[:3, 3] = [0.1, 0.0, 0.3]
    info = np.diag([1e4, 1e4, 1e4, 1e4, 1e4, 1.0])
    edges = hold_free_directions([PairEdge(0, 1, T_pair, info)], tracked, RefineConfig())
    assert len(edges) == 2  # the pair without its free direction, and the tracking's step along it
    assert edges[0].information[5, 5] < 1e-3 and edges[0].information[3, 3] == pytest.approx(1e4)
    poses = optimize_pairs(tracked, edges, cauchy_k=1000.0)
    assert poses[1, :3, 3] == pytest.approx([0.1, 0.0, 0.5], abs=1e-3)
    # well constrained everywhere: nothing is held, the pair alone decides
    full = hold_free_directions([PairEdge(0, 1, T_pair, np.diag([1e4] * 6))], tracked, RefineConfig())
    assert len(full) == 1 and optimize_pairs(tracked, full, cauchy_k=1000.0)[1, :3, 3] == pytest.approx(
        [0.1, 0.0, 0.3], abs=1e-3)
