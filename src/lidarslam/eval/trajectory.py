"""Trajectory error against a reference: ATE after alignment, RPE, end drift.

Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012
(ATE and RPE as the TUM benchmark and evo define them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError, GeometryError
from lidarslam.geometry.align import umeyama
from lidarslam.geometry.se3 import rotation_angle, se3_inverse
from lidarslam.geometry.trajectory import Trajectory

Alignment = Literal["se3", "se2", "sim3", "none"]


@dataclass(frozen=True)
class Association:
    """Indices of poses of two trajectories whose stamps agree within a tolerance."""

    est_index: NDArray[np.int64]
    ref_index: NDArray[np.int64]


@dataclass(frozen=True)
class AteResult:
    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    pairs: int
    alignment: str
    scale: float
    T_ref_est: NDArray[np.float64]
    errors_m: NDArray[np.float64]


@dataclass(frozen=True)
class RpeResult:
    trans_rmse_m: float
    trans_mean_m: float
    rot_rmse_deg: float
    rot_mean_deg: float
    pairs: int
    delta: int


def associate(est: Trajectory, ref: Trajectory, *, max_dt_s: float = 0.02) -> Association:
    """For each estimated pose the reference pose nearest in time, kept when within ``max_dt_s``."""
    if len(est) == 0 or len(ref) == 0:
        raise EvalError("cannot associate an empty trajectory")
    order = np.argsort(ref.stamps)
    ref_sorted = ref.stamps[order]
    pos = np.clip(np.searchsorted(ref_sorted, est.stamps), 1, ref_sorted.size - 1) if ref_sorted.size > 1 else None
    if pos is None:
        nearest = np.zeros(est.stamps.size, dtype=np.int64)
    else:
        left, right = ref_sorted[pos - 1], ref_sorted[pos]
        nearest = np.where(np.abs(est.stamps - left) <= np.abs(est.stamps - right), pos - 1, pos)
    dt = np.abs(ref_sorted[nearest] - est.stamps)
    keep = dt <= max_dt_s
    if not np.any(keep):
        raise EvalError(
            f"no stamps agree within {max_dt_s} s: estimate spans {est.stamps[0]:.3f}–{est.stamps[-1]:.3f} s, "
            f"reference {ref.stamps.min():.3f}–{ref.stamps.max():.3f} s"
        )
    return Association(np.flatnonzero(keep).astype(np.int64), order[nearest[keep]].astype(np.int64))


def align_positions(
    est_xyz: NDArray[np.float64], ref_xyz: NDArray[np.float64], alignment: Alignment
) -> tuple[NDArray[np.float64], float]:
    """4x4 T_ref_est (and scale) minimising the position error after alignment."""
    T = np.eye(4)
    if alignment == "none":
        return T, 1.0
    try:
        if alignment == "se2":
            R2, t2, s = umeyama(est_xyz[:, :2], ref_xyz[:, :2])
            T[:2, :2], T[:2, 3] = R2, t2
            return T, s
        R, t, s = umeyama(est_xyz, ref_xyz, with_scale=alignment == "sim3")
    except GeometryError as err:
        raise EvalError(f"cannot align trajectories: {err}") from err
    T[:3, :3], T[:3, 3] = s * R, t
    return T, s


def ate(
    est: Trajectory, ref: Trajectory, *, alignment: Alignment = "se3", max_dt_s: float = 0.02
) -> AteResult:
    """Absolute trajectory error of the positions after aligning ``est`` onto ``ref``."""
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    minimum = 2 if alignment == "se2" else 3
    if alignment != "none" and assoc.est_index.size < minimum:
        raise EvalError(f"ATE with {alignment} alignment needs at least {minimum} associated poses")
    est_xyz = est.positions[assoc.est_index]
    ref_xyz = ref.positions[assoc.ref_index]
    T, scale = align_positions(est_xyz, ref_xyz, alignment)
    aligned = est_xyz @ T[:3, :3].T + T[:3, 3]
    if alignment == "se2":
        aligned[:, 2] = est_xyz[:, 2]
        errors = np.linalg.norm(aligned[:, :2] - ref_xyz[:, :2], axis=1)
    else:
        errors = np.linalg.norm(aligned - ref_xyz, axis=1)
    return AteResult(
        rmse_m=float(np.sqrt(np.mean(errors**2))),
        mean_m=float(errors.mean()),
        median_m=float(np.median(errors)),
        max_m=float(errors.max()),
        pairs=int(errors.size),
        alignment=alignment,
        scale=scale,
        T_ref_est=T,
        errors_m=errors,
    )


def rpe(est: Trajectory, ref: Trajectory, *, delta: int = 1, max_dt_s: float = 0.02) -> RpeResult:
    """Relative pose error over pose pairs ``delta`` associated poses apart."""
    if delta < 1:
        raise EvalError(f"RPE delta must be at least 1, got {delta}")
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    n = assoc.est_index.size
    if n <= delta:
        raise EvalError(f"RPE with delta {delta} needs more than {delta} associated poses, got {n}")
    E, R = est.poses[assoc.est_index], ref.poses[assoc.ref_index]
    trans, rot = np.empty(n - delta), np.empty(n - delta)
    for i in range(n - delta):
        rel_est = se3_inverse(E[i]) @ E[i + delta]
        rel_ref = se3_inverse(R[i]) @ R[i + delta]
        err = se3_inverse(rel_ref) @ rel_est
        trans[i] = np.linalg.norm(err[:3, 3])
        rot[i] = np.degrees(rotation_angle(err[:3, :3]))
    return RpeResult(
        trans_rmse_m=float(np.sqrt(np.mean(trans**2))),
        trans_mean_m=float(trans.mean()),
        rot_rmse_deg=float(np.sqrt(np.mean(rot**2))),
        rot_mean_deg=float(rot.mean()),
        pairs=int(trans.size),
        delta=delta,
    )


def end_drift_m(est: Trajectory, ref: Trajectory, *, max_dt_s: float = 0.02) -> float:
    """Error of the last associated pose's position after aligning the first poses (no global fit)."""
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    first_e, first_r = est.poses[assoc.est_index[0]], ref.poses[assoc.ref_index[0]]
    last_e, last_r = est.poses[assoc.est_index[-1]], ref.poses[assoc.ref_index[-1]]
    rel_e = se3_inverse(first_e) @ last_e
    rel_r = se3_inverse(first_r) @ last_r
    return float(np.linalg.norm(rel_e[:3, 3] - rel_r[:3, 3]))
