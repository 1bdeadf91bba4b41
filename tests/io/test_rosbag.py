"""ROS1/ROS2 bags: roundtrips through rosbags' writers, the record-scan fallback, bad input, the real bag."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.rosbag.records import ROS1_MAGIC, scan_ros1_records
from lidarslam.io.rosbag.scans import LASERSCAN, read_rosbag, write_rosbag
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.types import LaserScan


def _scans(n: int = 15) -> list[LaserScan]:
    out = simulate_sequence(worlds.office(), sensors.HOKUYO_URG, worlds.office_path(n), np.random.default_rng(9))
    return [
        LaserScan(ranges=s.ranges, angles=s.angles, stamp=1_600_000_000.0 + s.stamp, range_min=s.range_min,
                  range_max=s.range_max, time_increment=0.1 / 1024)
        for s in out
    ]  # fmt: skip


def _assert_same(got: list[LaserScan], want: list[LaserScan]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g.ranges, w.ranges, rtol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(g.angles, w.angles, atol=1e-6)
        assert g.stamp == pytest.approx(w.stamp, abs=2e-6)
        assert g.range_min == pytest.approx(w.range_min, rel=1e-6)
        assert g.range_max == pytest.approx(w.range_max, rel=1e-6)
        assert np.array_equal(g.valid_mask(), w.valid_mask())
        assert g.time_increment == pytest.approx(w.time_increment, rel=1e-6)  # the beams' timing survives


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_ros1_roundtrip(tmp_path: Path, compression: str | None) -> None:
    scans = _scans()
    path = tmp_path / "scans.bag"
    assert write_rosbag(path, scans, compression=compression) == len(scans)
    _assert_same(read_rosbag(path), scans)
    # the fallback record scan finds the same messages as rosbags' indexed reader
    raw = scan_ros1_records(path)
    assert len(raw) == len(scans) and {m.msgtype for m in raw} == {LASERSCAN} and {m.topic for m in raw} == {"/scan"}


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_roundtrip(tmp_path: Path, storage: str) -> None:
    scans = _scans()
    folder = tmp_path / "bag2"
    write_rosbag(folder, scans, storage=storage, topic="/front/scan")
    _assert_same(read_rosbag(folder), scans)
    storage_file = next(folder.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    _assert_same(read_rosbag(storage_file, topic="/front/scan"), scans)


def _break_index(path: Path) -> None:
    """Inflate the first index-data record's declared length, as in hokuyo-rosbag1/demo.bag."""
    buf = bytearray(path.read_bytes())
    pos = len(ROS1_MAGIC)
    while pos < len(buf):
        (hlen,) = struct.unpack_from("<I", buf, pos)
        header = bytes(buf[pos + 4 : pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        if b"op=\x04" in header:
            struct.pack_into("<I", buf, pos + 4 + hlen, dlen + 2224)
            path.write_bytes(bytes(buf))
            return
        pos += 8 + hlen + dlen
    raise AssertionError("no index record")


def test_broken_ros1_index_is_read_by_the_record_scan(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Reader

    scans = _scans()
    path = tmp_path / "broken.bag"
    write_rosbag(path, scans, compression="bz2")
    _break_index(path)
    with pytest.raises(Exception), Reader(path):  # noqa: B017 - rosbags fails in assorted ways
        pass
    _assert_same(read_rosbag(path), scans)


def test_truncated_ros1_bag_names_the_byte(tmp_path: Path) -> None:
    path = tmp_path / "cut.bag"
    write_rosbag(path, _scans())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReaderError, match=r"cut\.bag: byte \d+: record (data|truncated)"):
        read_rosbag(path)


def test_not_a_bag_and_topic_errors(tmp_path: Path) -> None:
    fake = tmp_path / "fake.bag"
    fake.write_bytes(b"hello, not a bag\n" * 10)
    with pytest.raises(ReaderError, match=r"fake\.bag: not a ROS1 bag"):
        read_rosbag(fake)
    good = tmp_path / "good.bag"
    write_rosbag(good, _scans(3))
    with pytest.raises(ReaderError, match=r"no topic '/nope'; topics: /scan"):
        read_rosbag(good, topic="/nope")
    with pytest.raises(ReaderError, match="no such bag"):
        read_rosbag(tmp_path / "missing.bag")
    lonely = tmp_path / "lonely.db3"
    lonely.write_bytes(b"SQLite format 3\x00")
    with pytest.raises(ReaderError, match=r"metadata\.yaml"):
        read_rosbag(lonely)


def test_real_hokuyo_bag(shared_data: Path) -> None:
    from rosbags.rosbag1 import Reader

    path = shared_data / "lidar2d" / "hokuyo-rosbag1" / "demo.bag"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    with pytest.raises(AssertionError), Reader(path):  # the broken index that the record scan works around
        pass
    scans = read_rosbag(path)
    assert len(scans) == 360
    assert {s.beam_count for s in scans} == {681}
    assert scans[0].range_max == pytest.approx(5.6) and scans[0].range_min == pytest.approx(0.02)
    assert scans[0].time_increment == pytest.approx(0.1 / 1024)  # the driver's beam timing: a 10 Hz URG
    dt = np.diff([s.stamp for s in scans])
    assert np.all(dt > 0.09) and np.all(dt < 0.11)  # 10 Hz, no gaps
    valid = np.concatenate([s.ranges[s.valid_mask()] for s in scans])
    assert valid.min() >= 0.02 and valid.max() <= 5.6
    assert np.mean([s.valid_mask().mean() for s in scans]) > 0.8
