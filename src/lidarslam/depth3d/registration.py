"""Registration back ends behind one interface: align a source cloud onto a prepared target.

* ``small-gicp``: GICP (Segal et al. 2009) of small_gicp (Koide 2024), the default: measured the most
  robust of the fast ones (benchmarks/bench_depth3d.py: no lost frame at 10 Hz, where VGICP loses track).
* ``small-gicp-vgicp``: small_gicp's voxelised GICP with 0.15 m voxels (each source point looks up its own
  voxel only: with 0.06-0.1 m voxels and the sparse 8 cm tracking source it lost half of stray-office-a).
* ``open3d-p2p``: Open3D point-to-point ICP (Besl & McKay 1992), the seed's method.
* ``open3d-p2plane``: Open3D point-to-plane ICP (Chen & Medioni 1991) with a Tukey kernel.

A back end prepares a target once (downsampled cloud, covariances or normals, a KD-tree) and aligns many
sources onto it: ``T_target_source = align(target, source, T_init).T_target_source``. Prepared objects hold
native handles and are never pickled: the mapper rebuilds them from numpy points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError

BACKENDS = ("small-gicp", "small-gicp-vgicp", "open3d-p2p", "open3d-p2plane")


@dataclass(frozen=True)
class RegistrationConfig:
    """backend: one of BACKENDS; distances in metres. The iterations stop once a step moves less than
    ``rotation_epsilon_rad`` and ``translation_epsilon_m`` (0.1 degree and 1 mm: tighter ones tripled the
    iterations on stray-office-a for no gain in ATE); ``num_threads`` for small_gicp (1: on this shared 2-core
    machine a second thread made frames slower, and one thread keeps runs bit-for-bit repeatable)."""

    backend: str = "small-gicp"
    max_correspondence_m: float = 0.1
    max_iterations: int = 30
    num_neighbors: int = 10
    robust_kernel_m: float = 0.05
    vgicp_voxel_m: float = 0.15
    rotation_epsilon_rad: float = 1.7e-3
    translation_epsilon_m: float = 1e-3
    num_threads: int = 1


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """T_target_source (4, 4); fitness: fraction of source points with a correspondence in [0, 1];
    hessian: (6, 6) information of (rotation, translation) or None when the back end gives none;
    cost: the back end's cost at the optimum (small_gicp: the sum of the inliers' squared Mahalanobis residuals,
    halved) or None; inliers: the matched source points (0 when unknown)."""

    T_target_source: NDArray[np.float64]
    fitness: float
    iterations: int
    converged: bool
    backend: str
    hessian: NDArray[np.float64] | None = None
    cost: float | None = None
    inliers: int = 0


@dataclass(frozen=True, eq=False)
class Prepared:
    """A cloud made ready for one back end: points (N, 3) plus the back end's native handles."""

    points: NDArray[np.float64]
    native: Any


class Registration(Protocol):
    name: str

    def prepare(self, points: NDArray[np.float64], *, as_target: bool) -> Prepared: ...

    def preprocess(self, points: NDArray[np.float64], voxel_m: float, *, as_target: bool) -> Prepared: ...

    def align(self, target: Prepared, source: Prepared, T_init: NDArray[np.float64], *,
              max_correspondence_m: float | None = None, max_iterations: int | None = None) -> RegistrationResult: ...


class SmallGicp:
    """small_gicp GICP / VGICP."""

    def __init__(self, config: RegistrationConfig, *, voxelized: bool = False) -> None:
        self.config = config
        self.voxelized = voxelized
        self.name = "small-gicp-vgicp" if voxelized else "small-gicp"

    def prepare(self, points: NDArray[np.float64], *, as_target: bool) -> Prepared:
        """Covariances from the ``num_neighbors`` nearest points (one KD-tree, kept for a target)."""
        import small_gicp

        c = self.config
        cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64))
        tree = small_gicp.KdTree(cloud, num_threads=c.num_threads)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=c.num_neighbors, num_threads=c.num_threads)
        return self._wrap(points, cloud, tree, as_target=as_target)

    def preprocess(self, points: NDArray[np.float64], voxel_m: float, *, as_target: bool) -> Prepared:
        """Voxel averaging and covariances in one native call (small_gicp's ``preprocess_points``).
        Single-threaded on purpose: its threaded voxel grid varies the point count from run to run."""
        import small_gicp

        c = self.config
        cloud, tree = small_gicp.preprocess_points(np.ascontiguousarray(points, dtype=np.float64),
                                                   downsampling_resolution=voxel_m, num_neighbors=c.num_neighbors,
                                                   num_threads=1)
        return self._wrap(np.asarray(cloud.points())[:, :3].copy(), cloud, tree, as_target=as_target)

    def _wrap(self, points: NDArray[np.float64], cloud: Any, tree: Any, *, as_target: bool) -> Prepared:
        import small_gicp

        if not as_target:
            return Prepared(points, (cloud,))
        if self.voxelized:
            vmap = small_gicp.GaussianVoxelMap(self.config.vgicp_voxel_m)
            vmap.insert(cloud)
            return Prepared(points, (cloud, vmap))
        return Prepared(points, (cloud, tree))

    def align(self, target: Prepared, source: Prepared, T_init: NDArray[np.float64], *,
              max_correspondence_m: float | None = None, max_iterations: int | None = None) -> RegistrationResult:
        """``max_correspondence_m`` and ``max_iterations`` override the config's (a wide first pass or a quick
        check reuses the prepared clouds)."""
        import small_gicp

        c = self.config
        init = np.ascontiguousarray(T_init, dtype=np.float64)
        radius = c.max_correspondence_m if max_correspondence_m is None else max_correspondence_m
        kw = dict(
            max_correspondence_distance=radius,
            max_iterations=c.max_iterations if max_iterations is None else max_iterations,
            rotation_epsilon=c.rotation_epsilon_rad,
            translation_epsilon=c.translation_epsilon_m,
            num_threads=c.num_threads,
        )
        if self.voxelized:
            res = small_gicp.align(target.native[1], source.native[0], init, **kw)
        else:
            res = small_gicp.align(
                target.native[0], source.native[0], target.native[1], init, registration_type="GICP", **kw
            )
        n = max(len(source.points), 1)
        return RegistrationResult(
            orthonormalized(res.T_target_source),
            float(res.num_inliers) / n,
            int(res.iterations),
            bool(res.converged),
            self.name,
            np.array(res.H, dtype=np.float64),
            float(res.error),
            int(res.num_inliers),
        )


class Open3dIcp:
    """Open3D ICP, point-to-point (the seed) or point-to-plane with a Tukey kernel."""

    def __init__(self, config: RegistrationConfig, *, point_to_plane: bool, robust: bool = True) -> None:
        self.config = config
        self.point_to_plane = point_to_plane
        self.robust = robust
        self.name = "open3d-p2plane" if point_to_plane else "open3d-p2p"

    def prepare(self, points: NDArray[np.float64], *, as_target: bool) -> Prepared:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        if self.point_to_plane and as_target:
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(self.config.num_neighbors))
        return Prepared(points, cloud)

    def preprocess(self, points: NDArray[np.float64], voxel_m: float, *, as_target: bool) -> Prepared:
        """Voxel averaging (numpy, :func:`lidarslam.depth3d.cloud.voxel_downsample`), then :meth:`prepare`."""
        from lidarslam.depth3d.cloud import voxel_downsample

        return self.prepare(voxel_downsample(points, voxel_m), as_target=as_target)

    def align(self, target: Prepared, source: Prepared, T_init: NDArray[np.float64], *,
              max_correspondence_m: float | None = None, max_iterations: int | None = None) -> RegistrationResult:
        import open3d as o3d

        reg = o3d.pipelines.registration
        c = self.config
        if self.point_to_plane:
            kernel = reg.TukeyLoss(k=c.robust_kernel_m) if self.robust else None
            estimation: Any = (
                reg.TransformationEstimationPointToPlane(kernel)
                if kernel
                else reg.TransformationEstimationPointToPlane()
            )
        else:
            estimation = reg.TransformationEstimationPointToPoint()
        iterations = c.max_iterations if max_iterations is None else max_iterations
        criteria = reg.ICPConvergenceCriteria(max_iteration=iterations)
        res = reg.registration_icp(
            source.native,
            target.native,
            c.max_correspondence_m if max_correspondence_m is None else max_correspondence_m,
            np.asarray(T_init, dtype=np.float64),
            estimation,
            criteria,
        )
        return RegistrationResult(
            orthonormalized(res.transformation), float(res.fitness), iterations, True, self.name, None
        )


def load_backends() -> None:
    """Import the native back ends (small_gicp, Open3D) now, not at the first registration (see
    :func:`lidarslam.posegraph.load_gtsam`: an import stopped halfway by a frame's time budget leaves a native
    module unusable until the process restarts). ImportError when one is not installed."""
    import open3d  # noqa: F401
    import small_gicp  # noqa: F401


def orthonormalized(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """T with its rotation block projected onto SO(3) (solvers drift off it by rounding)."""
    out = np.array(T, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        return out
    U, _, Vt = np.linalg.svd(out[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def make_registration(config: RegistrationConfig) -> Registration:
    """The back end named by ``config.backend``."""
    if config.backend == "small-gicp":
        return SmallGicp(config)
    if config.backend == "small-gicp-vgicp":
        return SmallGicp(config, voxelized=True)
    if config.backend == "open3d-p2p":
        return Open3dIcp(config, point_to_plane=False)
    if config.backend == "open3d-p2plane":
        return Open3dIcp(config, point_to_plane=True)
    raise DepthError(f"unknown registration backend '{config.backend}' (known: {', '.join(BACKENDS)})")


def align(
    target_points: NDArray[np.float64],
    source_points: NDArray[np.float64],
    T_init: NDArray[np.float64] | None = None,
    config: RegistrationConfig | None = None,
) -> RegistrationResult:
    """One call: prepare both clouds (already downsampled, (N, 3) metres) and align source onto target."""
    reg = make_registration(config or RegistrationConfig())
    return reg.align(
        reg.prepare(target_points, as_target=True),
        reg.prepare(source_points, as_target=False),
        np.eye(4) if T_init is None else T_init,
    )
