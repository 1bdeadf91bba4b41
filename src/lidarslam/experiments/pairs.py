"""Benchmark pairs: the reference pose between two scans of a log, the perturbed initial guesses, the methods run."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from lidarslam.errors import EvalError
from lidarslam.geometry import SE2
from lidarslam.types.scan import LaserScan

#: What the reference poses are: exact (simulation), SLAM-corrected (radish logs), the relations of the
#: Freiburg SLAM benchmark (Kümmerle et al. 2009; explicit pairs), odometry only, or nothing at all (a log
#: without poses: the guess is the identity plus the offset).
ReferenceKind = Literal["ground_truth", "corrected", "relations", "odometry", "none"]



#: The kinds good enough to score pose errors against.
POSE_REFERENCES: tuple[str, ...] = ("ground_truth", "corrected", "relations")



#: An explicit benchmark pair: (ref index, cur index, reference T_ref_cur between the two lasers).
ReferencePair = tuple[int, int, SE2]



METHODS: tuple[str, ...] = ("features", "icp", "plicp", "csm")



def laser_pose(scan: LaserScan, reference: ReferenceKind, index: int) -> SE2:
    """The world pose of the scan's laser under the chosen reference: ``scan.pose`` for ground truth and
    corrected logs; for odometry ``scan.odom``, or the log's own ``pose`` when it has no separate odometry;
    the identity for ``none`` (consecutive scans of a log without poses are taken to be close)."""
    if reference == "none":
        return SE2.identity()
    base = (scan.odom if scan.odom is not None else scan.pose) if reference == "odometry" else scan.pose
    if base is None:
        what = "odometry" if reference == "odometry" else "reference pose"
        raise EvalError(f"scan {index} has no {what}; cannot benchmark against the {reference} reference")
    return base @ scan.T_base_laser



def reference_relative(scans: Sequence[LaserScan], i: int, j: int, reference: ReferenceKind) -> SE2:
    """``T_ref_cur`` of scans i and j: inv(pose_i @ T_base_laser) @ (pose_j @ T_base_laser)."""
    return laser_pose(scans[i], reference, i).inverse() @ laser_pose(scans[j], reference, j)



def perturbed(T: SE2, rng: np.random.Generator, noise_xy_m: float, noise_theta_deg: float) -> SE2:
    """``T`` plus a uniform offset of up to +-noise_xy_m per axis and +-noise_theta_deg (applied in T's frame)."""
    dx, dy = rng.uniform(-noise_xy_m, noise_xy_m, 2) if noise_xy_m > 0 else (0.0, 0.0)
    dth = math.radians(float(rng.uniform(-noise_theta_deg, noise_theta_deg))) if noise_theta_deg > 0 else 0.0
    return T @ SE2(float(dx), float(dy), dth)
