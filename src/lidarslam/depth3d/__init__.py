"""Depth frames (:mod:`lidarslam.types`) to points, registration back ends, the 3D mapper, map and mesh export.

Kept light: importing :mod:`lidarslam.depth3d` loads numpy only; open3d, small_gicp and gtsam are
loaded when the mapper is first used. ``Mapper3D``, ``MapperConfig`` and ``make_mapper`` resolve lazily.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Mapper3D", "MapperConfig", "make_mapper"]


def __getattr__(name: str) -> Any:
    if name in ("Mapper3D", "MapperConfig", "make_mapper"):
        from lidarslam.depth3d import mapper

        return getattr(mapper, name)
    raise AttributeError(f"module 'lidarslam.depth3d' has no attribute {name!r}")
