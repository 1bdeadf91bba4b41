"""A saved map continued by a later log of the same place (issue 18): localized in it, then one map."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D
from lidarslam.slam2d.continuation import Continuation
from lidarslam.slam2d.mapfile import SavedMap2D

PATH = worlds.office_path(300)


def _truth_in_map(k: int) -> SE2:
    """Scan ``k`` of PATH in the frame of a map whose first scan was PATH[0]."""
    return PATH[0].between(PATH[k])


@pytest.fixture(scope="module")
def first_session() -> SavedMap2D:
    """The map of the first half of the office loop."""
    slam = Slam2D()
    for scan in simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[:150], np.random.default_rng(1)):
        slam.add_scan(scan)
    slam.finish()
    return slam.saved_map()


@pytest.fixture(scope="module")
def continued(first_session: SavedMap2D) -> tuple[Continuation, Slam2D]:
    """The second session: from inside the first one's map (scan 120 on) round the rest of the loop."""
    later = simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[120:], np.random.default_rng(2))
    run = Continuation(first_session)
    for scan in later:
        run.add_scan(scan)
    return run, run.finish()


def test_the_later_log_continues_the_map_in_its_frame(
    first_session: SavedMap2D, continued: tuple[Continuation, Slam2D]
) -> None:
    run, slam = continued
    assert run.unplaced == []  # the scans held while localizing were placed by their odometry
    assert slam.map_keyframes == len(first_session.keyframes)
    assert len(slam.keyframes) > slam.map_keyframes
    poses = slam.poses()
    assert len(poses) == len(PATH) - 120
    errors = [_truth_in_map(120 + k).between(p).translation_norm for k, p in enumerate(poses)]
    # Where the first session mapped (scans 120-149) as well as that map; beyond it, as a run of its own drifts
    # there (the simulated odometry's edges pull a run of this office ~6 cm off at its end, alone too).
    assert max(errors[:30]) < 0.08
    assert float(np.median(errors)) < 0.15 and max(errors) < 0.3
    # one graph: the run's first keyframe is tied to the saved map, nothing left floating
    kinds = [e.kind for e in slam.graph_edges()]
    assert kinds.count("session") == 1
    tie = next(e for e in slam.graph_edges() if e.kind == "session")
    assert tie.i < slam.map_keyframes <= tie.j


def test_the_saved_part_of_the_map_stays_where_it_was(
    first_session: SavedMap2D, continued: tuple[Continuation, Slam2D]
) -> None:
    _, slam = continued
    before = first_session.keyframe_poses()
    after = slam.keyframe_poses()[: slam.map_keyframes]
    moved = [a.between(b).translation_norm for a, b in zip(before, after, strict=True)]
    assert float(np.median(moved)) < 0.03 and max(moved) < 0.15


def test_a_continued_map_saves_and_continues_again(continued: tuple[Continuation, Slam2D]) -> None:
    _, slam = continued
    both = slam.saved_map()
    assert len(both.keyframes) == len(slam.keyframes)
    third = simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[40:90], np.random.default_rng(3))
    run = Continuation(both)
    for scan in third:
        run.add_scan(scan)
    again = run.finish()
    assert again.map_keyframes == len(both.keyframes)
    errors = [_truth_in_map(40 + k).between(p).translation_norm for k, p in enumerate(again.poses())]
    assert max(errors) < 0.08


def test_a_given_initial_pose_starts_the_run_there(first_session: SavedMap2D) -> None:
    later = simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[60:100], np.random.default_rng(4))
    run = Continuation(first_session, initial=_truth_in_map(60) @ SE2(0.1, -0.05, 0.03))
    assert run.add_scan(later[0]) is not None  # tracked from the given pose: no global search to wait for
    for scan in later[1:]:
        run.add_scan(scan)
    slam = run.finish()
    assert _truth_in_map(60).between(slam.poses()[0]).translation_norm < 0.05


def test_a_log_of_another_place_is_refused(first_session: SavedMap2D) -> None:
    path = [SE2(1.0 + 0.2 * k, 0.0, 0.0) for k in range(30)]
    elsewhere = simulate_sequence(worlds.corridor(40.0), sensors.SICK_LMS, path, np.random.default_rng(5))
    run = Continuation(first_session, max_scans_to_localize=20)
    with pytest.raises(SlamError, match="not localized in the map within the first 20 scans"):
        for scan in elsewhere:
            assert run.add_scan(scan) is None
    assert run.slam is None


def test_finishing_before_any_scan_was_localized_says_so(first_session: SavedMap2D) -> None:
    run = Continuation(first_session)
    with pytest.raises(SlamError, match="none of the 0 scans"):
        run.finish()
