"""Two maps of the simulated office made separately, joined into one (issue 18: ``lidarslam merge``)."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D
from lidarslam.slam2d.mapfile import SavedMap2D
from lidarslam.slam2d.merge import merge_maps

PATH = worlds.office_path(300)


def _map_of(poses: list[SE2], seed: int, world: worlds.World | None = None) -> SavedMap2D:
    slam = Slam2D()
    for scan in simulate_sequence(world or worlds.office(), sensors.SICK_LMS, poses, np.random.default_rng(seed)):
        slam.add_scan(scan)
    slam.finish()
    return slam.saved_map()


@pytest.fixture(scope="module")
def maps() -> tuple[SavedMap2D, SavedMap2D]:
    """Two sessions overlapping on scans 130-169 of the loop, each in its own frame (its first scan)."""
    return _map_of(PATH[:170], 1), _map_of(PATH[130:], 2)


def test_the_second_map_is_placed_where_it_overlaps_the_first(maps: tuple[SavedMap2D, SavedMap2D]) -> None:
    a, b = maps
    merged = merge_maps(a, b)
    truth = PATH[0].between(PATH[130])  # b's frame in a's
    assert truth.between(merged.T_a_b).translation_norm < 0.1 and abs(truth.between(merged.T_a_b).theta) < 0.02
    assert merged.keyframes_a == len(a.keyframes) and merged.keyframes_b == len(b.keyframes)
    assert len(merged.saved.keyframes) == len(a.keyframes) + len(b.keyframes)
    assert merged.merge_edges >= 5
    # every keyframe of both near its true place in a's frame
    errors = []
    for k, kf in enumerate(merged.saved.keyframes):
        scan = kf.scan_index + (130 if k >= merged.keyframes_a else 0)
        errors.append(PATH[0].between(PATH[scan]).between(kf.pose).translation_norm)
    assert float(np.median(errors)) < 0.1 and max(errors) < 0.3
    kinds = {e.kind for e in merged.saved.edges}
    assert "merge" in kinds


def test_maps_of_different_places_are_refused(maps: tuple[SavedMap2D, SavedMap2D]) -> None:
    a, _ = maps
    corridor = _map_of([SE2(1.0 + 0.2 * k, 0.0, 0.0) for k in range(40)], 3, worlds.corridor(40.0))
    with pytest.raises(SlamError, match="the maps do not overlap"):
        merge_maps(a, corridor)
