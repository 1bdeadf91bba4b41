"""What point-to-point ICP and PL-ICP share: the gate-shrinking loop, trimming, and the two ways a match ends.

Private to :mod:`lidarslam.scan2d`. Both matchers associate the current points within a correspondence gate,
update the pose, and shrink the gate once the alignment has settled at it (so that a slowly converging
rotation is not frozen by excluding the points that drive it); the match has converged when the update is
below tolerance at the smallest gate. It ends either with too few correspondences (a degenerate result with a
huge covariance) or with the covariance of the final association, inflated along a direction the point-to-line
rows leave unconstrained.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.scan2d._pointops import covariance_from_information, inflate_along, is_degenerate
from lidarslam.scan2d.result import MatchResult

State = TypeVar("State")


class GatedConfig(Protocol):
    """The settings of the gate-shrinking loop and of the ending (both :class:`IcpConfig` and
    :class:`PlIcpConfig` have them)."""

    @property
    def max_iterations(self) -> int: ...
    @property
    def max_correspondence_m(self) -> float: ...
    @property
    def min_correspondence_m(self) -> float: ...
    @property
    def gate_decay(self) -> float: ...
    @property
    def tolerance_m(self) -> float: ...
    @property
    def tolerance_rad(self) -> float: ...
    @property
    def stage_tolerance_m(self) -> float: ...
    @property
    def stage_tolerance_rad(self) -> float: ...
    @property
    def degenerate_fraction(self) -> float: ...
    @property
    def degenerate_variance(self) -> float: ...


@dataclass(frozen=True)
class GatedRun(Generic[State]):
    """Where the loop stopped: the last state, the gate then, the iterations run and whether it converged."""

    state: State
    gate: float
    iterations: int
    converged: bool


#: one update at a gate: the new state, the step's translation (m) and rotation (rad) sizes; None when too few
#: correspondences remain
Update = Callable[[State, float], tuple[State, float, float] | None]


def iterate_with_shrinking_gate(config: GatedConfig, state: State, update: Update[State]) -> GatedRun[State]:
    """Run ``update`` from ``state`` and the largest gate until it converges at the smallest gate, runs out of
    correspondences or of iterations (see the module docstring)."""
    cfg = config
    gate = cfg.max_correspondence_m
    converged = False
    iterations = 0
    for iteration in range(1, cfg.max_iterations + 1):
        iterations = iteration
        stepped = update(state, gate)
        if stepped is None:
            break
        state, d_t, d_r = stepped
        if gate <= cfg.min_correspondence_m and d_t < cfg.tolerance_m and d_r < cfg.tolerance_rad:
            converged = True
            break
        if d_t < cfg.stage_tolerance_m and d_r < cfg.stage_tolerance_rad:
            gate = max(cfg.min_correspondence_m, gate * cfg.gate_decay)
    return GatedRun(state, gate, iterations, converged)


def trim_best(distances: NDArray[np.float64], fraction: float, minimum: int) -> NDArray[np.bool_]:
    """Mask of the ``fraction`` smallest distances (at least ``minimum`` of them, ties kept)."""
    n = distances.size
    keep = min(n, max(minimum, math.ceil(fraction * n)))
    if keep >= n:
        return np.ones(n, dtype=bool)
    threshold = np.partition(distances, keep - 1)[keep - 1]
    return np.asarray(distances <= threshold)


def too_few_correspondences(T: SE2, iterations: int, method: str, *, score: float, matches: int) -> MatchResult:
    """The result of a match left with too few correspondences: degenerate, not converged, covariance 1e6."""
    return MatchResult(
        T_ref_cur=T,
        covariance=np.diag([1e6, 1e6, 1e6]),
        iterations=iterations,
        converged=False,
        method=method,
        degenerate=True,
        score=score,
        details={"matches": matches, "reason": "too few correspondences"},
    )


@dataclass(frozen=True)
class FinalAssociation:
    """The last association of a match. H: (3, 3) information of (x, y, theta) for unit residuals; sigma2: the
    residual variance, m²; J: (K, 3) point-to-line Jacobian rows (the degeneracy test); rotated: (K, 2) the
    matched current points rotated into the reference frame, before the translation; matched_ref, matched_cur:
    (K, 2); residuals: (K,) metres."""

    H: NDArray[np.float64]
    sigma2: float
    J: NDArray[np.float64]
    rotated: NDArray[np.float64]
    matched_ref: NDArray[np.float64]
    matched_cur: NDArray[np.float64]
    residuals: NDArray[np.float64]


def gated_result(
    config: GatedConfig, method: str, T: SE2, run: GatedRun[State], final: FinalAssociation, score: float
) -> MatchResult:
    """The result of a match that kept enough correspondences: ``sigma2 H^-1``, inflated along the weakest
    direction when the point-to-line rows leave it unconstrained."""
    rotated = final.rotated
    length = float(np.sqrt(np.mean(np.sum((rotated - rotated.mean(axis=0)) ** 2, axis=1))))
    degenerate, ratio, fraction, weakest = is_degenerate(final.J, length, min_fraction=config.degenerate_fraction)
    covariance = covariance_from_information(final.H, final.sigma2)
    if degenerate:
        covariance = inflate_along(covariance, weakest, config.degenerate_variance)
    return MatchResult(
        T_ref_cur=T,
        covariance=covariance,
        iterations=run.iterations,
        converged=run.converged,
        method=method,
        degenerate=degenerate,
        score=score,
        matched_ref=final.matched_ref,
        matched_cur=final.matched_cur,
        residuals=final.residuals,
        details={
            "matches": int(final.residuals.size),
            "gate_m": run.gate,
            "sigma_m": math.sqrt(final.sigma2),
            "information_ratio": ratio,
            "constraining_fraction": fraction,
        },
    )
