"""Depth capture readers: roundtrips through real file layouts, the registry, bad input, real captures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.arkit_raw import T_ARKIT_OPENCV
from lidarslam.io.depth_registry import detect_format, read_capture
from lidarslam.io.pointcloud import read_points, write_points
from lidarslam.io.stray import write_stray
from lidarslam.sim.depth_camera import synthetic_frames


def test_stray_roundtrip_keeps_depth_intrinsics_stamps_and_poses(tmp_path: Path) -> None:
    frames = synthetic_frames(4, shape=(48, 64))
    write_stray(tmp_path / "cap", frames)
    cap = read_capture(tmp_path / "cap")
    assert cap.format == "stray" and len(cap.frames) == 4
    back = list(cap.frames)
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_allclose(b.depth, a.depth, atol=0.0006)  # millimetre PNG
        np.testing.assert_allclose(b.K, a.K, atol=1e-6)
        assert b.stamp == pytest.approx(a.stamp, abs=1e-9)
        np.testing.assert_allclose(b.T_world_camera, a.T_world_camera, atol=1e-7)
    np.testing.assert_allclose(cap.reference.poses, np.stack([f.T_world_camera for f in frames]), atol=1e-7)


def test_stray_errors_name_the_file_and_frame(tmp_path: Path) -> None:
    write_stray(tmp_path / "cap", synthetic_frames(3, shape=(48, 64)))
    odo = tmp_path / "cap" / "odometry.csv"
    lines = odo.read_text().splitlines()
    odo.write_text("\n".join(lines[:-1]) + "\n")  # frame 2 has no stamp
    with pytest.raises(ReaderError, match=r"odometry.csv.*frame 2"):
        read_capture(tmp_path / "cap")
    odo.unlink()
    with pytest.raises(ReaderError, match=r"odometry\.csv: file is missing"):
        read_capture(tmp_path / "cap")


def test_stray_wrong_size_frame_is_an_error_naming_it(tmp_path: Path) -> None:
    from PIL import Image

    write_stray(tmp_path / "cap", synthetic_frames(3, shape=(48, 64)))
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(tmp_path / "cap" / "depth" / "000001.png")
    cap = read_capture(tmp_path / "cap")
    with pytest.raises(ReaderError, match="depth frame 1 is 10x10"):
        cap.frames[1]


def test_arkit_raw_roundtrip_converts_arkit_axes(tmp_path: Path) -> None:
    frames = synthetic_frames(3, shape=(48, 64))
    root = tmp_path / "raw"
    (root / "depth").mkdir(parents=True)
    lines = []
    for k, f in enumerate(frames):
        f.depth.astype("<f4").tofile(root / "depth" / f"f{k}.float32")
        T_arkit = f.T_world_camera @ np.linalg.inv(T_ARKIT_OPENCV)
        lines.append(json.dumps({"timestamp": 10.0 + k, "depth_path": f"depth/f{k}.float32", "depth_width": 64,
                                 "depth_height": 48, "intrinsics_depth": f.K.tolist(),
                                 "camera_to_world": T_arkit.tolist()}))
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    (root / "metadata.json").write_text(json.dumps({"scan_mode": "object", "device_model": "iPad"}))
    cap = read_capture(root)
    assert cap.format == "arkit-raw" and "object" in cap.name
    np.testing.assert_allclose(cap.frames[2].T_world_camera, frames[2].T_world_camera, atol=1e-9)
    np.testing.assert_array_equal(cap.frames[1].depth, frames[1].depth)
    (root / "frames.jsonl").write_text(lines[0].replace('"depth_width": 64, ', "") + "\n")
    with pytest.raises(ReaderError, match=r"frames.jsonl:1: missing field 'depth_width'"):
        read_capture(root)


def test_sevenscenes_stamps_frames_at_30_hz_and_needs_pose_files(tmp_path: Path) -> None:
    from PIL import Image

    frames = synthetic_frames(3, shape=(48, 64))
    for n, f in zip((150, 151, 153), frames, strict=True):
        Image.fromarray((f.depth * 1000).astype(np.uint16)).save(tmp_path / f"frame-{n:06d}.depth.png")
        np.savetxt(tmp_path / f"frame-{n:06d}.pose.txt", f.T_world_camera)
    np.savetxt(tmp_path / "camera-intrinsics.txt", frames[0].K)
    cap = read_capture(tmp_path)
    assert cap.format == "7scenes"
    np.testing.assert_allclose(cap.reference.stamps, [150 / 30, 151 / 30, 153 / 30])
    assert cap.notes and "1 frame numbers missing" in cap.notes[0]
    (tmp_path / "frame-000151.pose.txt").unlink()
    with pytest.raises(ReaderError, match="pose file of depth frame 151 is missing"):
        read_capture(tmp_path)


def test_unknown_folder_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="unknown capture layout"):
        detect_format(tmp_path)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_cloud_roundtrip(tmp_path: Path, suffix: str) -> None:
    pts = np.random.default_rng(0).normal(size=(100, 3))
    write_points(tmp_path / f"c{suffix}", pts)
    np.testing.assert_allclose(read_points(tmp_path / f"c{suffix}").points, pts, atol=1e-6)


@pytest.mark.realdata
@pytest.mark.parametrize(("name", "fmt", "count"), [("stray-office-a", "stray", 942), ("7scenes-50", "7scenes", 50),
                                                    ("arkit-raw-object", "arkit-raw", 4)])
def test_real_captures_read(shared_data: Path, name: str, fmt: str, count: int) -> None:
    path = shared_data / "depth" / name
    if not path.exists():
        pytest.skip(f"{path} is absent")
    cap = read_capture(path)
    assert cap.format == fmt and len(cap.frames) == count and len(cap.reference) == count
    f = cap.frames[0]
    assert f.points().shape[0] > 1000
    assert f.K[0, 2] == pytest.approx(f.shape[1] / 2, rel=0.05)  # intrinsics at the depth resolution
    if fmt == "stray":
        assert cap.imu is not None and cap.imu.gyro.shape[1] == 3
