"""A tiny synthetic depth camera: a box room with boxes in it, rendered by exact ray casting.

The room is an axis-aligned box seen from inside; obstacles are axis-aligned boxes seen from outside
(slab method, Kay & Kajiya 1986). Cameras use OpenCV axes (x right, y down, z forward); frames carry
their exact ``T_world_camera``, so a mapper can be scored against ground truth.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import se3_matrix
from lidarslam.types.depth import DepthFrame, ImuSamples


@dataclass(frozen=True)
class BoxScene:
    """room: (2, 3) min/max corners, metres; boxes: (B, 2, 3) obstacle corners."""

    room: NDArray[np.float64]
    boxes: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2, 3)))


def box_room() -> BoxScene:
    """A 4 x 3 x 2.5 m room (z up) with a desk, a cabinet and a pillar, enough to constrain all six axes."""
    room = np.array([[-2.0, -1.5, 0.0], [2.0, 1.5, 2.5]])
    boxes = np.array(
        [
            [[0.8, 0.6, 0.0], [1.6, 1.4, 0.75]],  # desk
            [[-1.9, -1.4, 0.0], [-1.3, -0.6, 1.8]],  # cabinet
            [[1.2, -1.2, 0.0], [1.5, -0.9, 2.5]],  # pillar
            [[-0.6, 1.1, 0.9], [0.2, 1.5, 1.3]],  # shelf on the wall
        ]
    )
    return BoxScene(room, boxes)


def _slabs(
    origin: NDArray[np.float64], dirs: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return t_near, t_far


def render_depth(
    scene: BoxScene,
    K: NDArray[np.float64],
    T_world_camera: NDArray[np.float64],
    shape: tuple[int, int],
    *,
    noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
) -> NDArray[np.float32]:
    """Depth image (H, W) float32 metres (z along the optical axis) of the scene from the camera pose."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs = rays_cam @ T_world_camera[:3, :3].T  # z-depth along each ray is then the ray parameter t
    origin = T_world_camera[:3, 3]
    _, t_exit = _slabs(origin, dirs, scene.room[0], scene.room[1])
    t = t_exit
    for lo, hi in scene.boxes:
        t_near, t_far = _slabs(origin, dirs, lo, hi)
        hit = (t_near <= t_far) & (t_near > 1e-6)
        t = np.where(hit & (t_near < t), t_near, t)
    depth = t.reshape(h, w)
    if noise_m > 0:
        gen = rng or np.random.default_rng(0)
        depth = depth + gen.normal(0.0, noise_m, depth.shape)
    return depth.astype(np.float32)


def look_at(
    position: NDArray[np.float64], target: NDArray[np.float64], up: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """T_world_camera of a camera at ``position`` looking at ``target`` (OpenCV axes, y down)."""
    up_vec = np.array([0.0, 0.0, 1.0]) if up is None else up
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, up_vec)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return se3_matrix(np.column_stack([x, y, z]), position)


def sweep_trajectory(n: int, *, radius_m: float = 0.4, turn_deg: float = 120.0) -> list[NDArray[np.float64]]:
    """n poses walking an arc of the room's centre while the view pans ``turn_deg`` (a smooth hand-held sweep)."""
    poses = []
    for k in range(n):
        s = k / max(n - 1, 1)
        a = np.radians(-turn_deg / 2 + turn_deg * s)
        pos = np.array(
            [
                radius_m * np.cos(2 * np.pi * s * 0.25) - radius_m,
                radius_m * np.sin(2 * np.pi * s * 0.25),
                1.3 + 0.1 * np.sin(2 * np.pi * s),
            ]
        )
        target = pos + np.array([np.cos(a), np.sin(a), -0.25])
        poses.append(look_at(pos, target))
    return poses


def synthetic_frames(
    n: int = 30,
    *,
    shape: tuple[int, int] = (96, 128),
    rate_hz: float = 30.0,
    noise_m: float = 0.0,
    seed: int = 0,
    scene: BoxScene | None = None,
) -> list[DepthFrame]:
    """Frames of a sweep through :func:`box_room` with exact ``T_world_camera``, confidence 2 everywhere."""
    h, w = shape
    K = np.array([[0.8 * w, 0.0, w / 2.0], [0.0, 0.8 * w, h / 2.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(seed)
    world = scene or box_room()
    frames = []
    for k, T in enumerate(sweep_trajectory(n)):
        depth = render_depth(world, K, T, shape, noise_m=noise_m, rng=rng)
        frames.append(DepthFrame(depth, K, k / rate_hz, k, np.full(shape, 2, np.uint8), T))
    return frames


def sweep_imu(
    frames: list[DepthFrame],
    *,
    rate_hz: float = 100.0,
    before_s: float = 0.05,
    after_s: float = 0.05,
    R_camera_imu: NDArray[np.float64] | None = None,
    accel_noise: float = 0.05,
    seed: int = 0,
) -> ImuSamples:
    """IMU samples of a sweep of frames with exact poses, at ``rate_hz`` from ``before_s`` before the first frame
    to ``after_s`` after the last: the gyro reads the exact body rate between consecutive frames (held
    constant over each interval), the accelerometer gravity as CoreMotion reports it at rest (+9.81 along the
    camera's y, which points down) plus Gaussian noise; both in the IMU's axes (``R_camera_imu``, default
    the camera's own)."""
    from scipy.spatial.transform import Rotation

    R = np.eye(3) if R_camera_imu is None else np.asarray(R_camera_imu, dtype=float)
    if any(f.T_world_camera is None for f in frames):
        raise DepthError("sweep_imu needs frames with exact poses (T_world_camera)")
    stamps = np.array([f.stamp for f in frames])
    t = np.arange(stamps[0] - before_s, stamps[-1] + after_s, 1.0 / rate_hz)
    poses = [f.T_world_camera for f in frames if f.T_world_camera is not None]
    steps = [a[:3, :3].T @ b[:3, :3] for a, b in itertools.pairwise(poses)]
    rates = Rotation.from_matrix(np.array(steps)).as_rotvec() / np.diff(stamps)[:, None]
    gyro = rates[np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(rates) - 1)]
    accel = np.tile([0.0, 9.81, 0.0], (len(t), 1)) + np.random.default_rng(seed).normal(0.0, accel_noise, (len(t), 3))
    return ImuSamples(t, accel @ R, gyro @ R, R)
