"""One 2D scan: LaserScan, segmentation, features and the matchers."""

from lidarslam.scan2d.matcher import match
from lidarslam.scan2d.result import MatchResult
from lidarslam.scan2d.scan import LaserScan

__all__ = ["LaserScan", "MatchResult", "match"]
