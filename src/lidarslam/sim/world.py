"""Polygon worlds made of line segments, and exact ray casting against them.

A world is a bag of wall segments ``(M, 2, 2)`` (segment m runs from ``segments[m, 0]`` to
``segments[m, 1]``, metres, world frame). Ray casting intersects every beam with every segment at once
(``N x M`` arrays), which for a few hundred beams and a few hundred walls takes well under a millisecond.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import ScanError

# Beams nearly parallel to a wall never hit it (the intersection is ill-conditioned).
_PARALLEL_EPS = 1e-12
# A hit closer than this to the ray origin is the origin touching a wall, not a return.
_MIN_HIT_M = 1e-9


def _cross(
    ax: NDArray[np.float64], ay: NDArray[np.float64], bx: NDArray[np.float64], by: NDArray[np.float64]
) -> NDArray[np.float64]:
    return np.asarray(ax * by - ay * bx, dtype=np.float64)


def polygon_segments(vertices: ArrayLike, *, closed: bool = True) -> NDArray[np.float64]:
    """Segments ``(E, 2, 2)`` joining consecutive vertices ``(V, 2)``; ``closed`` adds the last-to-first edge."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 2:
        raise ScanError(f"polygon needs (V>=2, 2) vertices, got shape {v.shape}")
    ends = np.roll(v, -1, axis=0) if closed else v[1:]
    starts = v if closed else v[:-1]
    return np.stack((starts, ends), axis=1)


def box_segments(cx: float, cy: float, width: float, height: float, angle: float = 0.0) -> NDArray[np.float64]:
    """The 4 sides ``(4, 2, 2)`` of a ``width x height`` box centred at ``(cx, cy)``, rotated by ``angle`` rad."""
    hw, hh = 0.5 * width, 0.5 * height
    local = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]], dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    corners = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
    return polygon_segments(corners, closed=True)


@dataclass(frozen=True)
class World:
    """A 2D world of wall segments.

    segments: (M, 2, 2) float64, metres; segment m runs from ``segments[m, 0]`` to ``segments[m, 1]``.
    polygon: (E, 2) vertices of the object under study (the trapezoidal platform), or None.
    """

    segments: NDArray[np.float64]
    name: str = "world"
    polygon: NDArray[np.float64] | None = field(default=None)

    def __post_init__(self) -> None:
        seg = np.asarray(self.segments, dtype=np.float64)
        if seg.ndim != 3 or seg.shape[1:] != (2, 2) or seg.shape[0] == 0:
            raise ScanError(f"world {self.name!r} needs (M>=1, 2, 2) segments, got shape {seg.shape}")
        if not np.all(np.isfinite(seg)):
            raise ScanError(f"world {self.name!r} has non-finite segment coordinates")
        object.__setattr__(self, "segments", seg)
        if self.polygon is not None:
            poly = np.asarray(self.polygon, dtype=np.float64)
            if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
                raise ScanError(f"world {self.name!r} polygon needs (E>=3, 2) vertices, got {poly.shape}")
            object.__setattr__(self, "polygon", poly)

    @staticmethod
    def from_parts(parts: Sequence[ArrayLike], *, name: str = "world", polygon: ArrayLike | None = None) -> World:
        """A world from several ``(k, 2, 2)`` segment arrays (walls, boxes, ...)."""
        segs = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2, 2) for p in parts], axis=0)
        poly = None if polygon is None else np.asarray(polygon, dtype=np.float64)
        return World(segments=segs, name=name, polygon=poly)

    @property
    def segment_count(self) -> int:
        return int(self.segments.shape[0])

    @property
    def edge_lengths(self) -> NDArray[np.float64]:
        """True lengths (E,) metres of the polygon's edges, edge i from vertex i to vertex i+1 (cyclic)."""
        if self.polygon is None:
            raise ScanError(f"world {self.name!r} has no measured polygon, so no edge lengths")
        d = np.roll(self.polygon, -1, axis=0) - self.polygon
        return np.asarray(np.hypot(d[:, 0], d[:, 1]), dtype=np.float64)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` metres of all segments."""
        pts = self.segments.reshape(-1, 2)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def cast_rays(self, origin: ArrayLike, directions: ArrayLike) -> NDArray[np.float64]:
        """Distance (N,) metres from ``origin`` (2,), or one origin per beam (N, 2), along each world-frame
        direction angle (N,) rad to the nearest wall; ``inf`` where the beam hits nothing.

        Solves ``o + t d = p + u e`` for every beam d and segment (p, e) with 2D cross products.
        """
        o = np.asarray(origin, dtype=np.float64).reshape(-1, 2)
        ang = np.asarray(directions, dtype=np.float64).reshape(-1)
        dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]  # (N, 1)
        p = self.segments[:, 0, :]
        e = self.segments[:, 1, :] - p
        ex, ey = e[None, :, 0], e[None, :, 1]  # (1, M)
        wx, wy = p[None, :, 0] - o[:, 0:1], p[None, :, 1] - o[:, 1:2]  # origin -> segment start, (1 or N, M)
        denom = _cross(dx, dy, ex, ey)  # (N, M)
        ok = np.abs(denom) > _PARALLEL_EPS
        safe = np.where(ok, denom, 1.0)
        t = _cross(wx, wy, ex, ey) / safe
        u = _cross(wx, wy, dx, dy) / safe
        hit = ok & (t > _MIN_HIT_M) & (u >= 0.0) & (u <= 1.0)
        dist = np.where(hit, t, np.inf)
        return np.asarray(dist.min(axis=1), dtype=np.float64)

    def distance_to_walls(self, points: ArrayLike) -> NDArray[np.float64]:
        """Euclidean distance (N,) metres from each point (N, 2) to the nearest wall segment."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        p = self.segments[:, 0, :][None, :, :]
        e = (self.segments[:, 1, :] - self.segments[:, 0, :])[None, :, :]
        w = q[:, None, :] - p
        ee = np.maximum(np.sum(e * e, axis=2), 1e-300)
        s = np.clip(np.sum(w * e, axis=2) / ee, 0.0, 1.0)
        d = w - s[:, :, None] * e
        return np.asarray(np.sqrt(np.min(np.sum(d * d, axis=2), axis=1)), dtype=np.float64)

    def inside_polygon(self, points: ArrayLike) -> NDArray[np.bool_]:
        """True (N,) where a point (N, 2) lies inside the measured polygon (even-odd rule)."""
        if self.polygon is None:
            raise ScanError(f"world {self.name!r} has no measured polygon")
        q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        v0 = self.polygon
        v1 = np.roll(v0, -1, axis=0)
        qx, qy = q[:, 0:1], q[:, 1:2]
        straddles = (v0[None, :, 1] > qy) != (v1[None, :, 1] > qy)
        dy = np.where(straddles, v1[None, :, 1] - v0[None, :, 1], 1.0)
        x_cross = v0[None, :, 0] + (qy - v0[None, :, 1]) * (v1[None, :, 0] - v0[None, :, 0]) / dy
        crossings = straddles & (qx < x_cross)
        return np.asarray(np.count_nonzero(crossings, axis=1) % 2 == 1)
