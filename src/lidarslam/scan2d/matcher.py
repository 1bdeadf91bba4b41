"""One entry point for every 2D scan matcher.

    from lidarslam.scan2d.matcher import match
    result = match(ref_scan, cur_scan, method="plicp", initial=T_guess)
    T_ref_cur = result.T_ref_cur     # between the two laser frames

Methods (the registry :data:`METHODS`): ``"features"`` (the project's line-and-corner matcher,
:mod:`lidarslam.scan2d.feature_matcher`), ``"icp"`` (point-to-point, trimmed), ``"plicp"``
(Censi's point-to-line ICP) and ``"csm"`` (Olson's correlative scan matching). Each takes the
scans' valid returns in the laser frame, in beam order; ``config`` is that method's own config
dataclass (None for its defaults).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ConfigError, MatchError, ScanError
from lidarslam.geometry import SE2
from lidarslam.scan2d.correlative import CorrelativeConfig, CorrelativeMatcher
from lidarslam.scan2d.icp import IcpConfig, IcpMatcher
from lidarslam.scan2d.plicp import PlIcpConfig, PlIcpMatcher
from lidarslam.scan2d.result import MatchResult
from lidarslam.types.scan import LaserScan

#: fewest valid returns a scan needs for the point-level baselines
MIN_POINTS = 10

MatchFunction = Callable[[LaserScan, LaserScan, SE2 | None, object | None], MatchResult]


def _points(scan: LaserScan, role: str, method: str) -> NDArray[np.float64]:
    """The scan's valid returns (M, 2) in the laser frame, beam order; MatchError when too few."""
    if not isinstance(scan, LaserScan):
        raise MatchError(f"match(method={method!r}): {role} must be a LaserScan, got {type(scan).__name__}")
    try:
        return scan.require_points(MIN_POINTS, what=f"{role} scan (stamp {scan.stamp})")
    except ScanError as err:
        raise MatchError(f"match(method={method!r}): {err}") from err


def _check_config(config: object | None, expected: type, method: str) -> None:
    if config is not None and not isinstance(config, expected):
        raise ConfigError(
            f"match(method={method!r}) needs a {expected.__name__} as config, got {type(config).__name__}"
        )


def _match_features(ref: LaserScan, cur: LaserScan, initial: SE2 | None, config: object | None) -> MatchResult:
    # imported here: the feature matcher is its own module and need not load for the baselines
    from lidarslam.scan2d.feature_matcher import FeatureMatcherConfig, match_scans_features

    _check_config(config, FeatureMatcherConfig, "features")
    for role, scan in (("reference", ref), ("current", cur)):
        if not isinstance(scan, LaserScan):
            raise MatchError(f"match(method='features'): {role} must be a LaserScan, got {type(scan).__name__}")
    return match_scans_features(ref, cur, initial, config)  # type: ignore[arg-type]


def _match_icp(ref: LaserScan, cur: LaserScan, initial: SE2 | None, config: object | None) -> MatchResult:
    _check_config(config, IcpConfig, "icp")
    ref_pts, cur_pts = _points(ref, "reference", "icp"), _points(cur, "current", "icp")
    return IcpMatcher(ref_pts, config).match(cur_pts, initial)  # type: ignore[arg-type]


def _match_plicp(ref: LaserScan, cur: LaserScan, initial: SE2 | None, config: object | None) -> MatchResult:
    _check_config(config, PlIcpConfig, "plicp")
    ref_pts, cur_pts = _points(ref, "reference", "plicp"), _points(cur, "current", "plicp")
    return PlIcpMatcher(ref_pts, config, ordered=True).match(cur_pts, initial)  # type: ignore[arg-type]


def _match_csm(ref: LaserScan, cur: LaserScan, initial: SE2 | None, config: object | None) -> MatchResult:
    _check_config(config, CorrelativeConfig, "csm")
    ref_pts, cur_pts = _points(ref, "reference", "csm"), _points(cur, "current", "csm")
    return CorrelativeMatcher(ref_pts, config, ordered=True).match(cur_pts, initial)  # type: ignore[arg-type]


#: method name -> matcher of two scans; add a method by adding an entry
METHODS: dict[str, MatchFunction] = {
    "features": _match_features,
    "icp": _match_icp,
    "plicp": _match_plicp,
    "csm": _match_csm,
}


def match(
    ref: LaserScan,
    cur: LaserScan,
    method: str = "features",
    initial: SE2 | None = None,
    config: object | None = None,
) -> MatchResult:
    """Align scan ``cur`` to scan ``ref`` with the named method.

    initial: the guess of ``T_ref_cur`` between the laser frames (identity when None), e.g.
    from odometry: ``(odom_ref @ T_base_laser).between(odom_cur @ T_base_laser)``.
    config: the method's config dataclass (``FeatureMatcherConfig``, ``IcpConfig``,
    ``PlIcpConfig``, ``CorrelativeConfig``) or None for its defaults.
    Raises :class:`MatchError` for an unknown method or unusable scans.
    """
    try:
        fn = METHODS[method]
    except (KeyError, TypeError) as err:
        raise MatchError(f"unknown match method {method!r}; valid methods: {', '.join(METHODS)}") from err
    if initial is not None and not isinstance(initial, SE2):
        raise MatchError(f"match(method={method!r}): initial must be an SE2 or None, got {type(initial).__name__}")
    return fn(ref, cur, initial, config)


#: A matcher under test: (ref scan, cur scan, initial T_ref_cur) -> estimated T_ref_cur (or a MatchResult).
MatchFn = Callable[[LaserScan, LaserScan, SE2], "SE2 | MatchResult"]


def library_matcher(method: str) -> MatchFn:
    """A :data:`MatchFn` calling this project's ``lidarslam.scan2d.matcher.match`` with ``method``."""
    def run(ref: LaserScan, cur: LaserScan, initial: SE2) -> MatchResult:
        return match(ref, cur, method=method, initial=initial)

    return run


def estimate_of(out: SE2 | MatchResult) -> tuple[SE2, bool, bool]:
    """A :data:`MatchFn`'s answer as (T_ref_cur, converged, degenerate); a bare SE2 counts as converged."""
    if isinstance(out, MatchResult):
        return out.T_ref_cur, out.converged, out.degenerate
    return out, True, False
