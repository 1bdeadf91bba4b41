"""The relation-based SLAM metric of Kümmerle et al., "On measuring the accuracy of SLAM algorithms" (2009).

A relations file lists ``t1 t2 x y z roll pitch yaw``: the pose at ``t2`` expressed in the frame at ``t1``
(for 2D logs z, roll and pitch are 0). For each relation whose two stamps both match a trajectory
stamp (the nearest within ``max_dt_s``), the error is ``inv(T_rel) · inv(T(t1)) · T(t2)``; the metric is the
mean ± std of the translational (m) and rotational (deg) error magnitudes and of their squares.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Relations:
    """t1, t2: (R,) seconds; poses: the relative poses ``T_t1_t2`` (planar)."""

    t1: FloatArray
    t2: FloatArray
    poses: list[SE2]

    def __len__(self) -> int:
        return int(self.t1.size)


@dataclass(frozen=True)
class RelationsResult:
    """The metric. Errors in metres and degrees; ``*_sq`` are the squared errors (m², deg²).
    ``used_index``: (used,) index into the relations of each error in ``trans_errors_m`` / ``rot_errors_deg``."""

    trans_mean_m: float
    trans_std_m: float
    rot_mean_deg: float
    rot_std_deg: float
    trans_sq_mean_m2: float
    trans_sq_std_m2: float
    rot_sq_mean_deg2: float
    rot_sq_std_deg2: float
    used: int
    missing: int
    trans_errors_m: FloatArray
    rot_errors_deg: FloatArray
    used_index: NDArray[np.int64]

    def summary(self) -> dict[str, float | int]:
        return {
            "trans_mean_m": self.trans_mean_m,
            "trans_std_m": self.trans_std_m,
            "rot_mean_deg": self.rot_mean_deg,
            "rot_std_deg": self.rot_std_deg,
            "trans_sq_mean_m2": self.trans_sq_mean_m2,
            "trans_sq_std_m2": self.trans_sq_std_m2,
            "rot_sq_mean_deg2": self.rot_sq_mean_deg2,
            "rot_sq_std_deg2": self.rot_sq_std_deg2,
            "used": self.used,
            "missing": self.missing,
        }


def read_relations(path: str | Path) -> Relations:
    """Read a Freiburg relations file (``t1 t2 x y z roll pitch yaw`` per line; ``#`` comments)."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise EvalError(f"{p}: cannot read relations: {err}") from err
    t1: list[float] = []
    t2: list[float] = []
    poses: list[SE2] = []
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) != 8:
            raise EvalError(f"{p}:{lineno}: a relation has 8 fields (t1 t2 x y z roll pitch yaw), got {len(fields)}")
        try:
            v = [float(f) for f in fields]
        except ValueError as err:
            raise EvalError(f"{p}:{lineno}: not a number: {err}") from err
        if not all(np.isfinite(v)):
            raise EvalError(f"{p}:{lineno}: relation has NaN or inf")
        t1.append(v[0])
        t2.append(v[1])
        poses.append(SE2(v[2], v[3], v[7]))
    if not poses:
        raise EvalError(f"{p}: no relations in the file")
    return Relations(np.array(t1), np.array(t2), poses)


def _nearest(stamps: FloatArray, queries: FloatArray, max_dt_s: float) -> NDArray[np.int64]:
    """Index of the nearest stamp for each query, -1 when none is within ``max_dt_s``."""
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    pos = np.clip(np.searchsorted(s, queries), 1, max(s.size - 1, 1)) if s.size > 1 else np.zeros(queries.size, int)
    left = np.clip(pos - 1, 0, s.size - 1)
    right = np.clip(pos, 0, s.size - 1)
    pick = np.where(np.abs(s[left] - queries) <= np.abs(s[right] - queries), left, right)
    ok = np.abs(s[pick] - queries) <= max_dt_s
    return np.where(ok, order[pick], -1).astype(np.int64)


def relation_errors(trajectory: Trajectory, relations: Relations, *, max_dt_s: float = 0.01) -> RelationsResult:
    """The Kümmerle relation metric of ``trajectory`` (planar poses) against ``relations``."""
    if len(trajectory) == 0:
        raise EvalError("the trajectory is empty")
    i = _nearest(trajectory.stamps, relations.t1, max_dt_s)
    j = _nearest(trajectory.stamps, relations.t2, max_dt_s)
    ok = (i >= 0) & (j >= 0)
    if not np.any(ok):
        raise EvalError(
            f"none of the {len(relations)} relations matches the trajectory's stamps within {max_dt_s} s "
            f"(trajectory spans {trajectory.stamps[0]:.3f}..{trajectory.stamps[-1]:.3f} s, relations "
            f"{relations.t1.min():.3f}..{relations.t2.max():.3f} s)"
        )
    poses = trajectory.to_se2()
    trans: list[float] = []
    rot: list[float] = []
    for k in np.flatnonzero(ok):
        err = relations.poses[k].inverse() @ poses[i[k]].between(poses[j[k]])
        trans.append(err.translation_norm)
        rot.append(abs(np.degrees(err.theta)))
    t = np.array(trans)
    r = np.array(rot)
    return RelationsResult(
        trans_mean_m=float(t.mean()),
        trans_std_m=float(t.std()),
        rot_mean_deg=float(r.mean()),
        rot_std_deg=float(r.std()),
        trans_sq_mean_m2=float((t**2).mean()),
        trans_sq_std_m2=float((t**2).std()),
        rot_sq_mean_deg2=float((r**2).mean()),
        rot_sq_std_deg2=float((r**2).std()),
        used=int(t.size),
        missing=int(len(relations) - t.size),
        trans_errors_m=t,
        rot_errors_deg=r,
        used_index=np.flatnonzero(ok).astype(np.int64),
    )
