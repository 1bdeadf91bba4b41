"""The 2D scan registry: format detection by suffix and content, errors, and every real file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.carmen import write_carmen
from lidarslam.io.hokuyo_dat import write_hokuyo_dat
from lidarslam.io.readers import SCAN_READERS
from lidarslam.io.registry import detect_format, iter_scans, read_scans
from lidarslam.io.rosbag.scans import write_rosbag
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.types import LaserScan


def _scans(sensor: sensors.SensorModel = sensors.SICK_LMS, n: int = 4) -> list[LaserScan]:
    return simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(1))


def _hokuyo(path: Path) -> Path:
    n = 3
    write_hokuyo_dat(path, 1000 * np.arange(n), np.arange(n), np.arange(n), np.full((n, 682), 900))
    return path


def _ydlidar(path: Path) -> Path:
    path.write_text("0.0, 0.0, 0.1, 1.0, 2.0, 0.0, 1.5\n1.0, 2.0, 0.1, 1.0, 2.0, 3.0, 1.5\n")
    return path


def test_each_format_is_detected(tmp_path: Path) -> None:
    write_carmen(tmp_path / "a.clf", _scans())
    write_carmen(tmp_path / "b.log.gz", _scans())
    write_rosbag(tmp_path / "c.bag", _scans(sensors.HOKUYO_URG))
    write_rosbag(tmp_path / "d", _scans(sensors.HOKUYO_URG))
    expected = {
        "a.clf": "carmen",
        "b.log.gz": "carmen",
        "c.bag": "rosbag1",
        "d": "rosbag2",
        "e.dat": "hokuyo_dat",
        "f.dat": "ydlidar_dat",
    }
    _hokuyo(tmp_path / "e.dat")
    _ydlidar(tmp_path / "f.dat")
    for name, fmt in expected.items():
        assert detect_format(tmp_path / name) == fmt, name
        assert all(isinstance(s, LaserScan) for s in read_scans(tmp_path / name))
    db3 = next((tmp_path / "d").glob("*.db3"))
    assert detect_format(db3) == "rosbag2" and len(read_scans(db3)) == 4


def test_content_beats_a_misleading_suffix(tmp_path: Path) -> None:
    write_carmen(tmp_path / "log.clf", _scans())
    shutil.copy(tmp_path / "log.clf", tmp_path / "carmen.dat")
    assert detect_format(tmp_path / "carmen.dat") == "carmen"
    _hokuyo(tmp_path / "urg.txt")
    assert detect_format(tmp_path / "urg.txt") == "hokuyo_dat"
    write_rosbag(tmp_path / "x.bag", _scans(sensors.HOKUYO_URG))
    shutil.copy(tmp_path / "x.bag", tmp_path / "bag.log")
    assert detect_format(tmp_path / "bag.log") == "rosbag1"
    assert len(read_scans(tmp_path / "bag.log")) == 4


def test_unknown_empty_and_missing_files(tmp_path: Path) -> None:
    junk = tmp_path / "junk.dat"
    junk.write_bytes(b"\x00\x01binary stuff\xff" * 50)
    with pytest.raises(ReaderError, match=r"junk\.dat: unknown 2D scan format .*suffix '\.dat'"):
        read_scans(junk)
    other = tmp_path / "notes.xyz"
    other.write_text("just some words\n")
    with pytest.raises(ReaderError, match=r"notes\.xyz: unknown 2D scan format"):
        read_scans(other)
    empty = tmp_path / "empty.clf"
    empty.write_text("")
    with pytest.raises(ReaderError, match="empty"):
        read_scans(empty)
    with pytest.raises(ReaderError, match="no such file"):
        read_scans(tmp_path / "missing.clf")
    with pytest.raises(ReaderError, match="unknown reader 'nope'"):
        read_scans(junk, format="nope")


def test_format_override_and_options_reach_the_reader(tmp_path: Path) -> None:
    path = tmp_path / "a.clf"
    write_carmen(path, _scans())
    with pytest.raises(ReaderError, match=r"line 1: a Hokuyo scan needs"):
        read_scans(path, format="hokuyo_dat")
    scans = read_scans(path, range_max=3.0)
    assert all(s.range_max < 3.0 for s in scans)
    assert iter(iter_scans(path)) is not None and len(list(iter_scans(path))) == 4
    assert set(SCAN_READERS) == {"carmen", "rosbag1", "rosbag2", "hokuyo_dat", "ydlidar_dat"}


REAL = [
    ("mit-csail/mit-csail.clf", "carmen", 1988, 361),
    ("sick-laserazos/laserazosSM3.log", "carmen", 778, 361),
    ("radish-corrected/csail-corrected.log.gz", "carmen", 406, 361),
    ("radish-corrected/edmonton-corrected.log.gz", "carmen", 340, 180),
    ("radish-corrected/freiburg-101-corrected.log.gz", "carmen", 292, 360),
    ("radish-corrected/orebro-corrected.log.gz", "carmen", 237, 181),
    ("radish-corrected/aces-corrected.log.gz", "carmen", 440, 180),
    ("radish-corrected/fhw-corrected.log.gz", "carmen", 488, 180),
    ("radish-corrected/intel-corrected.log.gz", "carmen", 910, 180),
    ("radish-corrected/freiburg-079-corrected.log.gz", "carmen", 4791, 360),
    ("hokuyo-urg-mines/exp1.dat", "hokuyo_dat", 756, 682),
    ("hokuyo-rosbag1/demo.bag", "rosbag1", 360, 681),
    ("ydlidar-x4/run-193828.dat", "ydlidar_dat", 213, None),
    ("ydlidar-x4/run-194250.dat", "ydlidar_dat", 520, None),
]


@pytest.mark.parametrize(("rel", "fmt", "count", "beams"), REAL)
def test_every_real_file(shared_data: Path, rel: str, fmt: str, count: int, beams: int | None) -> None:
    path = shared_data / "lidar2d" / rel
    if not path.exists():
        pytest.skip(f"{path} is absent")
    assert detect_format(path) == fmt
    scans = read_scans(path)
    assert len(scans) == count
    if beams is not None:
        assert {s.beam_count for s in scans} == {beams}
    valid = np.concatenate([s.ranges[s.valid_mask()] for s in scans])
    assert valid.min() > 0.0 and valid.max() < 82.0
    assert all(s.odom is not None for s in scans) or fmt == "rosbag1"


def test_no_unlisted_real_file(shared_data: Path) -> None:
    """Every scan file in ../shared/data/lidar2d is covered above (new data gets a test)."""
    root = shared_data / "lidar2d"
    if not root.exists():
        pytest.skip(f"{root} is absent")
    listed = {rel for rel, *_ in REAL}
    found = {
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.is_file() and p.suffix not in (".md", ".txt", ".relations", ".png")
    }
    assert found <= listed, found - listed
