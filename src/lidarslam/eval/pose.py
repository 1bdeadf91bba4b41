"""Pose error of an estimated rigid transform against a reference, and summaries over many matches.

The error of an estimate ``T_est`` against the reference ``T_ref`` (both ``T_ref_cur`` of one scan pair) is
``E = inv(T_ref) @ T_est``: the residual motion left in the current scan's frame. Its translation norm (m)
and the absolute value of its angle (deg) are reported; a match succeeds when both are below the gates
(5 cm and 1 deg by default, the issue's success test).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lidarslam.errors import EvalError
from lidarslam.geometry import SE2

SUCCESS_TRANS_M = 0.05
SUCCESS_ROT_DEG = 1.0


@dataclass(frozen=True)
class PoseError:
    """Residual of one estimate: translation norm (m) and absolute rotation (deg)."""

    trans_m: float
    rot_deg: float

    def is_success(self, *, max_trans_m: float = SUCCESS_TRANS_M, max_rot_deg: float = SUCCESS_ROT_DEG) -> bool:
        """True when the error is below both gates (strictly)."""
        return self.trans_m < max_trans_m and self.rot_deg < max_rot_deg


@dataclass(frozen=True)
class PoseErrorSummary:
    """Statistics of many pose errors; NaN everywhere when ``count`` is 0."""

    count: int
    median_trans_m: float
    p90_trans_m: float
    mean_trans_m: float
    median_rot_deg: float
    p90_rot_deg: float
    success_rate: float


def pose_error(T_est: SE2, T_ref: SE2) -> PoseError:
    """The error of ``T_est`` against ``T_ref`` (the same pair's ``T_ref_cur``)."""
    residual = T_ref.inverse() @ T_est
    return PoseError(trans_m=residual.translation_norm, rot_deg=abs(math.degrees(residual.theta)))


def is_success(
    T_est: SE2, T_ref: SE2, *, max_trans_m: float = SUCCESS_TRANS_M, max_rot_deg: float = SUCCESS_ROT_DEG
) -> bool:
    """True when ``T_est`` is within ``max_trans_m`` metres and ``max_rot_deg`` degrees of ``T_ref``."""
    return pose_error(T_est, T_ref).is_success(max_trans_m=max_trans_m, max_rot_deg=max_rot_deg)


def summarize_pose_errors(
    errors: Sequence[PoseError], *, max_trans_m: float = SUCCESS_TRANS_M, max_rot_deg: float = SUCCESS_ROT_DEG
) -> PoseErrorSummary:
    """Median, 90th percentile and mean of the translation errors, median and p90 of the rotation errors,
    and the fraction of successes. An empty sequence gives ``count=0`` and NaN statistics."""
    if max_trans_m <= 0.0 or max_rot_deg <= 0.0:
        raise EvalError(f"success gates must be positive, got {max_trans_m} m and {max_rot_deg} deg")
    nan = float("nan")
    if len(errors) == 0:
        return PoseErrorSummary(0, nan, nan, nan, nan, nan, nan)
    trans = np.array([e.trans_m for e in errors], dtype=np.float64)
    rot = np.array([e.rot_deg for e in errors], dtype=np.float64)
    if not (np.all(np.isfinite(trans)) and np.all(np.isfinite(rot))):
        raise EvalError("pose errors contain NaN or inf")
    ok = (trans < max_trans_m) & (rot < max_rot_deg)
    return PoseErrorSummary(
        count=int(trans.size),
        median_trans_m=float(np.median(trans)),
        p90_trans_m=float(np.percentile(trans, 90.0)),
        mean_trans_m=float(np.mean(trans)),
        median_rot_deg=float(np.median(rot)),
        p90_rot_deg=float(np.percentile(rot, 90.0)),
        success_rate=float(np.mean(ok)),
    )
