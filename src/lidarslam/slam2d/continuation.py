"""A new log of a mapped place, mapped on into the same map: ``Continuation(saved).add_scan(scan)``, ``finish()``.

The scans are first localized in the saved map (:class:`lidarslam.slam2d.localize.Localizer`: a global search
with its ambiguity test and confirmation, or ``initial`` when given). Once a scan is localized the run starts
(:meth:`lidarslam.slam2d.pipeline.Slam2D.continuing`): from the first scan held back, placed by the odometry
from the localized one when every held scan has odometry, else from the localized scan itself (the ones before
it get no pose). From then on every scan goes straight to the run; the result is one map and one pose graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.slam2d.config import Slam2DConfig
from lidarslam.slam2d.localize import LocalizeConfig, Localizer
from lidarslam.slam2d.localmap import scan_points
from lidarslam.slam2d.mapfile import SavedMap2D
from lidarslam.slam2d.pipeline import Slam2D
from lidarslam.types import LaserScan


@dataclass
class Continuation:
    """Localize the first scans of a log in ``saved``, then map on from there (see the module docstring)."""

    saved: SavedMap2D
    config: Slam2DConfig | None = None  # None: the saved map's own
    initial: SE2 | None = None  # the first scan's pose in the map, if known (then no global search)
    max_scans_to_localize: int = 100
    localize_config: LocalizeConfig | None = None
    slam: Slam2D | None = None  # the run, once started
    unplaced: list[int] = field(default_factory=list)  # scans before the localized one that got no pose
    _held: list[LaserScan] = field(default_factory=list)
    _localizer: Localizer | None = None
    _seen: int = 0

    def add_scan(self, scan: LaserScan) -> SE2 | None:
        """The scan's pose in the map, or None while the log is not yet localized in it."""
        index = self._seen
        self._seen += 1
        if self.slam is not None:
            return self.slam.add_scan(scan)
        config = self.config or self.saved.slam2d_config()
        if self._localizer is None:
            self._localizer = Localizer.in_map(self.saved, self.localize_config)
        self._held.append(scan)
        points = scan_points(scan, config.frontend.min_range_m, config.frontend.max_range_m)
        odom = scan.odom if config.frontend.use_odometry else None
        found = self._localizer.localize(points, odom, self.initial if index == 0 else None)
        pose = found.fixed
        if pose is None:
            if len(self._held) >= self.max_scans_to_localize:
                raise SlamError(
                    f"not localized in the map within the first {len(self._held)} scans (the last: "
                    f"{found.reason or found.status}); is the log of the mapped place?"
                )
            return None
        return self._start(pose, scan, config)

    def _start(self, pose: SE2, scan: LaserScan, config: Slam2DConfig) -> SE2:
        held, self._held, self._localizer = self._held, [], None
        if config.frontend.use_odometry and scan.odom is not None and all(s.odom is not None for s in held):
            first = 0
            start = pose @ scan.odom.between(held[0].odom)  # type: ignore[arg-type]
        else:
            first = len(held) - 1
            start = pose
            self.unplaced = list(range(first))
        slam = Slam2D.continuing(self.saved, start, config)
        if self.unplaced:
            slam.metrics.warnings.append(
                f"[map] {len(self.unplaced)} scans before the first localized in the map have no pose "
                f"(first: {self.unplaced[:10]})"
            )
        self.slam = slam
        out = start
        for held_scan in held[first:]:
            out = slam.add_scan(held_scan)
        return out

    def finish(self) -> Slam2D:
        """Finish the run and return it; a log never localized in the map is a SlamError."""
        if self.slam is None:
            raise SlamError(
                f"not localized in the map: none of the {self._seen} scans was found in it; is the log of the "
                "mapped place?"
            )
        self.slam.finish()
        return self.slam
