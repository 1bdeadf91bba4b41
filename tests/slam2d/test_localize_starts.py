"""Global localization's starts that waited or went wrong (issue 18, bench_localize's traced starts): a search that
drops no branch, a fix whose re-search refines it badly kept in confirmation, a heading in doubt."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from localize_helpers import true_pose_map

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d.branch_bound import LikelihoodGrid
from lidarslam.slam2d.localize import LocalizeConfig, Localizer, doubt_m
from lidarslam.slam2d.localmap import scan_points


def _wall(x0: float, y0: float, x1: float, y1: float, step_m: float = 0.02) -> np.ndarray:
    n = max(2, math.ceil(math.hypot(x1 - x0, y1 - y0) / step_m))
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.hstack((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))


def test_the_exact_search_finds_the_place_a_capped_one_drops() -> None:
    """Clutter everywhere bounds every coarse node high; capped at a few nodes a level, the sweep keeps clutter's
    and loses the room's branch (mit-csail: 0.96 at the true pose, found 0.73, 16 m off). The exact search takes
    the nodes a few at a time, best first, and finds the room."""
    rng = np.random.default_rng(0)
    clutter = rng.uniform(0.0, 60.0, (6000, 2))
    room = np.vstack([_wall(40.0, 40.0, 44.0, 40.0), _wall(44.0, 40.0, 44.0, 43.0), _wall(44.0, 43.0, 40.0, 43.0),
                      _wall(40.0, 43.0, 40.0, 40.0), _wall(41.0, 41.0, 41.8, 41.6)])  # fmt: skip
    keep = ~((clutter[:, 0] > 39.0) & (clutter[:, 0] < 45.0) & (clutter[:, 1] > 39.0) & (clutter[:, 1] < 44.0))
    grid = LikelihoodGrid(np.vstack((clutter[keep], room)), 0.1, 0.1)
    truth = SE2(41.53, 41.87, 0.4)
    query = truth.inverse().apply(room[::3])
    args = dict(window_m=31.0, window_rad=math.pi, min_score=0.3, rival_distance_m=1.0, max_nodes=50)
    capped = grid.search(query, SE2(30.0, 30.0, 0.0), **args)  # type: ignore[arg-type]
    exact = grid.search(query, SE2(30.0, 30.0, 0.0), exact=True, **args)  # type: ignore[arg-type]
    assert capped is None or truth.between(capped.T_map_query).translation_norm > 1.0  # nothing, or clutter
    assert exact is not None and exact.score > 0.9
    e = truth.between(exact.T_map_query)
    assert e.translation_norm < 0.15 and abs(e.theta) < math.radians(1.0)


def test_a_fix_whose_heading_is_off_is_in_doubt_as_far_as_the_window() -> None:
    """Turned 3 deg off in a small room (mit-csail: a fix 3.2 deg off reported, the true heading fitting the scan
    0.96 against 0.90), the poses shifted and turned by up to 1 deg that fit as well lie within 6 cm, settled as
    before; one turned by 2-4 deg fits clearly better: the fix is unsettled. At the true heading it is settled."""
    config = LocalizeConfig()
    frame = SE2(0.037, 0.013, 0.2)  # off the grid's axes: walls along cell borders would make the cells show
    room = frame.apply(np.vstack([
        _wall(0.0, 0.0, 4.0, 0.0), _wall(4.0, 0.0, 4.0, 3.0), _wall(4.0, 3.0, 0.0, 3.0), _wall(0.0, 3.0, 0.0, 0.0),
        _wall(1.0, 1.0, 1.6, 1.0), _wall(3.0, 1.8, 3.0, 2.5),
    ]))  # fmt: skip
    grid = LikelihoodGrid(room, config.grid_resolution_m, config.grid_sigma_m)
    pose = frame @ SE2(2.0, 1.5, 0.5)
    scan = pose.inverse().apply(room[::2])
    assert doubt_m(grid, [scan], pose, config) <= config.settle_m
    turned = SE2(pose.x, pose.y, pose.theta + math.radians(3.0))
    assert doubt_m(grid, [scan], turned, config) >= config.settle_window_m
    assert doubt_m(grid, [scan], turned, LocalizeConfig(settle_turns_deg=())) <= config.settle_m  # as before


def test_a_fix_whose_re_search_refinement_is_refused_stays_in_confirmation() -> None:
    """The confirmation's re-search finds the fix again but its refinement is refused (fhw: the current scan fit
    the true pose up to 0.06 worse than the search's leaf, beyond refine_max_loss): the fix is tracked and searched
    again on the next scan, not dropped to start over (fhw's three starts of 200 not localized in 10 scans)."""
    world = worlds.office()
    path = worlds.office_path(300)
    mapping = simulate_sequence(world, sensors.SICK_LMS, path, np.random.default_rng(1))

    @dataclass
    class OnceRefused(Localizer):
        refinements: int = 0

        def _refine_found(self, guess: SE2):  # type: ignore[no-untyped-def]
            self.refinements += 1  # the first (the candidate) and the third on pass, the second is refused
            return None if self.refinements == 2 else super()._refine_found(guess)

    localizer = OnceRefused(*true_pose_map(mapping))
    rng = np.random.default_rng(2)
    found = []
    for k in range(20, 30):
        [scan] = simulate_sequence(world, sensors.SICK_LMS, [path[k]], rng, with_odometry=False)
        found.append(localizer.localize(scan_points(scan, 0.05, 30.0), odom=path[k]))
        if found[-1].pose is not None:
            break
    reasons = [r.reason for r in found]
    assert found[-1].status == "global", reasons
    assert "found again but the refined pose scores below the minimum" in reasons[2], reasons
    assert len(found) == 4, reasons  # the candidate, its confirmation, the refused re-search, the next one
    assert found[-1].pose is not None
    e = path[19 + len(found)].between(found[-1].pose)
    assert e.translation_norm < 0.05 and abs(e.theta) < math.radians(1.0)
