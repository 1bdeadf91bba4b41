"""The map a localizer is tested in: scans drawn at their true poses."""

from __future__ import annotations

import numpy as np

from lidarslam.slam2d.localmap import PointMap, estimate_normals, scan_points
from lidarslam.types import LaserScan


def true_pose_map(scans: list[LaserScan]) -> tuple[PointMap, np.ndarray]:
    """(the map's points with normals, every return), world frame, of ``scans`` at their true poses."""
    parts, returns = [], []
    for s in scans:
        pts = scan_points(s, 0.05, 30.0)
        normals, ok = estimate_normals(pts, 3)
        parts.append((s.pose, pts[ok], normals[ok]))
        returns.append(s.pose.apply(pts))
    return PointMap.merge(parts, 0.05), np.vstack(returns)
