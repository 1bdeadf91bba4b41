"""The GTSAM side of every pose graph: noise models, the first pose held fixed, the solve, the poses read back.

Three graphs are built with it, each in one visible place: the keyframe graph of 2D SLAM
(:mod:`lidarslam.slam2d.graph`), the 3D keyframe graph (:mod:`lidarslam.depth3d.pose_graph`) and the graph over
every overlapping scan pair (:mod:`lidarslam.experiments.pairgraph`). A graph here is GTSAM's
``NonlinearFactorGraph`` plus its initial ``Values``, keyed by node index 0..N-1; a pose is an :class:`SE2`
(GTSAM's ``Pose2``, tangent order x, y, theta) or a (4, 4) matrix (``Pose3``, tangent order rotation then
translation). Covariances and information matrices are in that tangent order.

How the first pose is held fixed is named by an :class:`Anchor`; the three graphs hold it three ways (a tight
prior, a constrained prior, an equality factor), each kept because their results depend on it to the last bit.
gtsam is imported on first use only, so importing this module costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import LidarSlamError
from lidarslam.geometry import SE2

FloatArray = NDArray[np.float64]
#: a node pose: SE2 for a 2D graph, (4, 4) T_world_node for a 3D one
Pose = SE2 | FloatArray

#: sigmas (x m, y m, theta rad) of the tight prior holding a 2D graph's first pose (Anchor.TIGHT_PRIOR)
TIGHT_PRIOR_SIGMAS_2D = (1e-4, 1e-4, 1e-5)


class Anchor(Enum):
    """How a graph holds its first pose where it is."""

    #: a prior with :data:`TIGHT_PRIOR_SIGMAS_2D` (2D graphs): the pose may move by a fraction of a millimetre
    TIGHT_PRIOR = "tight_prior"
    #: a prior with a constrained (zero-sigma) noise model: the solver treats it as a hard constraint
    CONSTRAINED_PRIOR = "constrained_prior"
    #: a ``NonlinearEquality`` factor: the pose is pinned at its value, not optimised
    EQUALITY = "equality"


@dataclass(frozen=True)
class LevenbergMarquardt:
    """Levenberg-Marquardt settings; None keeps GTSAM's default (100 iterations, tolerances 1e-5)."""

    max_iterations: int | None = None
    relative_error_tol: float | None = None
    absolute_error_tol: float | None = None


def load_gtsam() -> None:
    """Import GTSAM now, not at the first graph (the service's worker calls this before its first frame: an
    import stopped halfway by a frame's time budget leaves GTSAM's native types half registered, and every later
    import in the process fails with "generic_type: type ... is already registered")."""
    import gtsam  # noqa: F401


# -- noise models -----------------------------------------------------------------------------------------------


def gaussian_from_information(information: ArrayLike) -> Any:
    """A Gaussian noise model of the (d, d) information matrix ``information`` (inverse covariance)."""
    import gtsam

    return gtsam.noiseModel.Gaussian.Information(information)


def gaussian_from_covariance(covariance: ArrayLike) -> Any:
    """A Gaussian noise model of the (d, d) covariance ``covariance``."""
    import gtsam

    return gtsam.noiseModel.Gaussian.Covariance(covariance)


def diagonal_sigmas(sigmas: ArrayLike) -> Any:
    """A diagonal noise model of standard deviations ``sigmas`` (d,), in the pose's tangent order."""
    import gtsam

    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


def huber(noise: Any, k: float) -> Any:
    """``noise`` made robust by a Huber kernel of threshold ``k`` (in sigmas): a wrong edge pulls linearly."""
    import gtsam

    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)


def cauchy(noise: Any, k: float) -> Any:
    """``noise`` made robust by a Cauchy kernel of scale ``k`` (in sigmas): a wrong edge's pull fades."""
    import gtsam

    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), noise)


# -- poses and factors ------------------------------------------------------------------------------------------


def to_gtsam(pose: Pose) -> Any:
    """GTSAM's ``Pose2`` of an :class:`SE2`, or ``Pose3`` of a (4, 4) matrix."""
    import gtsam

    if isinstance(pose, SE2):
        return gtsam.Pose2(pose.x, pose.y, pose.theta)
    return gtsam.Pose3(np.asarray(pose, dtype=np.float64))


def between_factor(i: int, j: int, T_i_j: Pose, noise: Any) -> Any:
    """The factor of a measured relative pose ``T_i_j`` (node j in node i's frame) between nodes i and j."""
    import gtsam

    make = gtsam.BetweenFactorPose2 if isinstance(T_i_j, SE2) else gtsam.BetweenFactorPose3
    return make(i, j, to_gtsam(T_i_j), noise)


def prior_factor(key: int, pose: Pose, noise: Any) -> Any:
    """The factor of a prior on node ``key`` at ``pose``."""
    import gtsam

    make = gtsam.PriorFactorPose2 if isinstance(pose, SE2) else gtsam.PriorFactorPose3
    return make(key, to_gtsam(pose), noise)


def anchor_factor(key: int, pose: Pose, anchor: Anchor) -> Any:
    """The factor holding node ``key`` at ``pose`` the way ``anchor`` names."""
    import gtsam

    planar = isinstance(pose, SE2)
    if anchor is Anchor.EQUALITY:
        make = gtsam.NonlinearEqualityPose2 if planar else gtsam.NonlinearEqualityPose3
        return make(key, to_gtsam(pose))
    if anchor is Anchor.CONSTRAINED_PRIOR:
        return prior_factor(key, pose, gtsam.noiseModel.Constrained.All(3 if planar else 6))
    if not planar:
        raise LidarSlamError("a tight prior holds only a 2D graph's pose; a 3D graph needs another anchor")
    return prior_factor(key, pose, diagonal_sigmas(list(TIGHT_PRIOR_SIGMAS_2D)))


# -- the graph --------------------------------------------------------------------------------------------------


class Graph:
    """A GTSAM factor graph over nodes 0..N-1 and their initial poses.

    Built with :meth:`hold`, :meth:`prior`, :meth:`between` (or :meth:`add` for a prebuilt factor), in the order
    the factors should enter (GTSAM's elimination order, hence the last bits of the result, follows it); then
    :meth:`solve` and read the poses back with :func:`poses_2d` or :func:`poses_3d`.
    """

    def __init__(self, initial: Sequence[SE2] | FloatArray) -> None:
        """initial: the nodes' first poses, SE2 (2D) or (N, 4, 4) T_world_node (3D)."""
        import gtsam

        self.initial = initial
        self.factors = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        for k, pose in enumerate(initial):
            self.values.insert(k, to_gtsam(pose))

    def hold(self, key: int, anchor: Anchor) -> None:
        """Hold node ``key`` at its initial pose (see :class:`Anchor`)."""
        self.factors.add(anchor_factor(key, self.initial[key], anchor))

    def prior(self, key: int, noise: Any) -> None:
        """A prior on node ``key`` at its initial pose."""
        self.factors.add(prior_factor(key, self.initial[key], noise))

    def between(self, i: int, j: int, T_i_j: Pose, noise: Any) -> None:
        """A measured relative pose ``T_i_j`` between nodes i and j."""
        self.factors.add(between_factor(i, j, T_i_j, noise))

    def add(self, factor: Any) -> None:
        """A factor built beforehand (e.g. one kept from an earlier solve)."""
        self.factors.add(factor)

    def solve(self, settings: LevenbergMarquardt | None = None) -> Any:
        """GTSAM's ``Values`` after Levenberg-Marquardt from the initial poses (GTSAM's defaults for None).

        Raises GTSAM's RuntimeError when the system cannot be solved (e.g. a node no factor reaches).
        """
        import gtsam

        if settings is None:
            return gtsam.LevenbergMarquardtOptimizer(self.factors, self.values).optimize()
        params = gtsam.LevenbergMarquardtParams()
        if settings.max_iterations is not None:
            params.setMaxIterations(settings.max_iterations)
        if settings.relative_error_tol is not None:
            params.setRelativeErrorTol(settings.relative_error_tol)
        if settings.absolute_error_tol is not None:
            params.setAbsoluteErrorTol(settings.absolute_error_tol)
        return gtsam.LevenbergMarquardtOptimizer(self.factors, self.values, params).optimize()


def poses_2d(result: Any, keys: Sequence[int] | range) -> list[SE2]:
    """The :class:`SE2` of each of ``keys`` in a solved graph's ``Values``."""
    if isinstance(keys, range) and keys.start == 0 and keys.step == 1 and result.size() == len(keys):
        import gtsam

        # every value, in key order, in one call (the poses of a 2D graph are all its values)
        xyt = gtsam.utilities.extractPose2(result)
        if xyt.shape[0] == len(keys):
            return [SE2(x, y, theta) for x, y, theta in xyt.tolist()]
    out = []
    for k in keys:
        p = result.atPose2(k)
        out.append(SE2(p.x(), p.y(), p.theta()))
    return out


def poses_3d(result: Any, keys: Sequence[int] | range) -> FloatArray:
    """(len(keys), 4, 4) the pose of each of ``keys`` in a solved graph's ``Values``."""
    return np.stack([result.atPose3(k).matrix() for k in keys])
