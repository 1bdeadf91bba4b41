"""Along a direction the depth does not constrain (a corridor's axis) a frame keeps the prediction's translation:
the hold itself on a known Hessian, and a mapper walking a synthetic corridor whose far end it never sees."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.tracking import hold_degenerate
from lidarslam.geometry.se3 import se3_matrix
from lidarslam.io.depth_registry import read_capture
from lidarslam.sim.depth_camera import BoxScene, look_at, render_depth
from lidarslam.types.depth import DepthFrame


def rotation_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_the_weak_direction_takes_the_prediction_and_the_strong_ones_the_registration() -> None:
    R = rotation_z(30.0)
    weak = np.array([0.0, 0.0, 1.0])  # camera axes: the view axis, as in a corridor seen along its length
    H = np.zeros((6, 6))
    H[:3, :3] = np.eye(3) * 1e6
    H[3:, 3:] = np.diag([1e5, 2e5, 1e2])  # 1e2 < 0.005 * 2e5
    T_pred = se3_matrix(R, np.array([1.0, 2.0, 3.0]))
    T = se3_matrix(R, T_pred[:3, 3] + R @ np.array([0.02, -0.01, -0.3]))  # slid 30 cm along the weak axis
    held = hold_degenerate(T, T_pred, H, 0.005)
    np.testing.assert_allclose(held[:3, :3], R)
    np.testing.assert_allclose(R.T @ (held[:3, 3] - T_pred[:3, 3]), [0.02, -0.01, 0.0], atol=1e-12)
    assert abs(weak @ (R.T @ (held[:3, 3] - T_pred[:3, 3]))) < 1e-12
    # well constrained everywhere, no Hessian, or switched off: the registration as it was
    H[5, 5] = 1e4
    np.testing.assert_array_equal(hold_degenerate(T, T_pred, H, 0.005), T)
    np.testing.assert_array_equal(hold_degenerate(T, T_pred, None, 0.005), T)
    np.testing.assert_array_equal(hold_degenerate(T, T_pred, H, 0.0), T)


def corridor_frames(n: int, *, rate_hz: float = 5.0, speed_m_s: float = 1.0) -> list[DepthFrame]:
    """A walk down a 2 m wide corridor 60 m long at constant speed, looking along it: two pillars by the walls
    near the start show the motion, then its end lies beyond the mapper's 8 m depth range and nothing in view
    fixes the position along the corridor."""
    pillars = np.array([[[-17.5, -1.0, 0.0], [-17.2, -0.8, 2.5]], [[-16.0, 0.8, 0.0], [-15.7, 1.0, 2.5]]])
    scene = BoxScene(np.array([[-30.0, -1.0, 0.0], [30.0, 1.0, 2.5]]), pillars)
    h, w = 96, 128
    K = np.array([[0.8 * w, 0.0, w / 2.0], [0.0, 0.8 * w, h / 2.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    frames = []
    for k in range(n):
        pos = np.array([-20.0 + speed_m_s * k / rate_hz, 0.1 * np.sin(0.3 * k), 1.4])
        T = look_at(pos, pos + np.array([1.0, 0.15 * np.sin(0.2 * k), -0.3]))
        depth = render_depth(scene, K, T, (h, w), noise_m=0.01, rng=rng)
        frames.append(DepthFrame(depth, K, k / rate_hz, k, np.full((h, w), 2, np.uint8), T))
    return frames


def walked_m(mapper: Mapper3D) -> float:
    p = mapper.trajectory().poses[:, :3, 3]
    return float(np.linalg.norm(p[-1] - p[0]))


def test_a_corridor_walk_keeps_its_length() -> None:
    frames = corridor_frames(50)
    truth = float(np.linalg.norm(frames[-1].T_world_camera[:3, 3] - frames[0].T_world_camera[:3, 3]))  # type: ignore[index]
    held = Mapper3D(MapperConfig())
    for f in frames:
        held.add_frame(f)
    assert abs(walked_m(held) - truth) < 0.1 * truth  # measured: 9.08 of 9.80 m
    c = MapperConfig()
    free = Mapper3D(dataclasses.replace(c, tracking=dataclasses.replace(c.tracking, degenerate_ratio=0.0)))
    for f in frames:
        free.add_frame(f)
    assert abs(walked_m(free) - truth) > 3 * abs(walked_m(held) - truth)  # measured: 3.80 m, the failure it fixes


@pytest.mark.realdata
def test_real_corridor_stretch_keeps_the_walked_distance(shared_data: Path) -> None:
    """3dscanner-corridor frames 200-260 (no IMU, 5 Hz, ~1 m/s): the stretch where the registration slid along the
    corridor and the walk came out short of ARKit's."""
    path = shared_data / "depth" / "3dscanner-corridor"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    cap = read_capture(path)
    frames = [cap.frames[k] for k in range(200, 260)]
    ref = np.array([f.T_world_camera[:3, 3] for f in frames])  # type: ignore[index]
    ref_m = float(np.linalg.norm(np.diff(ref, axis=0), axis=1).sum())
    c = MapperConfig()
    walked = {}
    for ratio in (c.tracking.degenerate_ratio, 0.0):
        mapper = Mapper3D(dataclasses.replace(c, tracking=dataclasses.replace(c.tracking, degenerate_ratio=ratio)))
        for f in frames:
            mapper.add_frame(f)
        p = mapper.trajectory().poses[:, :3, 3]
        walked[ratio] = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    held, free = walked[c.tracking.degenerate_ratio], walked[0.0]
    assert abs(held - ref_m) < 0.1 * ref_m, walked
    assert abs(free - ref_m) > abs(held - ref_m), walked
