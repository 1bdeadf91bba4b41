"""PL-ICP: known transforms on simulated scans, both line models, degeneracy, bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pair_builders import laser_pair, pose_errors

from lidarslam.errors import ConfigError, MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d.plicp import PlIcpConfig, PlIcpMatcher, plicp_points
from lidarslam.sim import sensors, worlds


def _square_room(step: float = 0.02) -> np.ndarray:
    """Noise-free points along the walls of a 6 x 4 m room, in order around it."""
    corners = np.array([[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0], [-3.0, -2.0]])
    out = []
    for a, b in itertools.pairwise(corners):
        n = int(np.linalg.norm(b - a) / step)
        out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.vstack(out)


@pytest.mark.parametrize("line_model", ["fit", "segment"])
def test_noise_free_room_is_recovered(line_model: str) -> None:
    ref = _square_room()
    truth = SE2(0.12, -0.08, math.radians(4.0))
    # the current scan samples the walls at other places than the reference
    cur = truth.inverse().apply(_square_room(0.027))
    result = plicp_points(ref, cur, SE2.identity(), PlIcpConfig(line_model=line_model))
    assert result.converged and result.method == "plicp"
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 1e-3 and dr < 0.01, (dt, dr)
    assert result.residuals.max() < 0.02
    assert not result.degenerate


@pytest.mark.parametrize("sensor", [sensors.SICK_LMS, sensors.HOKUYO_URG, sensors.RPLIDAR_A2], ids=lambda s: s.name)
def test_recovers_a_known_motion_from_a_perturbed_guess(sensor) -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensor, path[0], path[1], seed=2)
    result = plicp_points(ref, cur, truth @ SE2(-0.09, 0.08, math.radians(-4.5)))
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.02 and dr < 0.2, (dt, dr)
    assert 0.5 < result.score <= 1.0
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0)
    # matched_ref is the foot of the perpendicular: residuals are the distances to it
    moved = result.T_ref_cur.apply(result.matched_cur)
    assert np.allclose(np.linalg.norm(moved - result.matched_ref, axis=1), result.residuals)


def test_unordered_reference_works_like_a_submap() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.HOKUYO_URG, path[0], path[1], seed=4)
    shuffled = ref[np.random.default_rng(0).permutation(ref.shape[0])]
    result = PlIcpMatcher(shuffled, ordered=False).match(cur, truth @ SE2(0.05, -0.05, 0.05))
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.02 and dr < 0.2


def test_corridor_is_flagged_degenerate() -> None:
    ref, cur, truth = laser_pair(
        sensors.HOKUYO_URG, SE2(10.0, 0.0, 0.0), SE2(10.2, 0.02, 0.02), world=worlds.corridor()
    )
    result = plicp_points(ref, cur, truth @ SE2(0.1, 0.03, 0.02))
    assert result.degenerate
    assert math.sqrt(result.covariance[0, 0]) > 0.5
    # across the corridor and in rotation it is still well determined
    assert abs(truth.between(result.T_ref_cur).y) < 0.01
    assert math.sqrt(result.covariance[1, 1]) < 0.05


def test_office_is_not_degenerate() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.SICK_LMS, path[0], path[1])
    assert not plicp_points(ref, cur, truth).degenerate


def test_bad_input_raises() -> None:
    good = _square_room()
    with pytest.raises(MatchError, match="NaN"):
        plicp_points(good, np.full((30, 2), np.inf))
    with pytest.raises(MatchError, match="at least"):
        plicp_points(good[:2], good)
    with pytest.raises(ConfigError, match="line_model"):
        PlIcpConfig(line_model="plane")
