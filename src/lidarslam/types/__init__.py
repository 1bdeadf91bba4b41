"""The data the rest works on: a 2D laser scan, a depth frame, IMU samples and a depth capture.

The floor below the readers (:mod:`lidarslam.io`), the simulators (:mod:`lidarslam.sim`) and the algorithms;
it imports only :mod:`lidarslam.geometry` and :mod:`lidarslam.errors`.
"""

from lidarslam.types.depth import Capture, DepthFrame, ImuSamples, LazyFrames, ray_directions, scale_intrinsics
from lidarslam.types.scan import LaserScan

__all__ = ["Capture", "DepthFrame", "ImuSamples", "LaserScan", "LazyFrames", "ray_directions", "scale_intrinsics"]
