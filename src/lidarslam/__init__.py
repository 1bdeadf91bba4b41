"""lidarslam: turn lidar scans into maps.

A feature-based 2D scan matcher, 2D SLAM with loop closure, a 3D depth mapper,
readers for common recording formats, a mapping service and evaluation tools.
"""

from lidarslam.errors import LidarSlamError

__version__ = "0.1.0"
__all__ = ["LidarSlamError", "__version__"]
