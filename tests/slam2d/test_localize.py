"""Localization in a saved map (issue 18): found from anywhere, never a confident wrong pose, kidnapping."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from localize_helpers import true_pose_map

from lidarslam.geometry import SE2, umeyama
from lidarslam.io.registry import read_scans
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.sim.world import World, box_segments
from lidarslam.slam2d import Slam2D
from lidarslam.slam2d.branch_bound import LikelihoodGrid
from lidarslam.slam2d.localize import LocalizeConfig, LocalizedScan, Localizer, doubt_m
from lidarslam.slam2d.localmap import scan_points
from lidarslam.types import LaserScan


def _map_of(scans: list[LaserScan]) -> Localizer:
    """A localizer in the map the scans draw at their true poses (world frame)."""
    return Localizer(*true_pose_map(scans))


@pytest.fixture(scope="module")
def office() -> tuple[World, Localizer]:
    world = worlds.office()
    mapping = simulate_sequence(world, sensors.SICK_LMS, worlds.office_path(300), np.random.default_rng(1))
    return world, _map_of(mapping)


def _fresh(template: Localizer) -> Localizer:
    """A localizer in the same map (the likelihood grid shared), with no state of its own."""
    return template.fresh()


def _points(world: World, pose: SE2, rng: np.random.Generator) -> np.ndarray:
    [scan] = simulate_sequence(world, sensors.SICK_LMS, [pose], rng, with_odometry=False)
    return scan_points(scan, 0.05, 30.0)


def _error(a: SE2, b: SE2) -> tuple[float, float]:
    e = a.between(b)
    return e.translation_norm, abs(float(np.degrees(e.theta)))


def test_found_from_anywhere_within_fifteen_scans_and_never_wrong(office: tuple[World, Localizer]) -> None:
    """From several places on the loop (corridors, where one scan may be ambiguous, and the room), no initial
    pose: the scans with their odometry until the global search's fix is confirmed; every answer is right.
    (The corridor at scan 110 is ambiguous for its first scans: doors and pillars repeat.)"""
    world, office_map = office
    rng = np.random.default_rng(2)
    path = worlds.office_path(300)
    for start in (20, 110, 200, 270):
        localizer = _fresh(office_map)
        for k in range(start, start + 15):
            found = localizer.localize(_points(world, path[k], rng), odom=path[k])
            if found.pose is not None:
                break
        assert found.status == "global", (start, found.reason)
        assert found.pose is not None
        dt, dth = _error(found.pose, path[k])
        assert dt < 0.05 and dth < 1.0, (start, k, dt, dth)
        assert found.score >= 0.6 and found.covariance is not None


def test_a_symmetric_room_is_not_localized_rather_than_wrong() -> None:
    """A bare rectangle looks the same turned by 180 degrees: the answer is "not localized", not a guess."""
    world = World.from_parts([box_segments(5.0, 3.0, 10.0, 6.0)], name="box")
    rng = np.random.default_rng(3)
    poses = [SE2(2.0 + 0.2 * i, 3.0, 0.0) for i in range(20)] + [SE2(8.0 - 0.2 * i, 3.0, np.pi) for i in range(20)]
    room_map = _map_of(simulate_sequence(world, sensors.SICK_LMS, poses, rng, with_odometry=False))
    found = _fresh(room_map).localize(_points(world, SE2(3.0, 2.0, 0.3), rng))
    assert found.pose is None
    assert found.status == "not localized" and "ambiguous" in found.reason


def test_a_kidnapped_robot_is_found_again_once_the_jump_has_held(office: tuple[World, Localizer]) -> None:
    """Carried off, the robot is found again; the fix, far from where the odometry carried the lost pose, is held
    for jump_hold_scans more tracked scans before it is reported (a twin of an unmapped place would not hold)."""
    world, office_map = office
    rng = np.random.default_rng(4)
    path = worlds.office_path(300)
    localizer = _fresh(office_map)
    statuses = []
    for k in range(30, 45):  # a fix, confirmed by the next scans and 1 m of motion, then tracked (odometry: truth)
        statuses.append(localizer.localize(_points(world, path[k], rng), odom=path[k]).status)
    fix = statuses.index("global")
    assert fix >= localizer.config.confirm_scans and set(statuses[:fix]) == {"not localized"}
    assert set(statuses[fix + 1 :]) == {"tracked"}
    # Carried to the far side of the building; the odometry did not see it.
    after = []
    cfg = localizer.config
    for k in range(200, 230):
        odom = path[44] @ path[200].between(path[k])
        after.append(localizer.localize(_points(world, path[k], rng), odom=odom))
    first_fix = next(i for i, r in enumerate(after) if r.status == "global")
    assert first_fix <= 10 + cfg.jump_hold_scans
    assert all(r.pose is None or r.status == "lost" for r in after[:first_fix])
    held = [r for r in after[:first_fix] if "jump" in r.reason]
    assert len(held) == cfg.jump_hold_scans, [r.reason for r in after[:first_fix]]
    for i, r in enumerate(after[first_fix:], start=first_fix):
        assert r.pose is not None
        dt, dth = _error(r.pose, path[200 + i])
        assert dt < 0.05 and dth < 1.0


def test_a_given_initial_pose_is_used(office: tuple[World, Localizer]) -> None:
    world, office_map = office
    path = worlds.office_path(300)
    near = path[150] @ SE2(0.1, -0.05, 0.03)
    found = _fresh(office_map).localize(_points(world, path[150], np.random.default_rng(5)), initial=near)
    assert found.status == "tracked" and found.pose is not None
    dt, dth = _error(found.pose, path[150])
    assert dt < 0.05 and dth < 1.0


def test_off_the_map_the_global_search_waits_for_motion(office: tuple[World, Localizer]) -> None:
    """Scans of another place: searched on every scan while the query grows, then, moving, once every retry_scans
    scans however far each moves (half the query new), standing, not again; the others answered at once."""
    _, office_map = office
    localizer = _fresh(office_map)
    rng = np.random.default_rng(6)
    corridor = worlds.corridor(60.0)
    cfg = localizer.config
    standing = [localizer.localize(_points(corridor, SE2(5.0, 0.0, 0.0), rng), odom=SE2(0.0, 0.0, 0.0))
                for _ in range(cfg.query_scans + 3 * cfg.retry_scans)]  # fmt: skip
    waited = [r for r in standing if r.reason.startswith("not found here")]
    assert all(r.pose is None for r in standing)
    assert len(waited) == 3 * cfg.retry_scans  # none searched past the first ten: nothing new to find
    moving = [localizer.localize(_points(corridor, SE2(5.0 + 0.6 * k, 0.0, 0.0), rng), odom=SE2(0.6 * k, 0.0, 0.0))
              for k in range(1, 3 * cfg.retry_scans + 1)]  # fmt: skip
    searched = [k for k, r in enumerate(moving) if not r.reason.startswith("not found here")]
    assert all(r.pose is None for r in moving)
    assert len(searched) == 3  # 0.6 m a scan (the radish logs move ~1 m): every retry_scans scans, not every scan


def test_candidates_that_fail_their_confirmation_do_not_restart_the_searches(office: tuple[World, Localizer]) -> None:
    """Off the map, a search that keeps proposing a place which then does not fit (edmonton's second half in its
    first half's map: 56 searches in 60 scans) is still searched only every retry_scans scans past the first ten."""
    _, office_map = office

    @dataclass
    class WrongCandidates(Localizer):
        searches: int = 0

        def _search(
            self, rival_test: bool = True
        ) -> tuple[LocalizedScan | None, tuple[SE2, float, np.ndarray, bool, bool] | None, SE2 | None]:
            self.searches += 1  # a place far outside the map: the tracked scans cannot fit it
            return None, (SE2(1e4, 1e4, 0.0), 0.9, np.eye(3), False, False), SE2(1e4, 1e4, 0.0)

    localizer = WrongCandidates(office_map.map_points, office_map.grid_points, _grid=office_map.fresh()._grid)
    rng = np.random.default_rng(7)
    corridor = worlds.corridor(60.0)
    cfg = localizer.config
    scans = cfg.query_scans + 4 * cfg.retry_scans
    here = SE2(5.0, 0.0, 0.0)
    found = [localizer.localize(_points(corridor, here, rng), odom=SE2(0.2 * k, 0.0, 0.0)) for k in range(scans)]
    assert all(r.pose is None for r in found)
    # The first ten scans: a candidate each time it is due (then a scan tracking it fails: searched again at once);
    # after them one search per retry_scans scans.
    assert localizer.searches <= cfg.query_scans + 4
    assert localizer.searches >= 4 + cfg.query_scans // 2


def test_scans_are_joined_by_their_registration_where_the_odometry_stands_still(
    office: tuple[World, Localizer],
) -> None:
    """mit-csail's odometry at times reports no motion while the robot moves 0.2 m a scan: the searching
    localizer registers each scan onto the last, so the stacked query is still the place's and the fix right."""
    world, office_map = office
    rng = np.random.default_rng(7)
    path = worlds.office_path(300)
    localizer = _fresh(office_map)
    for k in range(110, 125):
        found = localizer.localize(_points(world, path[k], rng), odom=SE2(0.0, 0.0, 0.0))
        if found.pose is not None:
            break
    assert found.status == "global", found.reason
    assert found.pose is not None
    dt, dth = _error(found.pose, path[k])
    assert dt < 0.05 and dth < 1.0
    # The stack holds the scans where they were: the first scan's points lie on the map.
    points, local = localizer._history[0]
    moved = found.pose @ localizer._history[-1][1].between(local)
    assert office_map._likelihood_grid().score(points, moved) > 0.8


def test_the_search_lists_distant_leaves_best_first_only_when_asked(office: tuple[World, Localizer]) -> None:
    world, office_map = office
    path = worlds.office_path(300)
    points = _points(world, path[200], np.random.default_rng(8))
    grid = office_map._likelihood_grid()
    plain = grid.search(points, path[200], 2.0, 0.5, min_score=0.3, rival_distance_m=1.0)
    listed = grid.search(points, path[200], 2.0, 0.5, min_score=0.3, rival_distance_m=1.0, rivals=5)
    assert plain is not None and listed is not None and plain.rivals == ()
    assert (plain.T_map_query, plain.score, plain.rival_score) == (listed.T_map_query, listed.score, listed.rival_score)
    scores = [s for _, s in listed.rivals]
    assert 0 < len(scores) <= 5 and scores == sorted(scores, reverse=True) and scores[0] == listed.rival_score
    far = float(np.percentile(np.hypot(points[:, 0], points[:, 1]), 90))  # the search's lever for a turn
    for pose, _ in listed.rivals:
        step = listed.T_map_query.between(pose)
        assert step.translation_norm + far * abs(step.theta) > 1.0


def _wall_points(ends: list[tuple[float, float, float, float]], step_m: float = 0.02) -> np.ndarray:
    """Points every ``step_m`` along each wall (x0, y0, x1, y1), metres."""
    parts = []
    for x0, y0, x1, y1 in ends:
        n = max(2, int(np.hypot(x1 - x0, y1 - y0) / step_m) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        parts.append(np.hstack((x0 + t * (x1 - x0), y0 + t * (y1 - y0))))
    return np.vstack(parts)


def test_a_fix_along_a_bare_corridor_is_in_doubt_and_one_in_a_room_is_not() -> None:
    """The doubt of a fix (how far a pose fitting nearly as well reaches): along a corridor's walls, the window's
    reach; in a room whose walls all show, a few centimetres; and 14 cm off the room's true pose, at least as far
    as the truth (it fits better)."""
    config = LocalizeConfig()
    corridor = _wall_points([(0.0, 0.03, 40.0, 0.03), (0.0, 2.03, 40.0, 2.03)])
    grid = LikelihoodGrid(corridor, config.grid_resolution_m, config.grid_sigma_m)
    pose = SE2(20.0, 1.0, 0.3)
    seen = corridor[np.abs(corridor[:, 0] - 20.0) < 6.0]
    scan = pose.inverse().apply(seen)
    assert doubt_m(grid, [scan], pose, config) >= config.settle_window_m - 1e-9

    # Turned off the grid's axes: walls along cell borders would make the likelihood's cells show.
    room = SE2(0.037, 0.013, 0.5).apply(_wall_points(
        [(0.0, 0.0, 4.0, 0.0), (4.0, 0.0, 4.0, 3.0), (4.0, 3.0, 0.0, 3.0), (0.0, 3.0, 0.0, 0.0), (1.0, 1.0, 1.5, 1.0)]
    ))  # fmt: skip
    grid = LikelihoodGrid(room, config.grid_resolution_m, config.grid_sigma_m)
    pose = SE2(1.2, 2.6, 0.9)  # inside the turned room
    scan = pose.inverse().apply(room)
    assert doubt_m(grid, [scan], pose, config) <= 0.07
    off = SE2(pose.x + 0.1, pose.y + 0.1, pose.theta)
    assert doubt_m(grid, [scan], off, config) >= 0.14
    assert doubt_m(grid, [scan], off, config) > config.settle_m


INTEL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "lidar2d" / "radish-corrected"
INTEL = INTEL / "intel-corrected.log.gz"


@pytest.mark.skipif(not INTEL.exists(), reason="../shared/data/lidar2d/radish-corrected is not on this machine")
def test_intel_second_half_in_its_first_half_map_is_never_localized_far_off() -> None:
    """Intel's second half localized scan by scan in its first half's map (as bench_sessions2d): where the robot
    leaves that map, a twin of the place fit the scans. Tracking slid 0.9-2.2 m into one (scans 533-535, the
    tracking window's search), and after a loss at scan 604 a place 27.8 m off was confirmed and reported (606),
    later one 28.6 m off (660). Every scan localized must lie within 0.3 m of the reference."""
    scans = read_scans(INTEL)
    half = len(scans) // 2
    reference = np.array([(s.pose.x, s.pose.y) if s.pose is not None else (np.nan, np.nan) for s in scans])
    first = Slam2D()
    for scan in scans[:half]:
        first.add_scan(scan)
    first.finish()
    # The first half's map frame onto the reference's.
    mapped = np.array([(p.x, p.y) for p in first.poses()])
    rotation, shift, _ = umeyama(mapped, reference[:half])
    localizer = Localizer.in_map(first.saved_map())
    fc = first.config.frontend
    localized, off = 0, []
    for k in range(half, 680):
        found = localizer.localize(scan_points(scans[k], fc.min_range_m, fc.max_range_m), scans[k].odom)
        if found.fixed is None:
            continue
        localized += 1
        at = rotation @ np.array([found.fixed.x, found.fixed.y]) + shift
        error_m = float(np.hypot(*(at - reference[k])))
        if error_m > 0.3:
            off.append((k, found.status, round(error_m, 2)))
    assert off == []
    assert localized >= 90  # the scans on the map (103 of these 225; 106 with the false ones before)
