"""Top view of a 3D map: the points seen from above, coloured by height, with the camera path (and the capture's
own poses when it has them). ``lidarslam map3d --plot`` writes it as ``map_trajectory.png``.

A depth mapper's world frame is its first camera's (OpenCV: x right, y down, z forward), so "above" is not an
axis of the data: it is found from the map. A room is wider than it is tall, so its points spread least along
the vertical, and the camera is held above most of what it sees (floor and furniture outnumber the ceiling).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

MAX_POINTS = 200_000  # drawn; a larger map is subsampled evenly


def top_view_frame(points: NDArray[np.float64], cameras: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 3) rows e1, e2, up: a right-handed frame whose ``up`` is the map's least-spread principal axis,
    pointing from the points' median towards the cameras; e1 the widest horizontal direction.
    points: (N, 3) metres, N >= 3; cameras: (M, 3) camera positions in the same frame (M may be 0)."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(points) // 50_000)], full_matrices=False)
    up = vt[2]
    if len(cameras) and float((np.mean(cameras, axis=0) - np.median(points, axis=0)) @ up) < 0.0:
        up = -up
    e1 = vt[0] - (vt[0] @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.vstack((e1, e2, up))


def plot_map3d_top(path: str | Path, points: NDArray[np.float64], trajectory: Any, *, reference: Any = None,
                   title: str = "") -> NDArray[np.float64]:  # fmt: skip
    """Write the top view as a PNG: points coloured by height above the lowest 1 %, the path in red from a green
    start to a red end, the ``reference`` (a Trajectory, aligned onto the estimate by SE(3) when it overlaps in
    time) dashed black. points: (N, 3) metres; trajectory: a Trajectory of T_world_camera. Returns the frame
    used (:func:`top_view_frame`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cams = np.asarray(trajectory.positions, dtype=np.float64).reshape(-1, 3)
    both = pts if len(pts) >= 3 else np.vstack((pts, cams, np.eye(3)))  # a degenerate map: still a frame
    frame = top_view_frame(both, cams)
    shown = pts[:: max(1, len(pts) // MAX_POINTS)] @ frame.T
    path_xy = cams @ frame.T
    fig, ax = plt.subplots(figsize=(9, 8))
    if len(shown):
        floor = np.percentile(shown[:, 2], 1)
        height = shown[:, 2] - floor
        order = np.argsort(height)  # the highest drawn last: walls and furniture over the floor
        sc = ax.scatter(shown[order, 0], shown[order, 1], c=height[order], s=0.4, cmap="viridis", linewidths=0,
                        vmin=0.0, vmax=max(float(np.percentile(height, 99)), 0.1), rasterized=True)  # fmt: skip
        fig.colorbar(sc, ax=ax, shrink=0.8, label="height above the floor [m]")
    ref_xy = _reference_in_map(reference, trajectory)
    if ref_xy is not None:
        ref_xy = ref_xy @ frame.T
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], "--", color="black", lw=1.0, label="capture's own poses (aligned)")
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="tab:red", lw=1.4, label="camera path")
        ax.plot(*path_xy[0, :2], "o", color="tab:green", ms=7, label="start")
        ax.plot(*path_xy[-1, :2], "s", color="tab:red", ms=6, label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.set_title(title or f"top view: {len(pts)} points, {len(cams)} frames")
    ax.legend(loc="best", fontsize=8, markerscale=1.0)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
    return frame


def _reference_in_map(reference: Any, trajectory: Any) -> NDArray[np.float64] | None:
    """The reference positions in the map's frame (the inverse of ATE's SE(3) alignment), None when they do not
    overlap in time or cannot be aligned."""
    if reference is None or len(reference) < 3 or len(trajectory) < 3:
        return None
    from lidarslam.errors import LidarSlamError
    from lidarslam.eval.trajectory import ate

    try:
        T_ref_est = ate(trajectory, reference, alignment="se3").T_ref_est
    except LidarSlamError:
        return None
    T_est_ref = np.linalg.inv(T_ref_est)
    xyz = np.asarray(reference.positions, dtype=np.float64)
    return np.asarray(xyz @ T_est_ref[:3, :3].T + T_est_ref[:3, 3])
