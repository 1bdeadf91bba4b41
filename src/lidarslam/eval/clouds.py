"""The seed's cloud metrics between two aligned scans, as defined there, and restricted to the overlap.

Kazan's paper reports, between consecutive aligned scans: the mean squared error of nearest-neighbour
distances (cm²), the mean distance (cm) and the Hausdorff distance (m). Taken over all points, they count
surfaces the other scan never saw; the ``overlap_*`` figures use only the pairs closer than
``overlap_radius_m`` (5 cm), which is what alignment quality can change.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import EvalError


@dataclass(frozen=True)
class CloudMetrics:
    """mse_cm2 / mean_cm over source->target nearest neighbours; hausdorff_m symmetric; overlap_* within the radius."""

    mse_cm2: float
    mean_cm: float
    hausdorff_m: float
    overlap_fraction: float
    overlap_mse_cm2: float
    overlap_mean_cm: float
    overlap_rmse_cm: float
    pairs: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def cloud_metrics(source: NDArray[np.float64], target: NDArray[np.float64], *,
                  overlap_radius_m: float = 0.05) -> CloudMetrics:
    """Metrics of ``source`` (N, 3) against ``target`` (M, 3), both metres in one frame."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.ndim != 2 or dst.shape[1] != 3:
        raise EvalError(f"cloud metrics need (N, 3) clouds, got {src.shape} and {dst.shape}")
    if len(src) == 0 or len(dst) == 0:
        raise EvalError(f"cloud metrics need non-empty clouds, got {len(src)} and {len(dst)} points")
    d_st, _ = cKDTree(dst).query(src, k=1)
    d_ts, _ = cKDTree(src).query(dst, k=1)
    near = d_st[d_st <= overlap_radius_m]
    cm = 100.0
    return CloudMetrics(
        mse_cm2=float(np.mean((d_st * cm) ** 2)),
        mean_cm=float(np.mean(d_st) * cm),
        hausdorff_m=float(max(d_st.max(), d_ts.max())),
        overlap_fraction=float(near.size / d_st.size),
        overlap_mse_cm2=float(np.mean((near * cm) ** 2)) if near.size else float("nan"),
        overlap_mean_cm=float(np.mean(near) * cm) if near.size else float("nan"),
        overlap_rmse_cm=float(np.sqrt(np.mean((near * cm) ** 2))) if near.size else float("nan"),
        pairs=int(d_st.size),
    )


def consecutive_cloud_metrics(clouds_world: Sequence[NDArray[np.float64]], *, overlap_radius_m: float = 0.05,
                              max_points: int = 20000) -> CloudMetrics:
    """The seed's figures averaged over consecutive pairs (scan k+1 against scan k), hausdorff the median.

    clouds_world: scans already placed in the world by some poses, each (N_k, 3). ``max_points`` keeps every
    n-th point of a larger scan (deterministic) to bound the cost.
    """
    if len(clouds_world) < 2:
        raise EvalError(f"consecutive cloud metrics need at least 2 scans, got {len(clouds_world)}")

    def thin(p: NDArray[np.float64]) -> NDArray[np.float64]:
        step = max(1, int(np.ceil(len(p) / max_points)))
        return p[::step]

    rows = [cloud_metrics(thin(b), thin(a), overlap_radius_m=overlap_radius_m)
            for a, b in pairwise(clouds_world) if len(a) and len(b)]
    if not rows:
        raise EvalError("no pair of consecutive non-empty scans")

    def mean(name: str) -> float:
        vals = np.array([getattr(r, name) for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if vals.size else float("nan")

    return CloudMetrics(
        mse_cm2=mean("mse_cm2"), mean_cm=mean("mean_cm"),
        hausdorff_m=float(np.median([r.hausdorff_m for r in rows])),
        overlap_fraction=mean("overlap_fraction"), overlap_mse_cm2=mean("overlap_mse_cm2"),
        overlap_mean_cm=mean("overlap_mean_cm"), overlap_rmse_cm=mean("overlap_rmse_cm"),
        pairs=len(rows),
    )
