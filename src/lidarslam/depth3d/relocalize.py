"""Relocalization of depth frames in a saved 3D map, from anywhere: global registration, a rival test, tracking.

Not told where the camera is, a frame is registered against the whole map by RANSAC over FPFH feature matches
(Rusu et al. 2009, "Fast Point Feature Histograms"; Open3D's ``registration_ransac_based_on_feature_matching``),
then refined point-to-plane (Chen & Medioni 1991; small_gicp, the map's KD-tree built once) against the map.
The pose counts only when the refined fit is good (inlier share, RMSE), well determined (the point-to-plane
information has no weak direction) and *unrivalled*: RANSAC runs again with the map around the found pose taken
out, and when that second-best hypothesis, refined against the whole map, lands elsewhere and fits nearly as
well (a symmetric room, a repeated corner), the answer is "not localized". A confident wrong pose is the failure
that matters. Then each frame is tracked by point-to-plane ICP from the last pose (a damped constant-velocity
guess is an option, off by default: see ``velocity_damping``); after ``lost_after`` poor fits in a row the
global step runs again. The map is never changed. Deterministic: Open3D's RANSAC is seeded before every run
(``o3d.utility.random.seed``) and the rest is numpy and single-threaded small_gicp.

Shapes: points (N, 3) float64 metres; poses 4x4 ``T_map_camera`` (camera-to-map, OpenCV camera axes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.depth3d.cloud import voxel_downsample
from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import rotation_angle, se3_inverse, transform_points_3d

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RelocalizeConfig:
    """The global step (features, RANSAC, rival test), the refinement and its acceptance, tracking."""

    global_voxel_m: float = 0.05  # both clouds for FPFH and RANSAC
    normal_radius_m: float = 0.1
    feature_radius_m: float = 0.25
    ransac_distance_m: float = 0.075
    ransac_iterations: int = 100_000
    ransac_confidence: float = 0.999
    seed: int = 0
    icp_voxel_m: float = 0.025  # the frame's points for the refinement and tracking (the map is used as given)
    coarse_correspondence_m: float = 0.15  # refinement from a RANSAC pose: a wide pass, then a tight one
    correspondence_m: float = 0.05
    icp_iterations: int = 30
    icp_epsilon: float = 1e-4  # stop once a step moves less than this (rad and m)
    # The share of the last step in the tracking guess (0: the last pose). 7scenes-50 in the reference map, from
    # its first frame: 1 (constant velocity) drifted to 4.6 cm at frame 37 and lost frame 38 (in our map: 18 cm,
    # a false fix), the ICP's error along a weakly constrained direction fed back through the velocity; 0: all
    # 50 tracked, at most 2.2 cm from the truth.
    velocity_damping: float = 0.0
    inlier_m: float = 0.03  # the fit's inliers: frame points with a map point this close
    min_fitness: float = 0.6  # share of the frame's points that are inliers
    max_rmse_m: float = 0.02
    degenerate_ratio: float = 0.02  # weakest over strongest eigenvalue of the translation (or rotation) information
    rival_exclusion_m: float = 0.3  # the rival's search leaves out the map within this of the best pose's points
    rival_distance_m: float = 0.1  # a refined rival this far (or rival_angle_deg) from the best is another place
    rival_angle_deg: float = 5.0
    ambiguity_ratio: float = 0.75  # the rival's fitness over the best one's, at or above which: not localized
    track_min_fitness: float = 0.8
    max_track_correction_m: float = 0.3
    max_track_correction_deg: float = 20.0
    lost_after: int = 2  # consecutive poor tracking fits before the global step runs again
    min_points: int = 200  # frame points after the global voxel filter


@dataclass(frozen=True, eq=False)
class LocalizedFrame:
    """One frame's outcome: ``pose`` T_map_camera (None when not localized), how, and how well.

    status: "global" (found by the global step), "tracked", "lost" (tracking failed, no pose), "not localized".
    score: the fit's inlier share in [0, 1] (0 without a pose); rmse_m: of those inliers.
    covariance: (6, 6) of (rotation rad, translation m), sigma² times the inverse point-to-plane information.
    """

    pose: FloatArray | None
    status: str
    score: float = 0.0
    covariance: FloatArray | None = None
    reason: str = ""
    rmse_m: float = 0.0
    rival_score: float = 0.0  # the global step's best rival elsewhere: its inlier share (0: none found)


@dataclass(frozen=True, eq=False)
class _Fit:
    T: FloatArray
    fitness: float
    rmse_m: float
    covariance: FloatArray | None
    degenerate: bool


class RelocalizationMap:
    """The map made ready once: its points with normals (for ICP) and, voxelized, FPFH features (for RANSAC).

    viewpoints: (K, 3) camera positions of the mapping run (its trajectory), to orient each normal toward the
    nearest one; without them the normals face the map's centroid (a room seen from inside).
    """

    def __init__(self, points: FloatArray, config: RelocalizeConfig | None = None, *,
                 viewpoints: FloatArray | None = None) -> None:  # fmt: skip
        import open3d as o3d

        self.config = cfg = config or RelocalizeConfig()
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < cfg.min_points:
            raise DepthError(f"relocalization map: needs (N, 3) points, at least {cfg.min_points}, got {pts.shape}")
        view = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3) if viewpoints is not None else None
        if view is None or len(view) == 0:
            view = pts.mean(axis=0, keepdims=True)
        self.fine = _with_normals(pts, cfg.normal_radius_m, view)
        self.coarse = _with_normals(voxel_downsample(pts, cfg.global_voxel_m), cfg.normal_radius_m, view)
        self.features = _fpfh(self.coarse, cfg.feature_radius_m)
        self.coarse_points = np.asarray(self.coarse.points)
        self.fine_points = np.asarray(self.fine.points)
        self.fine_normals = np.asarray(self.fine.normals)
        self.target, self.target_tree = _plane_target(self.fine_points, self.fine_normals)
        self.o3d: Any = o3d


@dataclass
class Relocalizer:
    """Localizes depth frames (points in the camera frame) in a :class:`RelocalizationMap`."""

    map: RelocalizationMap
    pose: FloatArray | None = None
    _previous: FloatArray | None = None  # the pose before ``pose``, for the constant-velocity guess
    _poor: int = 0
    _stats: dict[str, int] = field(default_factory=dict)

    @property
    def config(self) -> RelocalizeConfig:
        return self.map.config

    def localize(self, points: FloatArray, initial: FloatArray | None = None) -> LocalizedFrame:
        """The map pose of a frame with ``points`` (N, 3, camera frame); ``initial`` (4x4) skips the global step."""
        cfg = self.config
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        source = voxel_downsample(pts, cfg.icp_voxel_m)
        if initial is not None:
            self.pose, self._previous = np.asarray(initial, dtype=np.float64), None
        if self.pose is not None:
            guess = self._guess()
            fit = self._refine(source, guess, (cfg.coarse_correspondence_m, cfg.correspondence_m))
            if (fit is not None and _small_step(guess, fit.T, cfg) and fit.fitness >= cfg.track_min_fitness
                    and fit.rmse_m <= cfg.max_rmse_m):  # fmt: skip
                self._previous, self.pose, self._poor = self.pose, fit.T, 0
                return _answer(fit, "tracked")
            self._poor += 1
            if self._poor < cfg.lost_after:
                self._previous, self.pose = self.pose, guess
                return LocalizedFrame(None, "lost", reason="a poor tracking fit: the next frame tries from the guess")
            self.pose = self._previous = None
        return self._global(pts, source)

    def _guess(self) -> FloatArray:
        """The tracking guess: the last pose moved on by ``velocity_damping`` of the last step (0, the default, or
        after a reset: the last pose itself)."""
        assert self.pose is not None
        share = self.config.velocity_damping
        if self._previous is None or share == 0.0:
            return self.pose
        step = se3_inverse(self._previous) @ self.pose
        return self.pose @ (step if share == 1.0 else _scaled_step(step, share))

    def _global(self, points: FloatArray, source: FloatArray) -> LocalizedFrame:
        cfg, m = self.config, self.map
        coarse_pts = voxel_downsample(points, cfg.global_voxel_m)
        if len(coarse_pts) < cfg.min_points:
            return LocalizedFrame(None, "not localized", reason=f"too few points ({len(coarse_pts)})")
        coarse = _with_normals(coarse_pts, cfg.normal_radius_m, np.zeros((1, 3)))
        features = _fpfh(coarse, cfg.feature_radius_m)
        best_T = self._ransac_features(coarse, features, m.coarse, m.features, cfg.seed)
        best = self._refine(source, best_T, (cfg.coarse_correspondence_m, cfg.correspondence_m))
        if best is None or best.fitness < cfg.min_fitness or best.rmse_m > cfg.max_rmse_m:
            score = 0.0 if best is None else best.fitness
            return LocalizedFrame(None, "not localized", score, reason=f"no pose fits well (inliers {score:.2f})")
        if best.degenerate:
            return LocalizedFrame(
                None,
                "not localized",
                best.fitness,
                reason="degenerate: the view leaves the pose undetermined along a direction",
            )
        rival_score = self._rival_score(source, coarse, features, best.T)
        if rival_score >= cfg.ambiguity_ratio * best.fitness:
            return LocalizedFrame(None, "not localized", best.fitness, reason=f"ambiguous: another place fits"
                                  f" nearly as well ({rival_score:.2f} against {best.fitness:.2f})",
                                  rival_score=rival_score)  # fmt: skip
        self._previous, self.pose, self._poor = None, best.T, 0
        return _answer(best, "global", rival_score)

    def _ransac_features(self, coarse: Any, features: Any, target: Any, target_features: Any,
                         seed: int) -> FloatArray:  # fmt: skip
        """T_map_camera from RANSAC over the FPFH matches of the frame's and the map's (Open3D, seeded)."""
        cfg, reg = self.config, self.map.o3d.pipelines.registration
        self.map.o3d.utility.random.seed(seed)
        res = reg.registration_ransac_based_on_feature_matching(
            coarse, target, features, target_features, True, cfg.ransac_distance_m,
            reg.TransformationEstimationPointToPoint(False), 3, _checkers(reg, cfg),
            reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence),
        )  # fmt: skip
        return np.asarray(res.transformation, dtype=np.float64)

    def _rival_score(self, source: FloatArray, coarse: Any, features: Any, T_best: FloatArray) -> float:
        """The inlier share of the best hypothesis far from ``T_best`` (0 when none is found)."""
        cfg = self.config
        rival = self._rival(coarse, features, T_best)
        if rival is None:
            return 0.0
        fit = self._refine(source, rival, (2 * cfg.coarse_correspondence_m, cfg.coarse_correspondence_m,
                                           cfg.correspondence_m))  # fmt: skip
        return 0.0 if fit is None or not _far(T_best, fit.T, cfg) else fit.fitness

    def _rival(self, coarse: Any, features: Any, T_best: FloatArray) -> FloatArray | None:
        """The second-best hypothesis: RANSAC over the feature matches again, with the map's points near where
        ``T_best`` puts the frame taken out (another place that looks the same is then the best)."""
        cfg, m = self.config, self.map
        reg = m.o3d.pipelines.registration
        footprint = transform_points_3d(T_best, np.asarray(coarse.points))
        distance, _ = cKDTree(footprint).query(m.coarse_points, k=1, distance_upper_bound=cfg.rival_exclusion_m)
        elsewhere = np.flatnonzero(~np.isfinite(distance))
        if len(elsewhere) < cfg.min_points:
            return None
        target = m.coarse.select_by_index(elsewhere.tolist())
        target_features = reg.Feature()
        target_features.data = np.ascontiguousarray(np.asarray(m.features.data)[:, elsewhere])
        return self._ransac_features(coarse, features, target, target_features, cfg.seed + 1)

    def _refine(self, source: FloatArray, T_init: FloatArray, passes: tuple[float, ...]) -> _Fit | None:
        """Point-to-plane ICP of the frame's points against the map from ``T_init``, one pass per correspondence
        distance; the fit's inliers within ``inlier_m``, their RMSE, covariance and degeneracy."""
        import small_gicp

        cfg, m = self.config, self.map
        if len(source) < cfg.min_points:
            return None
        cloud = small_gicp.PointCloud(np.ascontiguousarray(source, dtype=np.float64))
        T = np.asarray(T_init, dtype=np.float64)
        for distance in passes:
            res = small_gicp.align(m.target, cloud, m.target_tree, T, registration_type="PLANE_ICP",
                                   max_correspondence_distance=distance, max_iterations=cfg.icp_iterations,
                                   rotation_epsilon=cfg.icp_epsilon, translation_epsilon=cfg.icp_epsilon,
                                   num_threads=1)  # fmt: skip
            T = np.asarray(res.T_target_source, dtype=np.float64)
        moved = transform_points_3d(T, source)
        nearest, sq = m.target_tree.batch_nearest_neighbor_search(moved)
        nearest, dist = np.asarray(nearest).reshape(-1), np.sqrt(np.asarray(sq).reshape(-1))
        inliers = (nearest >= 0) & (dist <= cfg.inlier_m)
        if inliers.sum() < 6:
            return None
        covariance, degenerate = _plane_covariance(moved[inliers], m.fine_points[nearest[inliers]],
                                                   m.fine_normals[nearest[inliers]], cfg.degenerate_ratio)  # fmt: skip
        rmse = float(np.sqrt(np.mean(dist[inliers] ** 2)))
        return _Fit(T, float(inliers.mean()), rmse, covariance, degenerate)


def _with_normals(points: FloatArray, radius_m: float, viewpoints: FloatArray) -> Any:
    """An Open3D cloud with normals (neighbours within ``radius_m``) facing the nearest of ``viewpoints``."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
    normals = np.asarray(cloud.normals)
    _, nearest = cKDTree(viewpoints).query(points, k=1)
    toward = viewpoints[np.asarray(nearest)] - points
    flip = np.einsum("ij,ij->i", normals, toward) < 0
    normals[flip] *= -1.0
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _plane_target(points: FloatArray, normals: FloatArray) -> tuple[Any, Any]:
    """small_gicp's target for point-to-plane ICP: the points with these normals and a KD-tree (built once)."""
    import small_gicp

    cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64))
    tree = small_gicp.KdTree(cloud, num_threads=1)
    small_gicp.estimate_normals(cloud, tree, num_neighbors=20, num_threads=1)
    return cloud, tree


def _fpfh(cloud: Any, radius_m: float) -> Any:
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]  # indices: all when left out
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=100)
    )


def _checkers(reg: Any, cfg: RelocalizeConfig) -> list[Any]:
    return [
        reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
        reg.CorrespondenceCheckerBasedOnDistance(cfg.ransac_distance_m),
    ]


def _plane_covariance(points: FloatArray, targets: FloatArray, normals: FloatArray,
                      degenerate_ratio: float) -> tuple[FloatArray | None, bool]:  # fmt: skip
    """Covariance (6, 6) of (rotation, translation) of a point-to-plane fit, sigma² H⁻¹ with H the Gauss-Newton
    information of the matched pairs, and whether a translation or rotation direction is weakly constrained."""
    J = np.hstack([np.cross(points, normals), normals])
    H = J.T @ J
    residual = np.einsum("ij,ij->i", points - targets, normals)
    sigma2 = float(np.mean(residual**2))
    weak = False
    for block in (H[3:, 3:], H[:3, :3]):
        eig = np.linalg.eigvalsh(block)
        weak |= bool(eig[0] < degenerate_ratio * eig[-1])
    try:
        covariance = sigma2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None, True
    return covariance, weak


def _far(a: FloatArray, b: FloatArray, cfg: RelocalizeConfig) -> bool:
    d = se3_inverse(a) @ b
    return bool(np.linalg.norm(d[:3, 3]) > cfg.rival_distance_m or
                np.degrees(rotation_angle(d[:3, :3])) > cfg.rival_angle_deg)  # fmt: skip


def _small_step(guess: FloatArray, fit: FloatArray, cfg: RelocalizeConfig) -> bool:
    d = se3_inverse(guess) @ fit
    return bool(np.linalg.norm(d[:3, 3]) <= cfg.max_track_correction_m and
                np.degrees(rotation_angle(d[:3, :3])) <= cfg.max_track_correction_deg)  # fmt: skip


def _answer(fit: _Fit, status: str, rival_score: float = 0.0) -> LocalizedFrame:
    return LocalizedFrame(fit.T, status, fit.fitness, fit.covariance, "", fit.rmse_m, rival_score)


def _scaled_step(step: FloatArray, share: float) -> FloatArray:
    """The rigid motion ``step`` scaled by ``share`` (rotation vector and translation alike)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(share * Rotation.from_matrix(step[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = share * step[:3, 3]
    return out
