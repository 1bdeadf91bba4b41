"""2D SLAM: scan-to-local-map front end, pose graph with loop closure, occupancy grid."""

from lidarslam.slam2d.config import (
    FrontEndConfig,
    GridConfig,
    KeyframeConfig,
    LoopClosureConfig,
    Slam2DConfig,
)
from lidarslam.slam2d.grid import OccupancyGrid
from lidarslam.slam2d.pipeline import Slam2D

__all__ = [
    "FrontEndConfig",
    "GridConfig",
    "KeyframeConfig",
    "LoopClosureConfig",
    "OccupancyGrid",
    "Slam2D",
    "Slam2DConfig",
]
