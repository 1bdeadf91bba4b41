"""Returns that ride with the robot: its own body, a mast, a cable in front of the laser.

A low-cost scanner mounted among the robot's parts sees some of them in every scan (ydlidar-x4 run 193828: 15 %
of its returns lie within 0.35 m, always at the same place in the sensor frame). Such points move with the robot,
so registering them against the map says "no motion" and draws a trail of ghost walls along the path. A world point
cannot stay put in the base frame while the robot moves, so :class:`SelfHits` learns them on the first moving scans
of a run: the cells of a 3 cm base-frame grid within 0.5 m of the base that a return falls in for at least half of the
scans facing each way (20 scans at least, each 5 cm or 6 deg from the last, over at least three 45 deg sectors of
heading: a wall beside a straight run also stays put in the base frame, radish freiburg-079's at 0.95 m, until the
robot turns) are masked from then on, with their neighbours (a return jittering across a cell edge goes too). On
ydlidar-x4 193828 the body's cells hold a return in 52-79 % of its first 29 moving scans, any world cell in at most
7 % (the scans keep ~10 % of their samples). Until the robot has moved enough nothing is masked; every other log
of ../shared/data has no such cell. Off by default (``frontend.self_hits``): on 193828 without odometry the masked
run's trajectory spread over 5.7 m where the robot moved 0.8 m (docs/BENCHMARKS.md, 2D SLAM, "Fifth round").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
HEADINGS = 8  # 45 deg sectors of the robot's heading
MIN_PER_HEADING = 3  # scans for a sector to count as faced


@dataclass
class SelfHits:
    """Base-frame cells of returns that move with the robot (plain state, pickles).

    ``cells`` is None while the moving scans are gathered, then the masked cells (possibly none). A scan counts
    when its pose moved at least ``min_step_m`` (a radian counting as ``metres_per_rad``) from the last counted one.
    """

    radius_m: float = 0.5
    cell_m: float = 0.03
    scans_needed: int = 20
    headings_needed: int = 3
    min_step_m: float = 0.05
    metres_per_rad: float = 0.5
    share: float = 0.5
    seen: dict[tuple[int, int], list[int]] = field(default_factory=dict)  # cell: scans with a return, per heading
    per_heading: list[int] = field(default_factory=lambda: [0] * HEADINGS)  # scans counted per heading sector
    scans: int = 0
    last_pose: SE2 | None = None
    fixed: int = 0  # cells found, before their neighbours are added
    cells: frozenset[tuple[int, int]] | None = None

    def observe(self, points: FloatArray, pose: SE2) -> None:
        """One scan's base-frame returns (M, 2), as measured, and its world pose."""
        if self.cells is not None:
            return
        if self.last_pose is not None:
            step = self.last_pose.between(pose)
            if step.translation_norm + self.metres_per_rad * abs(step.theta) < self.min_step_m:
                return
        self.last_pose = pose
        sector = int(np.floor(pose.theta / (2.0 * np.pi / HEADINGS))) % HEADINGS
        for cell in set(self._cells(points)):
            self.seen.setdefault(cell, [0] * HEADINGS)[sector] += 1
        self.per_heading[sector] += 1
        self.scans += 1
        faced = [k for k, n in enumerate(self.per_heading) if n >= MIN_PER_HEADING]
        if self.scans >= self.scans_needed and len(faced) >= self.headings_needed:
            # Hit in at least ``share`` of the scans facing each way: a wall beside a straight run is not.
            fixed = {c for c, n in self.seen.items()
                     if all(n[k] >= self.share * self.per_heading[k] for k in faced)}  # fmt: skip
            self.fixed = len(fixed)
            self.cells = frozenset((c[0] + dx, c[1] + dy) for c in fixed for dx in (-1, 0, 1) for dy in (-1, 0, 1))
            self.seen = {}

    def own(self, points: FloatArray) -> BoolArray | None:
        """True (M,) for the robot's own returns among ``points`` (M, 2, base frame); None when none is masked."""
        if not self.cells or points.shape[0] == 0:
            return None
        idx = np.flatnonzero(np.hypot(points[:, 0], points[:, 1]) <= self.radius_m + 2.0 * self.cell_m)
        own = np.zeros(points.shape[0], dtype=bool)
        own[idx] = [cell in self.cells for cell in self._cells(points[idx], within=False)]
        return own if own.any() else None

    def _cells(self, points: FloatArray, *, within: bool = True) -> list[tuple[int, int]]:
        if within:
            points = points[np.hypot(points[:, 0], points[:, 1]) <= self.radius_m]
        ij = np.floor(points / self.cell_m).astype(np.int64)
        return [(int(i), int(j)) for i, j in ij]
