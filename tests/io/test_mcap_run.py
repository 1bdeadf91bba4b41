"""MCAP runs written and read back: the mcap reader (channels, schemas, counts, a decoded message) and, for the
ROS 2 encoding, rosbags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry.se2 import SE2
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.mcap_run import GridRecord, McapRun, ScanRecord, describe_mcap, write_mcap_run


def planar_run(n: int = 12) -> McapRun:
    stamps = 100.0 + 0.1 * np.arange(n)
    poses = [SE2(0.2 * k, 0.05 * k, 0.01 * k) for k in range(n)]
    ranges = np.linspace(1.0, 4.0, 181)
    ranges[5] = np.nan
    scans = [ScanRecord(float(t), ranges, -np.pi / 2, np.pi / 180, 0.1, 30.0) for t in stamps]
    probs = np.full((20, 30), 0.5)
    probs[3, 4] = 0.9
    seen = np.zeros((20, 30), bool)
    seen[:10] = True
    T_laser = np.eye(4)
    T_laser[0, 3] = 0.15
    return McapRun(Trajectory.from_se2(stamps, poses), scans=scans, T_body_laser=T_laser,
                   grid=GridRecord(probs, seen, 0.05, (-1.0, -0.5)),
                   map_points_m=np.random.default_rng(0).uniform(-2, 2, (50, 2)),
                   closures=(np.array([[0.0, 0.0, 0.0]]), np.array([[2.0, 0.5, 0.0]])))


def _counts(path: Path) -> dict[str, tuple[str, str, int]]:
    return {c.topic: (c.schema, c.message_encoding, c.messages) for c in describe_mcap(path, validate=True)[1]}


def test_foxglove_encoding_reads_back_with_the_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "run.mcap"
    write_mcap_run(path, planar_run())
    assert _counts(path) == {
        "/tf_static": ("foxglove.FrameTransforms", "protobuf", 1),
        "/trajectory": ("foxglove.PosesInFrame", "protobuf", 1),
        "/map": ("foxglove.Grid", "protobuf", 1),
        "/map_points": ("foxglove.PointCloud", "protobuf", 1),
        "/loop_closures": ("foxglove.SceneUpdate", "protobuf", 1),
        "/tf": ("foxglove.FrameTransforms", "protobuf", 12),
        "/scan": ("foxglove.LaserScan", "protobuf", 12),
    }
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = {ch.topic: msg for _, ch, _, msg in reader.iter_decoded_messages()}
    grid = decoded["/map"]
    assert (grid.column_count, grid.cell_size.x, grid.pose.position.x) == (30, pytest.approx(0.05), -1.0)
    cells = np.frombuffer(grid.data, np.int8).reshape(20, 30)
    assert cells[3, 4] == 90 and cells[0, 0] == 50 and cells[15, 0] == -1
    scan = decoded["/scan"]
    assert scan.frame_id == "laser" and len(scan.ranges) == 181 and np.isnan(scan.ranges[5])
    assert scan.end_angle == pytest.approx(np.pi / 2)
    tf = decoded["/tf"].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
    assert tf.translation.x == pytest.approx(0.2 * 11) and tf.timestamp.seconds == 101
    assert len(decoded["/trajectory"].poses) == 12
    line = decoded["/loop_closures"].entities[0].lines[0]
    assert [(p.x, p.y) for p in line.points] == [(0.0, 0.0), (2.0, 0.5)]


def test_ros2_encoding_is_a_ros2_bag_for_rosbags(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "run.mcap"
    write_mcap_run(path, planar_run(), encoding="ros2")
    profile, channels = describe_mcap(path)
    assert profile == "ros2"
    assert {c.schema_encoding for c in channels} == {"ros2msg"} and {c.message_encoding for c in channels} == {"cdr"}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as bag:
        types = {c.topic: c.msgtype for c in bag.connections}
        assert types == {"/tf_static": "tf2_msgs/msg/TFMessage", "/trajectory": "nav_msgs/msg/Path",
                         "/map": "nav_msgs/msg/OccupancyGrid", "/map_points": "sensor_msgs/msg/PointCloud2",
                         "/loop_closures": "visualization_msgs/msg/MarkerArray", "/tf": "tf2_msgs/msg/TFMessage",
                         "/scan": "sensor_msgs/msg/LaserScan"}
        counts = {c.topic: c.msgcount for c in bag.connections}
        durability = {c.topic: c.ext.offered_qos_profiles[0].durability.name for c in bag.connections}
        assert durability["/tf_static"] == durability["/map"] == "TRANSIENT_LOCAL" and durability["/scan"] == "VOLATILE"
        assert counts["/scan"] == counts["/tf"] == 12
        msgs = {c.topic: bag.deserialize(raw, c.msgtype) for c, _, raw in bag.messages()}
    grid = msgs["/map"]
    assert (grid.info.width, grid.info.height, grid.info.origin.position.y) == (30, 20, -0.5)
    assert grid.data.reshape(20, 30)[3, 4] == 90 and grid.data.reshape(20, 30)[15, 0] == -1
    scan = msgs["/scan"]
    assert scan.header.stamp.sec == 101 and scan.angle_max == pytest.approx(np.pi / 2, abs=1e-6)
    assert msgs["/tf_static"].transforms[0].transform.translation.x == pytest.approx(0.15)
    assert len(msgs["/trajectory"].poses) == 12
    assert msgs["/map_points"].width == 50
    assert len(msgs["/loop_closures"].markers[0].points) == 2


@pytest.mark.parametrize(("encoding", "cloud_schema"), [("foxglove", "foxglove.PointCloud"),
                                                      ("ros2", "sensor_msgs/msg/PointCloud2")])
def test_a_3d_run_has_keyframe_clouds_and_no_scans(tmp_path: Path, encoding: str, cloud_schema: str) -> None:
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5) * 0.1
    clouds = [(0.5 * k, np.random.default_rng(k).normal(size=(40, 3))) for k in (0, 2, 4)]
    vertices, triangles = np.eye(3), np.array([[0, 1, 2]])
    run = McapRun(Trajectory(np.arange(5) * 0.25, poses), body_frame="camera", clouds=clouds,
                  map_points_m=np.zeros((10, 3)), mesh=(vertices, triangles))
    path = tmp_path / "run3d.mcap"
    write_mcap_run(path, run, encoding=encoding)
    counts = _counts(path)
    assert counts["/points"][0] == cloud_schema and counts["/points"][2] == 3
    assert counts["/tf"][2] == 5 and "/scan" not in counts and "/map" not in counts and "/tf_static" not in counts
    mesh_schema = "foxglove.SceneUpdate" if encoding == "foxglove" else "visualization_msgs/msg/MarkerArray"
    assert counts["/mesh"][0] == mesh_schema
    if encoding == "foxglove":
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory

        with path.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            mesh = next(m for _, _, _, m in reader.iter_decoded_messages(topics=["/mesh"]))
        tri = mesh.entities[0].triangles[0]
        assert list(tri.indices) == [0, 1, 2] and (tri.points[1].x, tri.points[1].y) == (0.0, 1.0)


def test_bad_output_and_bad_input_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(WriterError, match="encoding"):
        write_mcap_run(tmp_path / "a.mcap", planar_run(), encoding="json")
    with pytest.raises(WriterError, match="cannot write"):
        write_mcap_run(tmp_path / "missing" / "a.mcap", planar_run(2))
    assert not (tmp_path / "missing").exists()
    good = tmp_path / "good.mcap"
    write_mcap_run(good, planar_run(200))
    data = bytearray(good.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside a chunk: its CRC no longer matches
    (tmp_path / "flipped.mcap").write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"flipped\.mcap"):
        describe_mcap(tmp_path / "flipped.mcap", validate=True)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    with pytest.raises(ReaderError, match=r"bad\.mcap"):
        describe_mcap(bad)


def test_a_timed_scan_keeps_its_beam_timing_in_the_ros2_encoding(tmp_path: Path) -> None:
    """A spinning scanner's scan, stamped at its sweep's end where its pose holds, becomes a LaserScan stamped at
    its first beam with that time_increment, as sensor_msgs/LaserScan defines them; our bag reader reads both."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from lidarslam.io.rosbag.scans import scan_from_message

    dt = 0.1 / 1024
    run = planar_run(6)
    timed = [ScanRecord(s.stamp_s, s.ranges_m, s.angle_min_rad, s.angle_increment_rad, s.range_min_m, s.range_max_m,
                        time_increment_s=dt) for s in run.scans]
    path = tmp_path / "timed.mcap"
    write_mcap_run(path, McapRun(run.trajectory, scans=timed, T_body_laser=run.T_body_laser), encoding="ros2")
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as bag:
        conn = [c for c in bag.connections if c.topic == "/scan"]
        scans = [scan_from_message(bag.deserialize(raw, c.msgtype), t, "timed.mcap")
                 for c, t, raw in bag.messages(connections=conn)]
    assert [s.time_increment for s in scans] == pytest.approx([dt] * 6)
    span = 180 * dt
    assert [s.stamp for s in scans] == pytest.approx([s.stamp_s - span for s in timed], abs=1e-6)
    foxglove = tmp_path / "timed-foxglove.mcap"  # no beam timing in foxglove.LaserScan: stamped where its pose is
    write_mcap_run(foxglove, McapRun(run.trajectory, scans=timed, T_body_laser=run.T_body_laser))
    assert _counts(foxglove)["/scan"][2] == 6
