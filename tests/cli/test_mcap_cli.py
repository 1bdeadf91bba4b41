"""``slam2d --mcap`` and ``map3d --mcap``: the run as MCAP, read back with the mcap reader (and rosbags for
``--mcap-encoding ros2``); on a real ROS1 bag and ARKit capture when ../shared/data is there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.io.carmen import write_carmen
from lidarslam.io.mcap_run import describe_mcap
from lidarslam.io.registry import read_scans
from lidarslam.io.stray import write_stray
from lidarslam.io.tum import read_tum
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.sim.depth_camera import synthetic_frames

SHARED_DATA = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data").resolve()


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, the test skipped with a reason when it is absent (not imported from conftest:
    run beside tests/service, ``conftest`` names that folder's)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent")
    return path


def _counts(path: Path) -> dict[str, tuple[str, int]]:
    return {c.topic: (c.schema, c.messages) for c in describe_mcap(path, validate=True)[1]}


@pytest.fixture(scope="module")
def office_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(40), np.random.default_rng(4))
    log = tmp_path_factory.mktemp("mcap2d") / "office.log"
    write_carmen(log, scans)
    return log


@pytest.mark.parametrize("encoding", ["foxglove", "ros2"])
def test_slam2d_mcap(office_log: Path, tmp_path: Path, encoding: str) -> None:
    mcap = tmp_path / "run.mcap"
    assert main(["slam2d", str(office_log), "--out", str(tmp_path / "out"), "--json", "--mcap", str(mcap),
                 "--mcap-encoding", encoding]) == 0
    n = len(read_tum(tmp_path / "out" / "trajectory.tum"))
    counts = _counts(mcap)
    scan, grid = ("foxglove.LaserScan", "foxglove.Grid") if encoding == "foxglove" else \
        ("sensor_msgs/msg/LaserScan", "nav_msgs/msg/OccupancyGrid")
    assert counts["/scan"] == (scan, n) and counts["/tf"][1] == n and counts["/map"] == (grid, 1)
    assert set(counts) == {"/scan", "/tf", "/tf_static", "/trajectory", "/map", "/map_points", "/loop_closures"}
    if encoding == "ros2":
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        with AnyReader([mcap], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as bag:
            conn = next(c for c in bag.connections if c.topic == "/trajectory")
            _, _, raw = next(bag.messages(connections=[conn]))
            assert len(bag.deserialize(raw, conn.msgtype).poses) == n


def test_map3d_mcap_and_a_bad_encoding(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capture = tmp_path / "room"
    write_stray(capture, synthetic_frames(20, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    mcap = tmp_path / "run3d.mcap"
    assert main(["map3d", str(capture), "--out", str(tmp_path / "out"), "--json", "--mesh", "--mcap", str(mcap)]) == 0
    counts = _counts(mcap)
    assert counts["/mesh"] == ("foxglove.SceneUpdate", 1)
    assert counts["/tf"] == ("foxglove.FrameTransforms", 20)
    assert counts["/points"][0] == "foxglove.PointCloud" and counts["/points"][1] >= 1
    assert counts["/map_points"] == ("foxglove.PointCloud", 1) and "/scan" not in counts
    capsys.readouterr()
    assert main(["map3d", str(capture), "--out", str(tmp_path / "o2"), "--mcap", str(mcap),
                 "--mcap-encoding", "json"]) == 1
    assert "--mcap-encoding" in capsys.readouterr().err


@pytest.mark.realdata
def test_a_real_ros1_bag_becomes_a_ros2_mcap(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = shared_path("lidar2d", "hokuyo-rosbag1", "demo.bag")
    mcap = tmp_path / "demo.mcap"
    assert main(["slam2d", str(bag), "--out", str(tmp_path / "demo"), "--json", "--mcap", str(mcap),
                 "--mcap-encoding", "ros2"]) == 0
    n = len(read_tum(tmp_path / "demo" / "trajectory.tum"))
    assert _counts(mcap)["/scan"] == ("sensor_msgs/msg/LaserScan", n)
    with AnyReader([mcap], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conn = next(c for c in reader.connections if c.topic == "/scan")
        _, _, raw = next(reader.messages(connections=[conn]))
        msg = reader.deserialize(raw, conn.msgtype)
    assert len(msg.ranges) == 681  # the Hokuyo's beams (README of the data)
    first = next(iter(read_scans(bag)))
    # the bag's beam timing and its first scan's own stamp (its first beam), not the trajectory's sweep-end stamp
    assert msg.time_increment == pytest.approx(first.time_increment) and msg.time_increment > 0
    assert msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec == pytest.approx(first.stamp, abs=1e-6)


@pytest.mark.realdata
def test_a_real_arkit_capture_as_mcap(tmp_path: Path) -> None:
    capture = shared_path("depth", "arkit-raw-object")
    mcap = tmp_path / "object.mcap"
    assert main(["map3d", str(capture), "--out", str(tmp_path / "object"), "--json", "--mcap", str(mcap)]) == 0
    counts = _counts(mcap)
    assert counts["/tf"] == ("foxglove.FrameTransforms", len(read_tum(tmp_path / "object" / "trajectory.tum")))
    assert counts["/points"][1] >= 1 and counts["/map_points"] == ("foxglove.PointCloud", 1)
