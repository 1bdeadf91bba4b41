"""YDLIDAR X4 .dat logs: odometry integration, per-line beam counts, bad input, the two real runs."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.ydlidar_dat import YdlidarDatConfig, read_ydlidar_dat


def _line(dist: float, dtheta: float, dt: float, ranges: list[float]) -> str:
    return ", ".join(str(v) for v in [dist, dtheta, dt, *ranges]) + "\n"


def test_odometry_and_angles(tmp_path: Path) -> None:
    path = tmp_path / "run.dat"
    path.write_text(
        _line(5.0, -700.0, 90.0, [1.0] * 400)  # the first line's motion predates the log: ignored
        + _line(100.0, 0.0, 0.1, [1.0, 0.0, 2.0, 3.0] * 100)
        + _line(0.0, 90.0, 0.1, [1.0] * 600)
        + _line(200.0, 0.0, 0.2, [11.0] * 500)
    )
    scans = read_ydlidar_dat(path)
    assert [s.beam_count for s in scans] == [400, 400, 600, 500]
    assert [s.stamp for s in scans] == pytest.approx([0.0, 0.1, 0.2, 0.4])
    odom = [s.odom for s in scans]
    assert odom[0] is not None and odom[0].as_vector() == pytest.approx([0, 0, 0])
    assert odom[1] is not None and odom[1].as_vector() == pytest.approx([0.1, 0, 0])
    assert odom[2] is not None and odom[2].as_vector() == pytest.approx([0.1, 0, math.pi / 2])
    assert odom[3] is not None and odom[3].as_vector() == pytest.approx([0.1, 0.2, math.pi / 2])
    assert scans[2].angles[150] == pytest.approx(math.pi / 2)  # 600 beams a turn
    assert scans[1].valid_mask()[:4].tolist() == [True, False, True, True]
    assert not scans[3].valid_mask().any()  # 11 m is beyond the X4's 10 m
    metres = read_ydlidar_dat(path, config=YdlidarDatConfig(distance_unit_m=1.0))
    assert metres[1].odom is not None and metres[1].odom.x == pytest.approx(100.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1.0, 2.0, 0.1\n", r"line 1: a YDLIDAR scan needs 3 motion fields"),
        ("0, 0, 0.1, 1.0\n0, 0, 0.1, 1.0, abc, 2.0\n", r"line 2: YDLIDAR field 4 is 'abc'"),
        ("0, 0, -0.1, 1.0, 1.0\n", r"line 1: YDLIDAR motion fields .* are invalid"),
        ("\n\n", "no scans"),
    ],
)
def test_bad_input(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.dat"
    path.write_text(text)
    with pytest.raises(ReaderError, match=message) as info:
        read_ydlidar_dat(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("name", "count", "rotation_only"), [("run-193828.dat", 213, False), ("run-194250.dat", 520, True)]
)
def test_real_runs(shared_data: Path, name: str, count: int, rotation_only: bool) -> None:
    path = shared_data / "lidar2d" / "ydlidar-x4" / name
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_ydlidar_dat(path)
    assert len(scans) == count
    assert min(s.beam_count for s in scans) >= 400
    assert all(np.all(np.diff(s.angles) > 0) for s in scans)
    valid = np.concatenate([s.ranges[s.valid_mask()] for s in scans])
    assert valid.size > 10 * count and valid.max() <= 10.0  # sparse: the raw lines are mostly zeros
    odom = [s.odom for s in scans]
    travel = sum(a.between(b).translation_norm for a, b in itertools.pairwise(odom))  # type: ignore[union-attr]
    if rotation_only:  # the second run only turns on the spot
        assert travel == 0.0
    else:
        assert 0.5 < travel < 5.0  # about 1 m in 30 s
