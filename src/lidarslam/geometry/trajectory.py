"""A stamped sequence of rigid poses ``T_world_body``, planar or spatial."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import GeometryError
from lidarslam.geometry.se2 import SE2


@dataclass(frozen=True)
class Trajectory:
    """stamps: (N,) seconds, strictly increasing; poses: (N, 4, 4) T_world_body."""

    stamps: NDArray[np.float64]
    poses: NDArray[np.float64]

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] != stamps.size:
            raise GeometryError(
                f"trajectory needs (N,) stamps and (N, 4, 4) poses, got {stamps.shape} and {poses.shape}"
            )
        if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
            raise GeometryError("trajectory has NaN or inf stamps or poses")
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return int(self.stamps.size)

    @staticmethod
    def from_se2(stamps: ArrayLike, poses: Sequence[SE2]) -> Trajectory:
        """Planar poses lifted to z = 0."""
        mats = np.tile(np.eye(4), (len(poses), 1, 1))
        for i, pose in enumerate(poses):
            m = pose.as_matrix()
            mats[i, :2, :2] = m[:2, :2]
            mats[i, :2, 3] = m[:2, 2]
        return Trajectory(np.asarray(stamps, dtype=np.float64), mats)

    def to_se2(self) -> list[SE2]:
        """Planar poses: x, y and the yaw of each pose."""
        return [SE2(float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0]))) for T in self.poses]

    @property
    def positions(self) -> NDArray[np.float64]:
        """(N, 3) metres."""
        return self.poses[:, :3, 3].copy()

    @property
    def is_planar(self) -> bool:
        """True when every pose lies in the z = 0 plane and turns about z only."""
        z_ok = np.allclose(self.poses[:, 2, 3], 0.0, atol=1e-9)
        axis_ok = np.allclose(self.poses[:, 2, :3], [0.0, 0.0, 1.0], atol=1e-9)
        return bool(z_ok and axis_ok)

    def path_length_m(self) -> float:
        steps = np.diff(self.positions, axis=0)
        return float(np.linalg.norm(steps, axis=1).sum()) if len(self) > 1 else 0.0

    def subset(self, index: ArrayLike) -> Trajectory:
        idx = np.asarray(index)
        return Trajectory(self.stamps[idx], self.poses[idx])

    def transformed(self, T_new_world: ArrayLike) -> Trajectory:
        """The same trajectory expressed in another world frame."""
        T = np.asarray(T_new_world, dtype=np.float64)
        return Trajectory(self.stamps, np.einsum("ij,njk->nik", T, self.poses))
