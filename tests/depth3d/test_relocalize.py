"""Relocalization of depth frames in a saved 3D map (issue 18): found from anywhere, tracked, and in a symmetric
or featureless place "not localized" rather than a confident wrong pose."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidarslam.depth3d.cloud import voxel_downsample
from lidarslam.depth3d.relocalize import LocalizedFrame, RelocalizationMap, Relocalizer
from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import se3_inverse, transform_points_3d
from lidarslam.sim.depth_camera import BoxScene, box_room, look_at, render_depth, synthetic_frames
from lidarslam.types.depth import DepthFrame

SHAPE = (96, 128)
K = np.array([[0.8 * 128, 0.0, 64.0], [0.0, 0.8 * 128, 48.0], [0.0, 0.0, 1.0]])


def _map_of(frames: list[DepthFrame]) -> tuple[np.ndarray, np.ndarray]:
    """The frames' points at their true poses (world frame, 2 cm voxels) and the camera positions."""
    parts = [transform_points_3d(f.T_world_camera, f.points()) for f in frames if f.T_world_camera is not None]
    views = np.array([f.T_world_camera[:3, 3] for f in frames if f.T_world_camera is not None])
    return voxel_downsample(np.vstack(parts), 0.02), views


def _errors(result: LocalizedFrame, truth: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg) of a localized frame against its true pose."""
    assert result.pose is not None
    d = se3_inverse(truth) @ result.pose
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def room() -> tuple[RelocalizationMap, list[DepthFrame]]:
    frames = synthetic_frames(30, shape=SHAPE, noise_m=0.003)
    points, views = _map_of(frames)
    return RelocalizationMap(points, viewpoints=views), frames


def test_frames_are_found_from_an_unknown_start(room: tuple[RelocalizationMap, list[DepthFrame]]) -> None:
    relocalization_map, frames = room
    found = 0
    for k in (3, 14, 26):
        assert frames[k].T_world_camera is not None
        result = Relocalizer(relocalization_map).localize(frames[k].points())  # a fresh one: no history
        if result.pose is None:
            continue
        found += 1
        position_m, rotation_deg = _errors(result, frames[k].T_world_camera)
        assert result.status == "global" and position_m < 0.03 and rotation_deg < 1.5
        assert result.covariance is not None and result.covariance.shape == (6, 6) and result.score > 0.8
    assert found >= 2


def test_a_found_frame_is_then_tracked(room: tuple[RelocalizationMap, list[DepthFrame]]) -> None:
    relocalization_map, frames = room
    localizer = Relocalizer(relocalization_map)
    statuses = []
    for frame in frames[8:20]:
        result = localizer.localize(frame.points())
        statuses.append(result.status)
        if result.pose is not None:
            assert frame.T_world_camera is not None
            position_m, rotation_deg = _errors(result, frame.T_world_camera)
            assert position_m < 0.03 and rotation_deg < 1.5
    first = next(i for i, s in enumerate(statuses) if s == "global")
    assert first <= 2 and statuses[first + 1 :] == ["tracked"] * (len(statuses) - first - 1)


def test_a_given_initial_pose_is_tracked_from(room: tuple[RelocalizationMap, list[DepthFrame]]) -> None:
    relocalization_map, frames = room
    truth = frames[10].T_world_camera
    assert truth is not None
    start = truth.copy()
    start[:3, 3] += (0.05, -0.03, 0.02)
    result = Relocalizer(relocalization_map).localize(frames[10].points(), initial=start)
    assert result.status == "tracked" and _errors(result, truth)[0] < 0.02


def _box_surface(lo: np.ndarray, hi: np.ndarray, step_m: float) -> np.ndarray:
    """Points on the six faces of the box [lo, hi], a grid ``step_m`` apart: a map of the whole room."""
    axes = [np.arange(lo[i], hi[i] + 1e-9, step_m) for i in range(3)]
    faces = []
    for i in range(3):
        j, k = (a for a in range(3) if a != i)
        grid = np.stack(np.meshgrid(axes[j], axes[k], indexing="ij"), axis=-1).reshape(-1, 2)
        for value in (lo[i], hi[i]):
            face = np.empty((len(grid), 3))
            face[:, i], face[:, j], face[:, k] = value, grid[:, 0], grid[:, 1]
            faces.append(face)
    return np.vstack(faces)


def test_a_symmetric_room_is_not_localized_rather_than_wrong() -> None:
    """An empty 4 x 3 m room, mapped whole, looks the same turned half a turn about its centre: a frame fits two
    poses equally well, and "not localized" is the only right answer."""
    walls = box_room().room
    relocalization_map = RelocalizationMap(_box_surface(walls[0], walls[1], 0.03),
                                           viewpoints=walls.mean(axis=0, keepdims=True))  # fmt: skip
    frames = synthetic_frames(30, shape=SHAPE, noise_m=0.003, scene=BoxScene(walls))
    for k in (0, 9, 18):
        result = Relocalizer(relocalization_map).localize(frames[k].points())
        assert result.pose is None and result.status == "not localized", k
        assert result.reason.startswith(("ambiguous", "degenerate")), result.reason


def test_a_featureless_wall_is_not_localized(room: tuple[RelocalizationMap, list[DepthFrame]]) -> None:
    """A camera facing a bare wall sees one plane: its pose along the wall is undetermined (its features are all
    alike: RANSAC finds no pose, or the fit is degenerate)."""
    relocalization_map, _ = room
    T = look_at(np.array([0.0, -0.5, 1.4]), np.array([0.0, -1.5, 1.4]))  # 1 m from the y = -1.5 wall
    depth = render_depth(box_room(), K, T, SHAPE)
    frame = DepthFrame(depth, K, 0.0)
    result = Relocalizer(relocalization_map).localize(frame.points())
    assert result.pose is None and result.status == "not localized" and result.reason


def test_a_map_with_too_few_points_is_an_error() -> None:
    with pytest.raises(DepthError, match="relocalization map"):
        RelocalizationMap(np.zeros((10, 3)))


def test_the_global_step_is_repeatable(room: tuple[RelocalizationMap, list[DepthFrame]]) -> None:
    relocalization_map, frames = room
    first, again = (Relocalizer(relocalization_map).localize(frames[14].points()) for _ in range(2))
    assert first.pose is not None and again.pose is not None and np.array_equal(first.pose, again.pose)
