"""CARMEN logs: FLASER / ROBOTLASER1 / RAWLASER1 + ODOM roundtrips, no-return detection, bad input, real logs."""

from __future__ import annotations

import gzip
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.geometry import SE2
from lidarslam.io.carmen import detect_max_reading, read_carmen, write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.types import LaserScan


def _sim_scans(sensor: sensors.SensorModel, n: int = 12) -> list[LaserScan]:
    return simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(3))


def _assert_same_scans(got: list[LaserScan], want: list[LaserScan], *, with_odom: bool = True) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g.angles, w.angles, atol=1e-8)
        assert np.array_equal(g.valid_mask(), w.valid_mask())
        np.testing.assert_allclose(g.ranges[g.valid_mask()], w.ranges[w.valid_mask()], rtol=1e-8)
        assert g.stamp == pytest.approx(w.stamp, abs=1e-6)
        for a, b in ((g.pose, w.pose), (g.odom, w.odom if with_odom else w.pose)):
            assert a is not None and b is not None
            np.testing.assert_allclose(a.as_vector(), b.as_vector(), atol=1e-6)


@pytest.mark.parametrize("name", ["sim.clf", "sim.log.gz"])
def test_flaser_roundtrip(tmp_path: Path, name: str) -> None:
    scans = _sim_scans(sensors.SICK_LMS)
    path = tmp_path / name
    assert write_carmen(path, scans) == len(scans)
    assert path.read_bytes()[:2] == (b"\x1f\x8b" if name.endswith(".gz") else b"# ")
    back = read_carmen(path)
    _assert_same_scans(back, scans)
    assert back[0].T_base_laser == SE2.identity()


def test_robotlaser1_roundtrip_keeps_mounting_and_invalid_beams(tmp_path: Path) -> None:
    sensor = sensors.HOKUYO_URG.with_(T_base_laser=SE2(0.145, 0.0, 0.0))
    scans = _sim_scans(sensor)
    assert any(not s.valid_mask().all() for s in scans)  # some beams see nothing within 5.6 m
    path = tmp_path / "urg.clf"
    write_carmen(path, scans)
    assert path.read_text().splitlines()[2].startswith("ROBOTLASER1 ")
    back = read_carmen(path)
    _assert_same_scans(back, scans, with_odom=False)  # ROBOTLASER1 holds one robot pose: odom == pose
    np.testing.assert_allclose(back[0].T_base_laser.as_vector(), [0.145, 0.0, 0.0], atol=1e-7)
    assert back[0].range_max < 5.6  # a reading of exactly the max range is a no-return


def test_rawlaser_odometry_is_interpolated_from_odom_lines(tmp_path: Path) -> None:
    path = tmp_path / "raw.log"
    path.write_text(
        "ODOM 0.0 0.0 3.0 0 0 0 10.0 host 10.0\n"
        "RAWLASER1 0 -1.5708 3.14159 0.0174533 50.0 0.01 0 4 1.0 2.0 50.0 3.0 0 10.5 host 10.5\n"
        "ODOM 1.0 2.0 -3.0 0 0 0 11.0 host 11.0\n"
    )
    (scan,) = read_carmen(path)
    assert scan.odom is not None and scan.pose is None
    assert (scan.odom.x, scan.odom.y) == pytest.approx((0.5, 1.0))
    # halfway from 3.0 to -3.0 rad the short way round, through pi
    assert abs(abs(scan.odom.theta) - (3.0 + (2 * math.pi - 6.0) / 2)) < 1e-9
    assert scan.valid_mask().tolist() == [True, True, False, True]
    np.testing.assert_allclose(np.diff(scan.angles), 0.0174533)


def _flaser_line(ranges: list[float], stamp: float) -> str:
    r = " ".join(f"{v:.2f}" for v in ranges)
    return f"FLASER {len(ranges)} {r} 1 2 0.5 1.1 2.1 0.4 {stamp} host {stamp}\n"


def test_no_return_spike_is_detected_and_invalid(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    lines = []
    for k in range(40):
        r = rng.uniform(0.5, 30.0, 181)
        r[rng.random(181) < 0.1] = 81.91
        lines.append(_flaser_line(r.tolist(), 100.0 + 0.2 * k))
    path = tmp_path / "spike.clf"
    path.write_text("".join(lines))
    scans = read_carmen(path)
    assert all(scan.range_max < 81.91 for scan in scans)
    assert not any(np.any(s.ranges[s.valid_mask()] >= 81.9) for s in scans)
    assert scans[0].pose == SE2(1, 2, 0.5) and scans[0].odom == SE2(1.1, 2.1, 0.4)
    # without a spike the largest readings are real returns
    assert detect_max_reading(rng.uniform(0.5, 8.0, 10000)) is None
    assert read_carmen(path, range_max=20.0)[0].range_max < 20.0


def test_laser_message_selection(tmp_path: Path) -> None:
    path = tmp_path / "both.clf"
    write_carmen(path, _sim_scans(sensors.SICK_LMS, 3) + _sim_scans(sensors.HOKUYO_URG, 2))
    assert [s.beam_count for s in read_carmen(path)] == [361] * 3
    assert [s.beam_count for s in read_carmen(path, laser="ROBOTLASER1")] == [682] * 2
    with pytest.raises(ReaderError, match="no RAWLASER1"):
        read_carmen(path, laser="RAWLASER1")
    with pytest.raises(ReaderError, match="unknown CARMEN laser"):
        read_carmen(path, laser="SONAR")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("PARAM a b\nFLASER 4 1 2 3 4 0 0 0 0 0\n", r"line 2: FLASER with 4 beams needs 13 fields, has 11"),
        ("FLASER 3 1.0 x 1.0 0 0 0 0 0 0 5.0 h 5.0\n", r"line 1: FLASER range field 3 is 'x', not a number"),
        ("FLASER three 1 2 3\n", r"line 1: FLASER beam count is 'three'"),
        ("FLASER 2 1 1 0 0 zero 0 0 0 1 h 1\n", r"line 1: FLASER pose/timestamp field 6 is 'zero'"),
        ("PARAM a b\nPARAM c d\n", r"no FLASER / ROBOTLASER1 / RAWLASER1 laser messages"),
        ("FLASER 2 1 1 0 0 0 0 0 0 1 h 1\n3.0 4.0 5.0\n", r"line 2: '3.0' is not a CARMEN message"),
        ("ODOM 1 2\n", r"line 1: ODOM needs 8 fields"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.clf"
    path.write_text(text)
    with pytest.raises(ReaderError, match=message) as info:
        read_carmen(path)
    assert str(path) in str(info.value)


def test_truncated_gzip_is_a_reader_error(tmp_path: Path) -> None:
    full = tmp_path / "full.log.gz"
    write_carmen(full, _sim_scans(sensors.SICK_LMS, 30))
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(ReaderError, match=r"cut\.log\.gz: line \d+: compressed data truncated or corrupt"):
        read_carmen(cut)
    corrupt = tmp_path / "corrupt.log.gz"
    data = bytearray(full.read_bytes())
    data[200:220] = b"\x00" * 20
    corrupt.write_bytes(bytes(data))
    with pytest.raises(ReaderError, match="corrupt"):
        read_carmen(corrupt)


# --- real logs --------------------------------------------------------------------------------------------


def test_mit_csail_log(shared_data: Path) -> None:
    path = shared_data / "lidar2d" / "mit-csail" / "mit-csail.clf"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_carmen(path)
    assert len(scans) == 1988
    assert {s.beam_count for s in scans} == {361}
    valid = np.concatenate([s.ranges[s.valid_mask()] for s in scans])
    assert valid.max() < 81.0 and valid.min() > 0.0  # the 81.91 m no-return readings are invalid
    assert 0.9 < np.mean([s.valid_mask().mean() for s in scans]) < 1.0
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0.1)
    assert scans[0].odom is not None and scans[0].pose is not None


@pytest.mark.parametrize(
    ("name", "count", "beams"),
    [
        ("csail-corrected.log.gz", 406, 361),
        ("edmonton-corrected.log.gz", 340, 180),
        ("freiburg-101-corrected.log.gz", 292, 360),
        ("orebro-corrected.log.gz", 237, 181),
    ],
)
def test_radish_corrected_logs(shared_data: Path, name: str, count: int, beams: int) -> None:
    path = shared_data / "lidar2d" / "radish-corrected" / name
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_carmen(path)
    assert len(scans) == count and {s.beam_count for s in scans} == {beams}
    assert all(s.pose is not None for s in scans)
    steps = [a.pose.between(b.pose).translation_norm for a, b in itertools.pairwise(scans)]  # type: ignore[union-attr]
    assert max(steps) < 5.0  # sparse (up to 3.3 m apart in orebro) but no jumps
    assert all(s.range_max < 82.0 for s in scans)


def test_sick_laserazos_log(shared_data: Path) -> None:
    path = shared_data / "lidar2d" / "sick-laserazos" / "laserazosSM3.log"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    scans = read_carmen(path)
    assert len(scans) == 778 and {s.beam_count for s in scans} == {361}
    nan_beams = sum(int(np.isnan(s.ranges).sum()) for s in scans)
    assert nan_beams > 1000  # this log writes no-returns as NaN
    assert all(np.all(s.ranges[s.valid_mask()] < 8.0) for s in scans)


def test_gzip_reader_reads_the_same_as_plain(tmp_path: Path) -> None:
    scans = _sim_scans(sensors.SICK_LMS, 5)
    plain, packed = tmp_path / "a.clf", tmp_path / "a.clf.gz"
    write_carmen(plain, scans)
    with gzip.open(packed, "wb") as fh:
        fh.write(plain.read_bytes())
    a, b = read_carmen(plain), read_carmen(packed)
    assert all(np.array_equal(x.ranges, y.ranges, equal_nan=True) for x, y in zip(a, b, strict=True))
