"""Reference-free crispness of a point map: how thick its surfaces are about locally fitted planes.

A map built at wrong poses shows the same wall twice (two strands a few centimetres apart) or smeared; a map
built at right poses shows it as thin as the sensor's noise. Without ground truth this is what a user can
check. For neighbourhoods of radius ``radius_m`` around sample points spread over the map (one per
``sample_voxel_m`` voxel), a plane is fitted by principal components; the neighbourhood's *spread* is the
RMS point-to-plane distance (the square root of the covariance's smallest eigenvalue) and its *thickness*
the 5-95 % range of the point-to-plane distances. Their percentiles over the map are the metric: a doubled
wall (strands 7 cm apart, inside the radius) raises the median spread from the noise (a few mm) to about
half the gap. Edges and corners count too, but alike in two maps of one scene, so compare a map against
the map of the same frames at the reference's poses (``lidarslam map3d`` reports both), not across scenes.

Only neighbourhoods that look like surfaces are kept: at least ``min_points`` points and a middle eigenvalue
at least ``min_extent_ratio`` of the largest (not a thin line of points).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import EvalError


@dataclass(frozen=True)
class Crispness:
    """Percentiles over the map's surface neighbourhoods: spread_* (RMS point-to-plane distance) and
    thickness_* (5-95 % range of point-to-plane distances), cm; thick_fraction: share of neighbourhoods whose
    spread exceeds ``thick_cm``; neighbourhoods: how many were scored; points: the map's size."""

    spread_p50_cm: float
    spread_p90_cm: float
    thickness_p50_cm: float
    thickness_p90_cm: float
    thick_fraction: float
    thick_cm: float
    neighbourhoods: int
    points: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def summary(self) -> str:
        return (f"spread p50 {self.spread_p50_cm:.2f} cm, p90 {self.spread_p90_cm:.2f} cm; thickness p50 "
                f"{self.thickness_p50_cm:.2f} cm, p90 {self.thickness_p90_cm:.2f} cm; "
                f"{100 * self.thick_fraction:.1f} % thicker than {self.thick_cm:g} cm "
                f"({self.neighbourhoods} neighbourhoods)")


def sample_centres(points: NDArray[np.float64], voxel_m: float) -> NDArray[np.int64]:
    """Indices of one point per ``voxel_m`` voxel (the first in input order): (M,) int64."""
    ijk = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(ijk, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def plane_residuals(neighbours: NDArray[np.float64], valid: NDArray[np.bool_]) -> tuple[
        NDArray[np.float64], NDArray[np.float64]]:
    """Principal-component plane fits of many neighbourhoods at once.

    neighbours: (M, K, 3) metres; valid: (M, K) which of the K are real (a ball query pads with misses).
    Returns (eigenvalues (M, 3) ascending, m²; signed point-to-plane distances (M, K), m, NaN where invalid).
    """
    w = valid.astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)
    mean = np.einsum("mk,mkd->md", w, np.nan_to_num(neighbours)) / count[:, None]
    centred = np.where(valid[..., None], neighbours - mean[:, None, :], 0.0)
    cov = np.einsum("mki,mkj->mij", centred, centred) / count[:, None, None]
    eigval, eigvec = np.linalg.eigh(cov)
    normal = eigvec[:, :, 0]
    dist = np.einsum("mkd,md->mk", centred, normal)
    return eigval, np.where(valid, dist, np.nan)


def map_crispness(points: NDArray[np.float64], *, radius_m: float = 0.1, sample_voxel_m: float = 0.1,
                  max_neighbours: int = 96, min_points: int = 12, min_extent_ratio: float = 0.1,
                  thick_cm: float = 2.0, max_samples: int = 20000) -> Crispness:
    """The crispness of a map ``points`` (N, 3) metres (see the module docstring).

    Neighbourhoods hold the ``max_neighbours`` nearest points within ``radius_m`` of each sample point; at most
    ``max_samples`` sample points (every n-th, deterministic) bound the cost.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise EvalError(f"map crispness needs an (N, 3) cloud, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < min_points:
        raise EvalError(f"map crispness needs at least {min_points} finite points, got {len(pts)}")
    centres = sample_centres(pts, sample_voxel_m)
    centres = centres[:: max(1, int(np.ceil(len(centres) / max_samples)))]
    k = min(max_neighbours, len(pts))
    dist, idx = cKDTree(pts).query(pts[centres], k=k, distance_upper_bound=radius_m)
    dist, idx = dist.reshape(len(centres), k), idx.reshape(len(centres), k)
    valid = np.isfinite(dist)
    neighbours = pts[np.minimum(idx, len(pts) - 1)]
    eigval, residual = plane_residuals(neighbours, valid)
    eigval = np.maximum(eigval, 0.0)
    surface = (valid.sum(axis=1) >= min_points) & (eigval[:, 1] >= min_extent_ratio * np.maximum(eigval[:, 2], 1e-12))
    if not np.any(surface):
        raise EvalError(f"map crispness: no neighbourhood of {min_points}+ points within {radius_m} m looks like a"
                        " surface")
    spread = 100.0 * np.sqrt(eigval[surface, 0])
    lo, hi = np.nanpercentile(residual[surface], [5, 95], axis=1)
    thickness = 100.0 * (hi - lo)
    return Crispness(
        spread_p50_cm=float(np.percentile(spread, 50)), spread_p90_cm=float(np.percentile(spread, 90)),
        thickness_p50_cm=float(np.percentile(thickness, 50)), thickness_p90_cm=float(np.percentile(thickness, 90)),
        thick_fraction=float(np.mean(spread > thick_cm)), thick_cm=float(thick_cm),
        neighbourhoods=int(surface.sum()), points=len(pts),
    )
