"""Rigid transforms of the plane.

Every transform names its frames: ``T_ref_cur`` maps points from the ``cur``
frame into the ``ref`` frame, so compositions check themselves:
``T_world_cur = T_world_ref @ T_ref_cur``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import GeometryError

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_set = object.__setattr__


def wrap_angle(theta: float) -> float:
    """Angle wrapped into [-pi, pi), radians."""
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angles(theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Vectorised :func:`wrap_angle`."""
    return np.asarray((theta + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class SE2:
    """A rigid transform of the plane: translation (x, y) in metres, rotation theta in radians."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def __post_init__(self) -> None:
        # Built hundreds of thousands of times per run: wrap_angle inlined, floats not converted again.
        x, y, theta = self.x, self.y, self.theta
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
            raise GeometryError(f"SE2 needs finite x, y, theta; got ({x}, {y}, {theta})")
        _set(self, "theta", (float(theta) + _PI) % _TWO_PI - _PI)
        if type(x) is not float:
            _set(self, "x", float(x))
        if type(y) is not float:
            _set(self, "y", float(y))

    @staticmethod
    def identity() -> SE2:
        return SE2(0.0, 0.0, 0.0)

    @staticmethod
    def from_vector(xyt: ArrayLike) -> SE2:
        """From ``[x, y, theta]``."""
        v = np.asarray(xyt, dtype=np.float64).reshape(-1)
        if v.shape != (3,):
            raise GeometryError(f"SE2.from_vector needs 3 values, got shape {v.shape}")
        return SE2(float(v[0]), float(v[1]), float(v[2]))

    @staticmethod
    def from_matrix(T: ArrayLike) -> SE2:
        """From a 3x3 homogeneous matrix."""
        m = np.asarray(T, dtype=np.float64)
        if m.shape != (3, 3):
            raise GeometryError(f"SE2.from_matrix needs a 3x3 matrix, got shape {m.shape}")
        return SE2(float(m[0, 2]), float(m[1, 2]), math.atan2(m[1, 0], m[0, 0]))

    def as_vector(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y, self.theta], dtype=np.float64)

    def as_matrix(self) -> NDArray[np.float64]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]], dtype=np.float64)

    @property
    def rotation(self) -> NDArray[np.float64]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s], [s, c]], dtype=np.float64)

    @property
    def translation(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y], dtype=np.float64)

    def __matmul__(self, other: SE2) -> SE2:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return SE2(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            self.theta + other.theta,
        )

    def inverse(self) -> SE2:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return SE2(-c * self.x - s * self.y, s * self.x - c * self.y, -self.theta)

    def apply(self, points: ArrayLike) -> NDArray[np.float64]:
        """Transform points ``(N, 2)`` metres from the source frame into the target frame."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise GeometryError(f"SE2.apply needs (N, 2) points, got shape {p.shape}")
        c, s = math.cos(self.theta), math.sin(self.theta)
        out = np.empty_like(p)
        out[:, 0] = c * p[:, 0] - s * p[:, 1] + self.x
        out[:, 1] = s * p[:, 0] + c * p[:, 1] + self.y
        return out

    def between(self, other: SE2) -> SE2:
        """``self.inverse() @ other``: the pose of ``other`` seen from ``self``."""
        return self.inverse() @ other

    @property
    def translation_norm(self) -> float:
        return math.hypot(self.x, self.y)
