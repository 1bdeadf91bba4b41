"""What every 2D matcher returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2


@dataclass(frozen=True)
class MatchResult:
    """The outcome of aligning a current scan to a reference.

    T_ref_cur: pose of the current scan's frame in the reference scan's frame.
    covariance: (3, 3) of (x m, y m, theta rad).
    matched_ref / matched_cur: (K, 2) corresponding points (feature endpoints or corners for the
        feature matcher, nearest points for ICP); matched_cur is in the current frame.
    residuals: (K,) metres, the error of each correspondence after alignment.
    degenerate: True when the geometry does not constrain every direction (e.g. a corridor).
    score: method-specific quality in [0, 1] (inlier fraction, normalised likelihood).
    """

    T_ref_cur: SE2
    covariance: NDArray[np.float64]
    iterations: int
    converged: bool
    method: str
    degenerate: bool = False
    score: float = 0.0
    matched_ref: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    matched_cur: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    residuals: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    details: dict[str, object] = field(default_factory=dict)

    @property
    def rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if self.residuals.size else float("nan")
