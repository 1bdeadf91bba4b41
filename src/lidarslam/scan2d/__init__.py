"""2D scan matching: segmentation, features and the matchers (the scan itself is :class:`lidarslam.types.LaserScan`)."""

from lidarslam.scan2d.matcher import match
from lidarslam.scan2d.result import MatchResult

__all__ = ["MatchResult", "match"]
