"""Hokuyo URG .dat logs: wheel-tick odometry against the analytic differential drive, ranges, bad input."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.geometry import SE2
from lidarslam.io.hokuyo_dat import HokuyoDatConfig, read_hokuyo_dat, urg_angles, write_hokuyo_dat

TICK_M = 2.0 * math.pi * 0.077 / 4000.0


def _write(path: Path, left: list[int], right: list[int], ranges_mm: np.ndarray | None = None) -> None:
    n = len(left)
    rows = ranges_mm if ranges_mm is not None else np.full((n, 682), 1500, dtype=np.int64)
    stamps = 1_000_000 + 100_000 * np.arange(n)
    write_hokuyo_dat(path, stamps, np.array(left), np.array(right), rows)


def test_straight_and_turning_odometry(tmp_path: Path) -> None:
    path = tmp_path / "drive.dat"
    # 2 steps straight (1000 ticks each wheel), then turn on the spot by +-500 ticks
    _write(path, [100, 1100, 2100, 1600], [200, 1200, 2200, 2700])
    scans = read_hokuyo_dat(path)
    odom = [s.odom for s in scans]
    assert odom[0] == SE2.identity()
    assert odom[2] is not None and odom[2].x == pytest.approx(2000 * TICK_M) and abs(odom[2].y) < 1e-12
    turn = (500 + 500) * TICK_M / (2 * 0.165)
    assert odom[3] is not None
    assert odom[3].theta == pytest.approx(turn) and odom[3].x == pytest.approx(2000 * TICK_M)
    assert [s.stamp for s in scans] == pytest.approx([1.0, 1.1, 1.2, 1.3])
    assert scans[0].T_base_laser == SE2(0.145, 0.0, 0.0)


def test_arc_odometry_matches_the_circle(tmp_path: Path) -> None:
    # constant wheel speeds drive a circle of radius R = b (vr + vl) / (vr - vl)
    dl, dr, steps = 300, 500, 40
    path = tmp_path / "arc.dat"
    _write(path, [dl * k for k in range(steps + 1)], [dr * k for k in range(steps + 1)])
    last = read_hokuyo_dat(path)[-1].odom
    assert last is not None
    radius = 0.165 * (dr + dl) / (dr - dl)
    theta = steps * (dr - dl) * TICK_M / (2 * 0.165)
    assert last.theta == pytest.approx(math.remainder(theta, 2 * math.pi), abs=1e-9)
    assert last.x == pytest.approx(radius * math.sin(theta), abs=1e-9)  # steps are integrated as exact arcs
    assert last.y == pytest.approx(radius * (1 - math.cos(theta)), abs=1e-9)


def test_ranges_in_millimetres_and_no_return(tmp_path: Path) -> None:
    rows = np.full((2, 682), 2000, dtype=np.int64)
    rows[0, :10] = 0
    rows[1, 5] = 7  # an error code below 20 mm
    path = tmp_path / "r.dat"
    _write(path, [0, 0], [0, 0], rows)
    a, b = read_hokuyo_dat(path)
    assert a.beam_count == 682 and a.ranges[20] == pytest.approx(2.0)
    assert not a.valid_mask()[:10].any() and a.valid_mask()[10:].all()
    assert not b.valid_mask()[5]
    np.testing.assert_allclose(a.angles, urg_angles())
    assert a.angles[-1] - a.angles[0] == pytest.approx(681 * 2 * math.pi / 1024)
    assert a.angles[0] == pytest.approx(-a.angles[-1])


def test_config_changes_the_robot(tmp_path: Path) -> None:
    path = tmp_path / "c.dat"
    _write(path, [0, 4000], [0, 4000])
    cfg = HokuyoDatConfig(wheel_radius_m=0.1, ticks_per_turn=4000.0)
    odom = read_hokuyo_dat(path, config=cfg)[-1].odom
    assert odom is not None and odom.x == pytest.approx(2 * math.pi * 0.1)


def test_bad_lines(tmp_path: Path) -> None:
    path = tmp_path / "bad.dat"
    _write(path, [0, 1, 2], [0, 1, 2])
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1][:200], lines[2]]) + "\n")
    with pytest.raises(ReaderError, match=r"bad\.dat: line 2: a Hokuyo scan needs 686 fields"):
        read_hokuyo_dat(path)
    tokens = lines[2].split(" ")
    tokens[40] = "12a"
    path.write_text("\n".join([lines[0], " ".join(tokens)]) + "\n")
    with pytest.raises(ReaderError, match=r"line 2: Hokuyo range field \d+ is '12a'"):
        read_hokuyo_dat(path)
    path.write_text("")
    with pytest.raises(ReaderError, match="no scans"):
        read_hokuyo_dat(path)


def test_real_mines_log(shared_data: Path) -> None:
    path = shared_data / "lidar2d" / "hokuyo-urg-mines" / "exp1.dat"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_hokuyo_dat(path)
    assert len(scans) == 756 and {s.beam_count for s in scans} == {682}
    assert {s.time_increment for s in scans} == {0.1 / 1024}  # the URG-04LX's 100 ms turn of 1024 steps
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0)
    valid = np.concatenate([s.ranges[s.valid_mask()] for s in scans])
    assert valid.min() >= 0.02 and valid.max() <= 5.6
    assert 0.2 < np.mean([s.valid_mask().mean() for s in scans]) < 0.9  # "about 4 m usable": many zeros
    odom = [s.odom for s in scans]
    steps = [a.between(b).translation_norm for a, b in itertools.pairwise(odom)]  # type: ignore[union-attr]
    assert max(steps) < 0.2 and 5.0 < sum(steps) < 100.0
