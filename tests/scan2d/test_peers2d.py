"""Smoke test of the peer-library wrappers in benchmarks/peers2d.py (not part of the package)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_scan, worlds

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
peers2d = pytest.importorskip("peers2d")


@pytest.fixture(scope="module")
def pair():
    path = worlds.office_path(3)
    rng = np.random.default_rng(4)
    world = worlds.office()
    ref = simulate_scan(world, sensors.HOKUYO_URG, path[0], rng)
    cur = simulate_scan(world, sensors.HOKUYO_URG, path[1], rng)
    return ref, cur, path[0].between(path[1])


def test_beams_from_points_restores_the_beam_layout(pair) -> None:
    ref, _, _ = pair
    beams, angle_min, increment = peers2d.beams_from_points(ref.points())
    valid = ref.valid_mask()
    assert increment == pytest.approx(ref.angles[1] - ref.angles[0], rel=1e-6)
    assert angle_min == pytest.approx(ref.angles[valid][0])
    assert np.nansum(beams) == pytest.approx(ref.ranges[valid].sum())


@pytest.mark.parametrize("name", list(peers2d.PEERS))
def test_each_peer_recovers_a_small_motion(name: str, pair) -> None:
    ref, cur, truth = pair
    try:
        T, ms = peers2d.PEERS[name](ref.points(), cur.points(), truth @ SE2(0.05, -0.04, math.radians(2.0)))
    except peers2d.PeerUnavailableError as err:
        pytest.skip(str(err))
    e = truth.between(T)
    assert e.translation_norm < 0.08 and abs(math.degrees(e.theta)) < 1.0, (name, e)
    assert ms > 0.0


def test_available_peers_wrap_scans(pair) -> None:
    ref, cur, truth = pair
    fns, notes = peers2d.available_peers()
    assert set(fns) | {n.split(":")[0] for n in notes} == set(peers2d.PEERS)
    for fn in fns.values():
        assert isinstance(fn(ref, cur, truth), SE2)
