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
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory

Alignment = Literal["se3", "se2", "sim3", "none"]
RpeUnit = Literal["frames", "s", "m"]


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
    """Relative pose error over ``pairs`` pose pairs ``delta`` (``unit``) apart; metres and degrees.

    est_pair_index: (P, 2) indices into ``est`` of the two poses of each pair; trans_errors_m /
    rot_errors_deg: (P,) the error of each pair.
    """

    trans_rmse_m: float
    trans_mean_m: float
    rot_rmse_deg: float
    rot_mean_deg: float
    pairs: int
    delta: float
    unit: RpeUnit
    all_pairs: bool
    trans_median_m: float
    trans_std_m: float
    trans_max_m: float
    rot_median_deg: float
    rot_std_deg: float
    rot_max_deg: float
    est_pair_index: NDArray[np.int64]
    trans_errors_m: NDArray[np.float64]
    rot_errors_deg: NDArray[np.float64]

    def summary(self) -> dict[str, float | int | str | bool]:
        """The statistics as evo_rpe prints them (translation m, rotation deg) and the pairing."""
        return {
            "trans_rmse_m": self.trans_rmse_m,
            "trans_mean_m": self.trans_mean_m,
            "trans_median_m": self.trans_median_m,
            "trans_std_m": self.trans_std_m,
            "trans_max_m": self.trans_max_m,
            "rot_rmse_deg": self.rot_rmse_deg,
            "rot_mean_deg": self.rot_mean_deg,
            "rot_median_deg": self.rot_median_deg,
            "rot_std_deg": self.rot_std_deg,
            "rot_max_deg": self.rot_max_deg,
            "pairs": self.pairs,
            "delta": int(self.delta) if self.unit == "frames" else self.delta,
            "unit": self.unit,
            "all_pairs": self.all_pairs,
        }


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


def rpe(
    est: Trajectory,
    ref: Trajectory,
    *,
    delta: float = 1,
    unit: RpeUnit = "frames",
    all_pairs: bool = False,
    max_dt_s: float = 0.02,
) -> RpeResult:
    """Relative pose error as evo_rpe computes it, translation (m) and rotation angle (deg) at once.

    The poses are associated by stamp first; pairs are then chosen on the associated estimate
    (:func:`rpe_pairs`) and each gives ``E = inv(inv(Q_i) Q_j) inv(P_i) P_j`` (Q reference, P estimate,
    Sturm et al. 2012): its translation norm and its rotation angle. No alignment is needed: E does not
    change when either trajectory is moved rigidly.
    """
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    E, Q = est.poses[assoc.est_index], ref.poses[assoc.ref_index]
    pairs = rpe_pairs(E, est.stamps[assoc.est_index], delta=delta, unit=unit, all_pairs=all_pairs)
    i, j = pairs[:, 0], pairs[:, 1]
    rel_est = _inverse_batch(E[i]) @ E[j]
    rel_ref = _inverse_batch(Q[i]) @ Q[j]
    err = _inverse_batch(rel_ref) @ rel_est
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = np.degrees(_rotation_angles(err[:, :3, :3]))
    return RpeResult(
        trans_rmse_m=float(np.sqrt(np.mean(trans**2))),
        trans_mean_m=float(trans.mean()),
        rot_rmse_deg=float(np.sqrt(np.mean(rot**2))),
        rot_mean_deg=float(rot.mean()),
        pairs=int(trans.size),
        delta=float(delta),
        unit=unit,
        all_pairs=all_pairs,
        trans_median_m=float(np.median(trans)),
        trans_std_m=float(trans.std()),
        trans_max_m=float(trans.max()),
        rot_median_deg=float(np.median(rot)),
        rot_std_deg=float(rot.std()),
        rot_max_deg=float(rot.max()),
        est_pair_index=assoc.est_index[pairs],
        trans_errors_m=trans,
        rot_errors_deg=rot,
    )


def rpe_pairs(
    poses: NDArray[np.float64],
    stamps: NDArray[np.float64],
    *,
    delta: float,
    unit: RpeUnit = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> NDArray[np.int64]:
    """(P, 2) index pairs into ``poses`` (N, 4, 4) / ``stamps`` (N,) seconds, chosen as evo (1.38) chooses them.

    frames: consecutive pairs ``(0, d), (d, 2d), ...``, or with ``all_pairs`` every ``(i, i + d)``.
    m / s: from the first pose on, the travelled path (m) or the elapsed time (s) is accumulated step by
    step and every pose where it reaches ``delta`` ends a segment and starts the next; with ``all_pairs``
    each pose ``i`` is paired with the pose whose amount from ``i`` is nearest ``delta``, kept within
    ``rel_tol * delta``. (evo has no time unit; seconds follow its path rule on the stamps.)
    """
    n = len(poses)
    if unit not in ("frames", "s", "m"):
        raise EvalError(f"RPE unit must be frames, s or m, got {unit!r}")
    if not np.isfinite(delta) or delta <= 0:
        raise EvalError(f"RPE delta must be positive, got {delta} ({unit})")
    if unit == "frames":
        if float(delta) != int(delta):
            raise EvalError(f"RPE delta in frames must be a whole number, got {delta}")
        d = int(delta)
        first = np.arange(0, n - d) if all_pairs else np.arange(0, n, d)[:-1]
        first = first[first + d < n]
        pairs = np.column_stack((first, first + d))
    else:
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) if unit == "m" else np.diff(stamps)
        pairs = _pairs_all(steps, delta, rel_tol * delta) if all_pairs else _pairs_consecutive(steps, delta)
    if len(pairs) == 0:
        raise EvalError(
            f"RPE delta {delta} ({unit}) gives no pose pair among {n} associated poses: try a smaller delta"
        )
    return pairs.astype(np.int64)


def _pairs_consecutive(steps: NDArray[np.float64], delta: float) -> NDArray[np.int64]:
    """Pose 0 and every pose where the amount accumulated since the last one (summed step by step, as
    evo sums it) reaches ``delta``; ``steps`` (N - 1,) between consecutive poses."""
    ids: list[int] = [0]
    current = 0.0
    for i, step in enumerate(steps, start=1):
        current += float(step)
        if current >= delta:
            ids.append(i)
            current = 0.0
    ends = np.array(ids, dtype=np.int64)
    return np.column_stack((ends[:-1], ends[1:])) if ends.size > 1 else np.zeros((0, 2), dtype=np.int64)


def _pairs_all(steps: NDArray[np.float64], delta: float, tol: float) -> NDArray[np.int64]:
    """For each i the j > i whose accumulated amount from i is nearest ``delta`` (the first on ties)."""
    acc = np.concatenate(([0.0], np.cumsum(steps)))
    n = acc.size
    first = np.arange(n - 1)
    target = acc[first] + delta
    hi = np.clip(np.searchsorted(acc, target, side="left"), first + 1, n - 1)
    lo = np.maximum(hi - 1, first + 1)
    lo = np.maximum(np.searchsorted(acc, acc[lo], side="left"), first + 1)  # first pose of a standstill
    j = np.where(np.abs(acc[lo] - target) <= np.abs(acc[hi] - target), lo, hi)
    keep = np.abs(acc[j] - target) <= tol
    return np.column_stack((first[keep], j[keep]))


def _inverse_batch(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverses of rigid transforms (K, 4, 4)."""
    R_t = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.tile(np.eye(4), (len(T), 1, 1))
    out[:, :3, :3] = R_t
    out[:, :3, 3] = -np.einsum("kij,kj->ki", R_t, T[:, :3, 3])
    return out


def _rotation_angles(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles (K,) radians in [0, pi] of rotations (K, 3, 3); atan2 keeps small angles exact."""
    sin_part = 0.5 * np.linalg.norm(
        np.stack((R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]), axis=1), axis=1
    )
    cos_part = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    return np.arctan2(sin_part, cos_part)


def end_drift_m(est: Trajectory, ref: Trajectory, *, max_dt_s: float = 0.02) -> float:
    """Error of the last associated pose's position after aligning the first poses (no global fit)."""
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    first_e, first_r = est.poses[assoc.est_index[0]], ref.poses[assoc.ref_index[0]]
    last_e, last_r = est.poses[assoc.est_index[-1]], ref.poses[assoc.ref_index[-1]]
    rel_e = se3_inverse(first_e) @ last_e
    rel_r = se3_inverse(first_r) @ last_r
    return float(np.linalg.norm(rel_e[:3, 3] - rel_r[:3, 3]))
