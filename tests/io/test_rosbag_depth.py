"""Depth cameras in ROS1/ROS2 bags: roundtrips through rosbags' writers, bad input, a bag mapped end to end."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from depth_bag_cases import BAGS, edit_message
from scipy.spatial.transform import Rotation

from lidarslam.errors import ReaderError
from lidarslam.geometry.se3 import se3_matrix
from lidarslam.io.depth_registry import detect_format, read_capture
from lidarslam.io.rosbag.depth import read_depth_rosbag
from lidarslam.io.rosbag.depth_image import IMAGE
from lidarslam.io.rosbag.depth_writer import depth_bag_messages, write_bag_messages, write_depth_rosbag
from lidarslam.io.rosbag.topics import CAMERA_INFO
from lidarslam.sim.depth_camera import sweep_imu, synthetic_frames
from lidarslam.types.depth import DepthFrame, ImuSamples, LazyFrames

EPOCH = 1_700_000_000.0  # a real bag's stamps: float64 seconds then resolve ~0.24 us
TOPIC = "/camera/depth/image_raw"
#: an IMU mounted turned against the optical frame (body axes x forward, z up, as ROS drivers publish)
T_CAMERA_IMU = se3_matrix(Rotation.from_euler("xyz", [-90.0, 0.0, -90.0], degrees=True).as_matrix(), [0.02, 0, 0])


def _frames(n: int = 5, shape: tuple[int, int] = (24, 32)) -> list[DepthFrame]:
    return [dataclasses.replace(f, stamp=EPOCH + f.stamp) for f in synthetic_frames(n, shape=shape)]


def _ros_imu(frames: list[DepthFrame]) -> ImuSamples:
    """The sweep's IMU in the ROS convention (REP 145: +9.81 up at rest, minus CoreMotion's reading)."""
    sim = sweep_imu(frames, R_camera_imu=T_CAMERA_IMU[:3, :3])
    return dataclasses.replace(sim, accel=-sim.accel)


def _mm(depth: np.ndarray) -> np.ndarray:
    """What a 16UC1 image holds, in metres as the reader converts it."""
    return np.round(depth.astype(np.float64) * 1000.0).astype(np.uint16).astype(np.float32) / np.float32(1000.0)


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
@pytest.mark.parametrize(("name", "storage"), BAGS)
def test_roundtrip_depth_intrinsics_stamps_and_imu(tmp_path: Path, name: str, storage: str, encoding: str) -> None:
    frames = _frames()
    imu = _ros_imu(frames)
    path = tmp_path / name
    write_depth_rosbag(path, frames, imu=imu, encoding=encoding, storage=storage, imu_frame="camera_imu_frame",
                       T_camera_imu=T_CAMERA_IMU)
    assert detect_format(path) == "rosbag"
    cap = read_capture(path)
    assert cap.format == "rosbag" and cap.reference is None and isinstance(cap.frames, LazyFrames)
    assert len(cap.frames) == len(frames)
    for want, got in zip(frames, cap.frames, strict=True):
        expected = want.depth if encoding == "32FC1" else _mm(want.depth)
        assert got.depth.dtype == np.float32 and np.array_equal(got.depth, expected)
        assert np.array_equal(got.K, want.K)
        assert got.stamp == pytest.approx(want.stamp, abs=5e-7)
    assert cap.imu is not None
    np.testing.assert_allclose(cap.imu.stamps, imu.stamps, rtol=0, atol=5e-7)
    assert np.array_equal(cap.imu.accel, imu.accel) and np.array_equal(cap.imu.gyro, imu.gyro)
    np.testing.assert_allclose(cap.imu.R_camera_imu, T_CAMERA_IMU[:3, :3], atol=1e-12)
    assert cap.imu.accel_sign == 1.0  # REP 145, declared: the mapper needs no setting
    assert any("R_camera_imu from /tf_static" in n and "REP 145" in n for n in cap.notes)
    if path.is_dir():  # the storage file beside its metadata.yaml is the same bag
        storage_file = next(path.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
        assert len(read_capture(storage_file).frames) == len(frames)


def test_big_endian_padded_rows_and_holes(tmp_path: Path) -> None:
    frames = _frames(3)
    holes = frames[1].depth.copy()
    holes[5:9, 10:20] = 0.0  # no return: 0 in a 16UC1 image, NaN in a 32FC1 one (REP 118)
    frames[1] = dataclasses.replace(frames[1], depth=holes)
    for encoding in ("16UC1", "32FC1"):
        path = tmp_path / f"{encoding}.bag"
        write_depth_rosbag(path, frames, encoding=encoding, bigendian=True, row_padding=6)
        cap = read_depth_rosbag(path)
        for want, got in zip(frames, cap.frames, strict=True):
            expected = np.where(want.depth > 0, want.depth, np.nan) if encoding == "32FC1" else _mm(want.depth)
            assert np.array_equal(got.depth, expected, equal_nan=True)
        assert cap.frames[1].valid_mask().sum() == holes.size - 40


def test_frames_load_on_access_and_same_time_messages_keep_their_order(tmp_path: Path) -> None:
    frames = _frames(4)
    msgs = depth_bag_messages(frames, ros1=True)
    t_same = msgs[0][2]
    # frames 0 and 1 share one bag time (a driver stamping two images in the same nanosecond)
    msgs = [(tp, typ, t_same if t == msgs[2][2] else t, m) for tp, typ, t, m in msgs]
    write_bag_messages(tmp_path / "same.bag", sorted(msgs, key=lambda m: m[2]))
    cap = read_depth_rosbag(tmp_path / "same.bag")
    assert [f.index for f in cap.frames] == [0, 1, 2, 3]
    assert np.array_equal(cap.frames[1].depth, _mm(frames[1].depth))
    assert np.array_equal(cap.frames[-1].depth, _mm(frames[3].depth))
    assert cap.frames[1].stamp == pytest.approx(frames[1].stamp, abs=5e-7)  # header stamp, not bag time


@pytest.mark.parametrize("ros1", [True, False])
def test_bad_images_name_topic_and_message_index(tmp_path: Path, ros1: bool) -> None:
    frames = _frames(4)
    msgs = depth_bag_messages(frames, ros1=ros1)
    bag = tmp_path / ("bad.bag" if ros1 else "bad2")
    data = next(m for tp, _, _, m in msgs if tp == TOPIC).data
    write_bag_messages(bag, edit_message(edit_message(msgs, TOPIC, 2, encoding="rgb8"), TOPIC, 1, data=data[:-10]))
    cap = read_depth_rosbag(bag)
    assert np.array_equal(cap.frames[0].depth, _mm(frames[0].depth))
    with pytest.raises(ReaderError, match=rf"message 1 on {TOPIC}.*truncated"):
        cap.frames[1]
    with pytest.raises(ReaderError, match=rf"message 2 on {TOPIC}.*encoding 'rgb8' is not a depth encoding"):
        cap.frames[2]
    # a step shorter than a row, and an image of another size than its camera_info
    bag = tmp_path / ("step.bag" if ros1 else "step2")
    write_bag_messages(bag, edit_message(edit_message(msgs, TOPIC, 3, step=10), TOPIC, 0, width=16, step=32))
    cap = read_depth_rosbag(bag)
    with pytest.raises(ReaderError, match=rf"message 3 on {TOPIC}.*step 10 is shorter than 32 16UC1 pixels"):
        cap.frames[3]
    with pytest.raises(ReaderError, match=rf"message 0 on {TOPIC}: image is 16x24, its camera_info 32x24"):
        cap.frames[0]


def test_topic_choice_and_missing_camera_info(tmp_path: Path) -> None:
    frames = _frames(3)
    msgs = depth_bag_messages(frames, ros1=True)
    aligned = [(tp.replace("/camera/depth/", "/camera/aligned_depth_to_color/"), typ, t, m) for tp, typ, t, m in msgs]
    write_bag_messages(tmp_path / "two.bag", sorted(msgs + aligned, key=lambda m: m[2]))
    with pytest.raises(ReaderError, match=r"several depth image topics \(/camera/aligned_depth_to_color/image_raw, "
                                          r"/camera/depth/image_raw\); choose one with depth_topic="):
        read_depth_rosbag(tmp_path / "two.bag")
    cap = read_depth_rosbag(tmp_path / "two.bag", depth_topic="/camera/aligned_depth_to_color/image_raw")
    assert len(cap.frames) == 3 and "aligned_depth_to_color/camera_info" in cap.notes[0]
    with pytest.raises(ReaderError, match=r"topic '/camera/depth/camera_info' is sensor_msgs/msg/CameraInfo"):
        read_depth_rosbag(tmp_path / "two.bag", depth_topic="/camera/depth/camera_info")
    # a colour stream is not a depth topic
    colour = edit_message(msgs, TOPIC, 0, encoding="rgb8")
    write_bag_messages(tmp_path / "colour.bag", colour)
    with pytest.raises(ReaderError, match=rf"no 16UC1/32FC1 depth image topic; image topics: {TOPIC} \(rgb8\)"):
        read_depth_rosbag(tmp_path / "colour.bag")
    # camera_info only in another namespace
    moved = [(tp.replace("/camera/depth/", "/camera/color/") if typ == CAMERA_INFO else tp, typ, t, m)
             for tp, typ, t, m in msgs]
    write_bag_messages(tmp_path / "noinfo.bag", moved)
    with pytest.raises(ReaderError, match=r"no sensor_msgs/msg/CameraInfo on /camera/depth/camera_info for "
                                          rf"{TOPIC} \(camera_info topics: /camera/color/camera_info\)"):
        read_depth_rosbag(tmp_path / "noinfo.bag")
    write_bag_messages(tmp_path / "noimage.bag", [m for m in msgs if m[1] != IMAGE])
    with pytest.raises(ReaderError, match=r"no 16UC1/32FC1 depth image topic; image topics: none"):
        read_depth_rosbag(tmp_path / "noimage.bag")
    with pytest.raises(ReaderError, match=r"noimage\.bag: a depth capture is a folder .* or a depth ROS bag"):
        read_capture(tmp_path / "noimage.bag")


def test_imu_checks_and_frames_without_tf_static(tmp_path: Path) -> None:
    frames = _frames(3)
    imu = _ros_imu(frames)
    msgs = depth_bag_messages(frames, ros1=False, imu=imu, imu_frame="imu_link")
    write_bag_messages(tmp_path / "notf", msgs)
    cap = read_depth_rosbag(tmp_path / "notf")
    assert cap.imu is not None and np.array_equal(cap.imu.R_camera_imu, np.eye(3))
    assert any("R_camera_imu assumed identity: /tf_static does not link 'imu_link'" in n for n in cap.notes)
    first = next(m for tp, _, _, m in msgs if tp == "/camera/imu")
    # message 7 re-sends message 0's stamp: dropped and counted
    write_bag_messages(tmp_path / "back", edit_message(msgs, "/camera/imu", 7, header=first.header))
    cap = read_depth_rosbag(tmp_path / "back")
    assert cap.imu is not None and len(cap.imu.stamps) == len(imu.stamps) - 1
    assert np.array_equal(cap.imu.gyro, np.delete(imu.gyro, 7, axis=0))
    assert any("1 samples not after the one before dropped (first: message 7)" in n for n in cap.notes)
    nan = dataclasses.replace(first.angular_velocity, y=float("nan"))
    write_bag_messages(tmp_path / "nan", edit_message(msgs, "/camera/imu", 5, angular_velocity=nan))
    with pytest.raises(ReaderError, match=r"message 5 on /camera/imu: NaN or inf in the IMU sample"):
        read_depth_rosbag(tmp_path / "nan")
    # an accelerometer-only IMU (REP 145: angular_velocity_covariance[0] = -1) gives no gyro prior: not used
    no_gyro = np.zeros(9)
    no_gyro[0] = -1.0
    accel_only = [(tp, typ, t, dataclasses.replace(m, angular_velocity_covariance=no_gyro) if tp == "/camera/imu"
                   else m) for tp, typ, t, m in msgs]
    write_bag_messages(tmp_path / "accel_only", accel_only)
    cap = read_depth_rosbag(tmp_path / "accel_only")
    assert cap.imu is None
    assert "IMU /camera/imu has no gyro (angular_velocity_covariance[0] = -1): not used" in cap.notes
    # two IMU topics: the one in the depth topic's namespace; two there (RealSense's gyro and accel): none
    second = [("/imu/data", typ, t, m) for tp, typ, t, m in msgs if tp == "/camera/imu"]
    write_bag_messages(tmp_path / "twoimu", sorted(msgs + second, key=lambda m: m[2]))
    cap = read_depth_rosbag(tmp_path / "twoimu")
    assert any(n.startswith("IMU /camera/imu:") for n in cap.notes)
    assert read_depth_rosbag(tmp_path / "twoimu", imu_topic="/imu/data").imu is not None
    with pytest.raises(ReaderError, match=r"'/nope' is not an sensor_msgs/msg/Imu topic"):
        read_depth_rosbag(tmp_path / "twoimu", imu_topic="/nope")
    realsense = [(tp.replace("/camera/imu", f"/camera/{part}/sample"), typ, t, m) for tp, typ, t, m in msgs
                 if tp == "/camera/imu" for part in ("gyro", "accel")]
    write_bag_messages(tmp_path / "realsense", sorted([m for m in msgs if m[0] != "/camera/imu"] + realsense,
                                                      key=lambda m: m[2]))
    cap = read_depth_rosbag(tmp_path / "realsense")
    assert cap.imu is None and len(cap.frames) == 3
    assert "no IMU: several IMU topics (/camera/accel/sample, /camera/gyro/sample); choose one with imu_topic=" in (
        cap.notes)


def test_reference_poses_from_odometry_moved_to_the_camera_by_tf_static(tmp_path: Path) -> None:
    from lidarslam.geometry.se3 import se3_inverse
    from lidarslam.io.rosbag.depth_writer import depth_typestore, pose_message, tf_static_message
    from lidarslam.io.rosbag.topics import ODOMETRY, POSE_STAMPED, TF_MESSAGE

    frames = _frames(4)
    poses = np.stack([f.T_world_camera for f in frames])
    write_depth_rosbag(tmp_path / "odo.bag", frames, odometry_topic="/odom")
    cap = read_depth_rosbag(tmp_path / "odo.bag")
    np.testing.assert_allclose(cap.reference.poses, poses, atol=1e-12)
    np.testing.assert_allclose(cap.reference.stamps, [f.stamp for f in frames], rtol=0, atol=5e-7)
    # a robot's odometry of base_link; /tf_static holds base_link -> camera and base_link -> imu
    store = depth_typestore(ros1=False)
    T_base_camera = se3_matrix(Rotation.from_euler("zyx", [-90.0, 0.0, -90.0], degrees=True).as_matrix(), [0.2, 0, 0.5])
    T_base_imu = se3_matrix(Rotation.from_euler("z", 30.0, degrees=True).as_matrix(), [0.0, 0.1, 0.3])
    msgs = depth_bag_messages(frames, ros1=False, imu=_ros_imu(frames), imu_frame="imu_link")
    tf = tf_static_message(store, [("base_link", "camera_depth_optical_frame", T_base_camera),
                                   ("base_link", "imu_link", T_base_imu)], frames[0].stamp, ros1=False)
    odom = [("/odom", ODOMETRY, round(f.stamp * 1e9), pose_message(
        store, ODOMETRY, f.T_world_camera @ se3_inverse(T_base_camera), f.stamp, world_frame="odom",
        body_frame="base_link", seq=k, ros1=False)) for k, f in enumerate(frames)]
    pose = [("/slam/pose", POSE_STAMPED, t, pose_message(store, POSE_STAMPED, np.eye(4), 1.0 + k, world_frame="map",
                                                        body_frame="", seq=k, ros1=False)) for k, (_, _, t, _) in
            enumerate(odom)]
    write_bag_messages(tmp_path / "robot", sorted(msgs + odom + pose + [("/tf_static", TF_MESSAGE, msgs[0][2], tf)],
                                                  key=lambda m: m[2]))
    with pytest.raises(ReaderError, match=r"'/camera/imu' is not a nav_msgs/msg/Odometry or geometry_msgs/msg/Pos"):
        read_depth_rosbag(tmp_path / "robot", pose_topic="/camera/imu")
    unchosen = read_depth_rosbag(tmp_path / "robot")
    assert unchosen.reference is None and any("several pose topics (/odom, /slam/pose)" in n for n in unchosen.notes)
    cap = read_depth_rosbag(tmp_path / "robot", pose_topic="/odom")
    np.testing.assert_allclose(cap.reference.poses, poses, atol=1e-12)
    assert any("'base_link' moved to 'camera_depth_optical_frame' by /tf_static" in n for n in cap.notes)
    np.testing.assert_allclose(cap.imu.R_camera_imu, (se3_inverse(T_base_camera) @ T_base_imu)[:3, :3], atol=1e-12)
    slam = read_depth_rosbag(tmp_path / "robot", pose_topic="/slam/pose")
    assert np.array_equal(slam.reference.poses, np.tile(np.eye(4), (4, 1, 1)))
    assert any("taken as the camera's poses (PoseStamped names no body frame)" in n for n in slam.notes)


def test_a_ros1_bag_without_its_index_is_read_by_a_record_scan(tmp_path: Path) -> None:
    import struct

    from lidarslam.io.rosbag.records import ROS1_MAGIC

    frames = _frames(4)
    imu = _ros_imu(frames)
    path = tmp_path / "interrupted.bag"
    write_depth_rosbag(path, frames, imu=imu, compression="bz2")
    buf = path.read_bytes()
    pos = len(ROS1_MAGIC)
    while True:  # cut at the index section (connection / chunk-info records), as a killed recorder leaves it
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if b"op=\x07" in buf[pos + 4 : pos + 4 + hlen] or b"op=\x06" in buf[pos + 4 : pos + 4 + hlen]:
            break
        pos += 8 + hlen + struct.unpack_from("<I", buf, pos + 4 + hlen)[0]
    path.write_bytes(buf[:pos])
    cap = read_capture(path)
    assert any("read by a record scan" in n for n in cap.notes)
    assert [np.array_equal(f.depth, _mm(w.depth)) for f, w in zip(cap.frames, frames, strict=True)] == [True] * 4
    assert cap.imu is not None and np.array_equal(cap.imu.gyro, imu.gyro)
    path.write_bytes(buf[: pos - 40])  # now the last chunk is cut short too
    with pytest.raises(ReaderError, match=r"rosbags cannot open this bag .*nor a record scan: .*byte \d+"):
        read_capture(path)


def test_laserscan_bags_stay_2d_logs(tmp_path: Path) -> None:
    from lidarslam.io.rosbag.scans import write_rosbag
    from lidarslam.service.captures import load_capture
    from lidarslam.types import LaserScan

    angles = np.linspace(-1.0, 1.0, 50)
    scans = [LaserScan(ranges=np.full(50, 2.0), angles=angles, stamp=EPOCH + k, range_min=0.1, range_max=5.0)
             for k in range(3)]
    for bag in (tmp_path / "scan.bag", tmp_path / "scan2"):
        write_rosbag(bag, scans)
        with pytest.raises(ReaderError, match=r"depth ROS bag|unknown capture layout"):
            detect_format(bag)
        assert load_capture(bag).kind == "lidar2d"  # lidarslam replay sends it as a 2D log, as before


def test_the_real_laserscan_bag_is_not_a_depth_capture(shared_data: Path) -> None:
    from lidarslam.service.captures import load_capture

    demo = shared_data / "lidar2d" / "hokuyo-rosbag1" / "demo.bag"  # its index is broken: the record scan reads it
    if not demo.exists():
        pytest.skip(f"{demo} is absent")
    with pytest.raises(ReaderError, match=r"demo\.bag: a depth capture is a folder .* or a depth ROS bag"):
        detect_format(demo)
    assert load_capture(demo).kind == "lidar2d"


def test_not_a_bag(tmp_path: Path) -> None:
    (tmp_path / "x.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 20)
    with pytest.raises(ReaderError, match=r"x\.bag: rosbags cannot open this bag"):
        read_capture(tmp_path / "x.bag")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ReaderError, match=r"a depth capture is a folder .* or a depth ROS bag"):
        detect_format(tmp_path / "notes.txt")
    with pytest.raises(ReaderError, match="no such bag"):
        read_depth_rosbag(tmp_path / "missing.bag")


@pytest.mark.parametrize(("name", "storage"), BAGS)
def test_mutated_bags_parse_or_fail_cleanly(tmp_path: Path, name: str, storage: str) -> None:
    """Truncated and bit-flipped bags (the file itself, or a ROS2 bag's storage file) either read, every frame
    included, or raise a LidarSlamError: nothing else escapes (found a KeyError of the record scan so)."""
    import random
    import shutil

    from lidarslam.errors import LidarSlamError

    frames = _frames(3, shape=(12, 16))
    seed_bag = tmp_path / name
    write_depth_rosbag(seed_bag, frames, imu=_ros_imu(frames), odometry_topic="/odom", storage=storage)
    source = seed_bag if seed_bag.is_file() else next(p for p in seed_bag.iterdir() if p.name != "metadata.yaml")
    original = source.read_bytes()
    rng = random.Random(f"{name}-{storage}")
    outcomes = {"read": 0, "refused": 0}
    for k in range(25):
        buf = bytearray(original[: rng.randrange(len(original))] if k % 3 == 0 else original)
        for _ in range(0 if k % 3 == 0 else rng.randint(1, 8)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        bag = tmp_path / f"m{k}{seed_bag.suffix}"
        if seed_bag.is_dir():
            shutil.copytree(seed_bag, bag)
        (bag / source.name if seed_bag.is_dir() else bag).write_bytes(bytes(buf))
        try:
            cap = read_capture(bag)
            assert all(f.depth.shape == (12, 16) for f in cap.frames)
            outcomes["read"] += 1
        except LidarSlamError as err:
            assert str(err)
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0


def test_a_bag_maps_end_to_end(tmp_path: Path) -> None:
    from lidarslam.depth3d.config import MapperConfig
    from lidarslam.depth3d.pipeline import run_capture
    from lidarslam.experiments.depth_run import evaluate_run
    from lidarslam.types.depth import Capture

    frames = [dataclasses.replace(f, stamp=EPOCH + f.stamp) for f in synthetic_frames(30, noise_m=0.002, seed=3)]
    cfg = MapperConfig()
    core_motion = sweep_imu(frames, R_camera_imu=T_CAMERA_IMU[:3, :3])
    direct = run_capture(Capture("sweep", frames, None, core_motion), cfg).mapper.trajectory()
    for encoding in ("16UC1", "32FC1"):
        path = tmp_path / encoding
        write_depth_rosbag(path, frames, imu=_ros_imu(frames), imu_frame="imu", T_camera_imu=T_CAMERA_IMU,
                           encoding=encoding, storage="mcap", odometry_topic="/ground_truth")
        cap = read_capture(path)
        with_imu = run_capture(cap, cfg)  # the default config: the samples declare REP 145 themselves
        metrics = evaluate_run(with_imu, cap)  # against the bag's own /ground_truth
        assert metrics["lost_frames"] == 0 and metrics["ate_pairs"] == len(frames)
        # the sweep's IMU reads gravity only (no linear acceleration), so its dead reckoning lags: ~1.1 cm
        assert metrics["ate_rmse_m"] < 0.015
        no_imu_ate = evaluate_run(run_capture(cap, cfg, use_imu=False), cap)["ate_rmse_m"]
        if encoding == "32FC1":  # the bag's frames, IMU, R_camera_imu and sign map as the capture they came from
            np.testing.assert_allclose(with_imu.mapper.trajectory().poses, direct.poses, atol=1e-6)
        # 0.06 cm before the constant-velocity prior of the depth-only path, 0.77 with it (the sweep bounces 4 m/s²)
        assert no_imu_ate < 0.01


def test_map3d_cli_maps_a_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from lidarslam.cli.main import main

    frames = _frames(30, shape=(72, 96))
    msgs = depth_bag_messages(frames, ros1=True, imu=_ros_imu(frames), imu_frame="imu", T_camera_imu=T_CAMERA_IMU,
                              odometry_topic="/odom")
    aligned = [(tp.replace("/camera/depth/", "/camera/aligned/"), typ, t, m) for tp, typ, t, m in msgs
               if typ in (IMAGE, CAMERA_INFO)]
    write_bag_messages(tmp_path / "cam.bag", sorted(msgs + aligned, key=lambda m: m[2]))
    args = ["map3d", str(tmp_path / "cam.bag"), "--out", str(tmp_path / "run"), "--json"]
    assert main(args) == 1
    assert "several depth image topics" in capsys.readouterr().err
    assert main([*args, "--depth-topic", TOPIC]) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["frames"] == 30 and metrics["format"] == "rosbag" and metrics["ate_rmse_m"] < 0.03  # ~1.6 cm
