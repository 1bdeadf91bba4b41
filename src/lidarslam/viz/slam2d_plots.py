"""Figure of a 2D SLAM run: the occupancy grid, the trajectory and the pose graph's loop closures."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.geometry import SE2


def plot_slam2d(
    path: str | Path, grid: Any, poses: Sequence[SE2], keyframes: Sequence[SE2], edges: Sequence[Any]
) -> None:
    """Write a PNG: grid probabilities (grey), trajectory (blue), loop-closure edges (red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probs = grid.probabilities()
    h, w = probs.shape
    x0, y0 = grid.origin
    extent = (x0, x0 + w * grid.resolution_m, y0, y0 + h * grid.resolution_m)
    fig, ax = plt.subplots(figsize=(10, 10 * h / max(w, 1) + 0.5))
    ax.imshow(1.0 - probs, cmap="gray", origin="lower", extent=extent, vmin=0.0, vmax=1.0)
    xy = np.array([[p.x, p.y] for p in poses])
    if len(xy):
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=0.8, label="trajectory")
    loops = [e for e in edges if getattr(e, "kind", "") == "loop"]
    for e in loops:
        a, b = keyframes[e.i], keyframes[e.j]
        ax.plot([a.x, b.x], [a.y, b.y], "-", color="tab:red", lw=0.8)
    ax.set_title(f"{len(poses)} poses, {len(keyframes)} keyframes, {len(loops)} loop closures")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(str(path), dpi=120)
    plt.close(fig)
