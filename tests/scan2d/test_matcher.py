"""The single match() entry: every method on one scan pair, the registry, bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lidarslam.errors import ConfigError, LidarSlamError, MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d import match
from lidarslam.scan2d.icp import IcpConfig
from lidarslam.scan2d.matcher import METHODS
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.types import LaserScan

MOUNT = SE2(0.2, -0.05, math.radians(3.0))  # the laser off the base's centre: transforms are laser to laser


@pytest.fixture(scope="module")
def scan_pair() -> tuple[LaserScan, LaserScan, SE2]:
    sensor = dataclasses.replace(sensors.SICK_LMS, T_base_laser=MOUNT)
    path = worlds.office_path(3)
    rng = np.random.default_rng(11)
    world = worlds.office()
    ref = simulate_scan(world, sensor, path[0], rng)
    cur = simulate_scan(world, sensor, path[1], rng)
    truth = (path[0] @ MOUNT).between(path[1] @ MOUNT)
    return ref, cur, truth


@pytest.mark.parametrize("method", ["features", "icp", "plicp", "csm"])
def test_every_method_recovers_the_laser_motion(method: str, scan_pair) -> None:
    ref, cur, truth = scan_pair
    result = match(ref, cur, method=method, initial=truth @ SE2(0.06, -0.05, math.radians(3.0)))
    assert result.method == method
    e = truth.between(result.T_ref_cur)
    # ICP (point to point) is the weakest on 0.5 deg SICK sampling; the others are sub-centimetre here
    tolerance_m = 0.05 if method == "icp" else 0.02
    assert e.translation_norm < tolerance_m and abs(math.degrees(e.theta)) < 1.0, e
    assert result.covariance.shape == (3, 3)
    assert 0.0 <= result.score <= 1.0


def test_registry_lists_the_methods() -> None:
    assert set(METHODS) == {"features", "icp", "plicp", "csm"}


def test_unknown_method_names_the_valid_ones(scan_pair) -> None:
    ref, cur, _ = scan_pair
    with pytest.raises(MatchError, match=r"'ndt'.*features, icp, plicp, csm"):
        match(ref, cur, method="ndt")


def test_config_of_another_method_is_refused(scan_pair) -> None:
    ref, cur, _ = scan_pair
    with pytest.raises(ConfigError, match="PlIcpConfig"):
        match(ref, cur, method="plicp", config=IcpConfig())


def test_config_is_passed_through(scan_pair) -> None:
    ref, cur, truth = scan_pair
    result = match(ref, cur, method="icp", initial=truth, config=IcpConfig(max_iterations=1))
    assert result.iterations == 1


@pytest.mark.parametrize("method", ["icp", "plicp", "csm"])
def test_scans_without_enough_returns_raise(method: str, scan_pair) -> None:
    ref, _, _ = scan_pair
    empty = LaserScan.from_fov(np.full(181, np.inf), -math.pi / 2, math.radians(1.0), range_max=30.0)
    nan = LaserScan.from_fov(np.full(181, np.nan), -math.pi / 2, math.radians(1.0), range_max=30.0)
    few = LaserScan.from_fov(np.r_[np.ones(3), np.zeros(178)], -math.pi / 2, math.radians(1.0), range_max=30.0)
    for bad in (empty, nan, few):
        with pytest.raises(MatchError, match="valid returns"):
            match(ref, bad, method=method)
        with pytest.raises(MatchError, match="reference scan"):
            match(bad, ref, method=method)


def test_features_method_reports_bad_scans_as_lidarslam_errors(scan_pair) -> None:
    ref, _, _ = scan_pair
    empty = LaserScan.from_fov(np.full(181, np.inf), -math.pi / 2, math.radians(1.0), range_max=30.0)
    with pytest.raises(LidarSlamError):
        match(ref, empty, method="features")


def test_wrong_argument_types_raise(scan_pair) -> None:
    ref, cur, _ = scan_pair
    with pytest.raises(MatchError, match="LaserScan"):
        match(ref, np.zeros((10, 2)), method="icp")  # type: ignore[arg-type]
    with pytest.raises(MatchError, match="initial"):
        match(ref, cur, method="csm", initial=(0.0, 0.0, 0.0))  # type: ignore[arg-type]


@pytest.mark.realdata
@pytest.mark.parametrize("method", ["icp", "plicp", "csm"])
def test_baselines_on_a_real_pair(method: str, shared_data) -> None:
    from lidarslam.io.registry import read_scans

    path = shared_data / "lidar2d" / "radish-corrected" / "freiburg-101-corrected.log.gz"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_scans(path)
    ref, cur = scans[10], scans[11]
    # the SLAM-corrected poses are good to a few centimetres
    truth = (ref.pose @ ref.T_base_laser).between(cur.pose @ cur.T_base_laser)
    result = match(ref, cur, method=method, initial=truth @ SE2(0.08, -0.06, math.radians(4.0)))
    e = truth.between(result.T_ref_cur)
    assert e.translation_norm < 0.03 and abs(math.degrees(e.theta)) < 0.5, e
    assert result.converged and not result.degenerate
