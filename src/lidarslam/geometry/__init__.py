"""SE(2)/SE(3) poses and transforms, and alignment of point sets. Pure numpy."""

from lidarslam.geometry.align import umeyama
from lidarslam.geometry.se2 import SE2, wrap_angle
from lidarslam.geometry.se3 import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    se3_inverse,
    se3_matrix,
    transform_points_3d,
)

__all__ = [
    "SE2",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
    "se3_inverse",
    "se3_matrix",
    "transform_points_3d",
    "umeyama",
    "wrap_angle",
]
