"""The top view's "up": found from a room's points and the camera above its floor, whatever the world frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lidarslam.viz.map3d_plots import top_view_frame


def room(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A 6 x 4 m room 2.5 m high (z up): a dense floor, four walls, a sparse ceiling; cameras at 1.4 m."""
    floor = np.column_stack((rng.uniform(0, 6, 4000), rng.uniform(0, 4, 4000), np.zeros(4000)))
    ceiling = np.column_stack((rng.uniform(0, 6, 500), rng.uniform(0, 4, 500), np.full(500, 2.5)))
    walls = []
    for x0, y0, x1, y1 in ((0, 0, 6, 0), (6, 0, 6, 4), (6, 4, 0, 4), (0, 4, 0, 0)):
        t = rng.uniform(0, 1, 800)
        walls.append(np.column_stack((x0 + t * (x1 - x0), y0 + t * (y1 - y0), rng.uniform(0, 2.5, 800))))
    cams = np.column_stack((np.linspace(1, 5, 30), np.full(30, 2.0), np.full(30, 1.4)))
    return np.vstack((floor, ceiling, *walls)), cams


def test_up_is_the_room_vertical_in_any_world_frame(tmp_path: object) -> None:
    rng = np.random.default_rng(0)
    pts, cams = room(rng)
    for seed in range(5):
        R = Rotation.random(random_state=seed).as_matrix()  # e.g. a first camera's frame, y down
        t = rng.uniform(-3, 3, 3)
        frame = top_view_frame(pts @ R.T + t, cams @ R.T + t)
        np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(frame) > 0  # right-handed: seen from above, not mirrored
        up_in_room = R.T @ frame[2]
        assert up_in_room[2] > 0.99, up_in_room  # +z of the room, towards the cameras
        assert abs(R.T @ frame[0] @ np.array([1.0, 0.0, 0.0])) > 0.95  # the widest direction: the 6 m side


def test_the_plot_is_written(tmp_path: object) -> None:
    from pathlib import Path

    from PIL import Image

    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.viz.map3d_plots import plot_map3d_top

    pts, cams = room(np.random.default_rng(1))
    poses = np.repeat(np.eye(4)[None], len(cams), axis=0)
    poses[:, :3, 3] = cams
    traj = Trajectory(np.arange(len(cams)) / 10.0, poses)
    out = Path(str(tmp_path)) / "top.png"
    plot_map3d_top(out, pts, traj, reference=traj)
    assert Image.open(out).size[0] > 500
