"""The mapper's plain records: a keyframe, the run's counts, and the rigidity check of a solver's answer.

Numpy and python only, so a :class:`lidarslam.depth3d.mapper.Mapper3D` holding them pickles (the service's
checkpoint); ``Keyframe`` and ``MapperStats`` stay importable from :mod:`lidarslam.depth3d.mapper`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(eq=False)
class Keyframe:
    """A keyframe: its frame, tracking points (camera frame), map points (camera frame), depth for the TSDF."""

    frame_index: int
    stamp: float
    T_world_camera: NDArray[np.float64]
    points: NDArray[np.float64]
    map_points: NDArray[np.float64]
    depth: NDArray[np.float32]
    K: NDArray[np.float64]
    scale: float = 1.0
    session: int = 0  # which capture made it: 0 the first, 1 the first continuation (Mapper3D.continuing), ...


@dataclass(frozen=True)
class MapperStats:
    frames: int
    keyframes: int
    lost_frames: int
    skipped_frames: int
    relocalized_frames: int
    loop_closures: int
    skipped: tuple[str, ...] = ()
    restarted_frames: int = 0  # lost frames after which tracking went on from the prediction (a new keyframe)



def is_rigid(T: NDArray[np.float64], tol: float = 1e-6) -> bool:
    """A finite 4x4 with an orthonormal, right-handed rotation (a failed solver can return neither)."""
    if not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol * 1e3) and abs(np.linalg.det(R) - 1.0) < tol * 1e3)
