"""Mapper3D on the synthetic box room: accuracy against the exact trajectory, pickling, determinism."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig, for_backend
from lidarslam.depth3d.mapper import Mapper3D, make_mapper
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame


@pytest.fixture(scope="module")
def frames() -> list[DepthFrame]:
    # 3 degrees of pan a frame: VGICP's basin is narrower than GICP's (it loses track at 5 degrees)
    return synthetic_frames(40, noise_m=0.002, seed=1)


def truth(frames: list[DepthFrame]) -> Trajectory:
    T0 = se3_inverse(frames[0].T_world_camera)
    return Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))


def run(config: MapperConfig, frames: list[DepthFrame]) -> Mapper3D:
    mapper = Mapper3D(config)
    for f in frames:
        mapper.add_frame(f)
    return mapper


@pytest.mark.parametrize("backend", ["small-gicp-vgicp", "small-gicp", "open3d-p2plane"])
def test_tracks_the_synthetic_sweep_within_centimetres(frames: list[DepthFrame], backend: str) -> None:
    mapper = run(for_backend(backend), frames)
    est = mapper.trajectory()
    assert len(est) == len(frames)
    assert ate(est, truth(frames)).rmse_m < 0.02
    assert mapper.stats().lost_frames == 0
    assert mapper.stats().keyframes >= 2


def test_map_points_lie_on_the_room_surfaces(frames: list[DepthFrame]) -> None:
    mapper = run(MapperConfig(), frames[:20])
    pts = mapper.map_points()
    assert len(pts) > 500
    # map frame = first camera frame; room walls are at known world coordinates
    world = pts @ frames[0].T_world_camera[:3, :3].T + frames[0].T_world_camera[:3, 3]
    assert np.all(world.min(axis=0) > np.array([-2.05, -1.55, -0.05]))
    assert np.all(world.max(axis=0) < np.array([2.05, 1.55, 2.55]))


def test_pickled_mapper_continues_to_the_identical_result(frames: list[DepthFrame]) -> None:
    straight = run(MapperConfig(), frames[:20])
    half = run(MapperConfig(), frames[:10])
    copy = pickle.loads(pickle.dumps(half))
    for f in frames[10:20]:
        copy.add_frame(f)
    np.testing.assert_array_equal(copy.trajectory().poses, straight.trajectory().poses)
    np.testing.assert_array_equal(copy.map_points(), straight.map_points())


def test_lost_frames_keep_the_prediction_and_do_not_corrupt_the_map(frames: list[DepthFrame]) -> None:
    mapper = Mapper3D(MapperConfig())
    for f in frames[:10]:
        mapper.add_frame(f)
    blank = DepthFrame(np.zeros_like(frames[10].depth), frames[10].K, frames[10].stamp, 10)
    before = len(mapper.keyframes)
    T = mapper.add_frame(blank)
    assert np.all(np.isfinite(T))
    assert mapper.stats().lost_frames == 1 and mapper.stats().skipped_frames == 1
    assert len(mapper.keyframes) == before
    for f in frames[11:20]:
        mapper.add_frame(f)
    assert ate(mapper.trajectory(), truth(frames[:20])).rmse_m < 0.03


def test_seed_mode_replays_the_papers_pipeline(frames: list[DepthFrame]) -> None:
    mapper = make_mapper(for_backend("seed"))
    for f in frames[:8]:
        mapper.add_frame(f)
    assert len(mapper.trajectory()) == 8
    assert len(mapper.map_points()) > 100
    assert mapper.config.mode == "seed"


def test_mesh_is_fused_from_the_keyframes(frames: list[DepthFrame]) -> None:
    mesh = run(MapperConfig(), frames[:8]).mesh()
    assert len(mesh.triangles) > 100


def test_frames_out_of_order_are_refused(frames: list[DepthFrame]) -> None:
    from lidarslam.errors import DepthError

    mapper = Mapper3D()
    mapper.add_frame(frames[1])
    with pytest.raises(DepthError, match="does not follow"):
        mapper.add_frame(frames[0])


def test_a_view_that_stays_lost_restarts_from_the_prediction_as_a_keyframe(frames: list[DepthFrame]) -> None:
    mapper = Mapper3D(MapperConfig())
    for f in frames[:10]:
        mapper.add_frame(f)
    rng = np.random.default_rng(4)
    before = len(mapper.keyframes)
    limit = mapper.config.tracking.restart_after_lost
    for k in range(limit + 1):  # depth that matches nothing in the map: registration fails every time
        f = frames[10 + k]
        noise = rng.uniform(0.5, 3.0, f.depth.shape).astype(np.float32)
        mapper.add_frame(DepthFrame(noise, f.K, f.stamp, f.index))
    stats = mapper.stats()
    assert stats.lost_frames == limit and stats.restarted_frames == 1
    assert len(mapper.keyframes) == before + 1
    assert np.all(np.isfinite(mapper.trajectory().poses))
