"""The 3D Scanner App reader: a roundtrip through its file layout, its axes, bad input, the real capture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.depth_registry import detect_format, read_capture
from lidarslam.io.scanner3d import T_GL_CV, write_scanner3d
from lidarslam.sim.depth_camera import synthetic_frames


def test_roundtrip_keeps_depth_intrinsics_stamps_and_poses(tmp_path: Path) -> None:
    frames = synthetic_frames(4, shape=(48, 64))
    write_scanner3d(tmp_path / "scan", frames)
    assert detect_format(tmp_path / "scan") == "3dscanner"
    cap = read_capture(tmp_path / "scan")
    assert cap.format == "3dscanner" and len(cap.frames) == 4 and cap.imu is None
    for a, b in zip(frames, cap.frames, strict=True):
        np.testing.assert_allclose(b.depth, a.depth, atol=0.0006)  # millimetre PNG
        np.testing.assert_allclose(b.K, a.K, atol=1e-6)
        assert b.stamp == pytest.approx(a.stamp, abs=1e-9)
        np.testing.assert_allclose(b.T_world_camera, a.T_world_camera, atol=1e-9)
        assert b.confidence is not None and b.confidence.shape == b.shape


def test_the_recorded_pose_is_opengl_camera_to_world_row_major(tmp_path: Path) -> None:
    frames = synthetic_frames(2, shape=(48, 64))
    write_scanner3d(tmp_path / "scan", frames)
    record = json.loads((tmp_path / "scan" / "frame_00001.json").read_text())
    T_gl = np.array(record["cameraPoseARFrame"]).reshape(4, 4)
    # the camera looks down its -z in ARKit's axes: that is OpenCV's +z, the viewing direction
    np.testing.assert_allclose(-T_gl[:3, 2], frames[1].T_world_camera[:3, 2], atol=1e-12)
    np.testing.assert_allclose(T_gl @ T_GL_CV, frames[1].T_world_camera, atol=1e-12)
    K = np.array(record["intrinsics"]).reshape(3, 3)
    assert K[0, 0] == pytest.approx(frames[1].K[0, 0] * 1920 / 64)  # of the 1920x1440 colour image


def test_bad_input_names_the_file(tmp_path: Path) -> None:
    write_scanner3d(tmp_path / "scan", synthetic_frames(3, shape=(48, 64)))
    rec = tmp_path / "scan" / "frame_00001.json"
    data = json.loads(rec.read_text())
    del data["cameraPoseARFrame"]
    rec.write_text(json.dumps(data))
    with pytest.raises(ReaderError, match=r"frame_00001\.json: missing field 'cameraPoseARFrame'"):
        read_capture(tmp_path / "scan")
    rec.write_text("{not json")
    with pytest.raises(ReaderError, match=r"frame_00001\.json: invalid JSON"):
        read_capture(tmp_path / "scan")
    rec.unlink()
    (tmp_path / "scan" / "depth_00002.png").unlink()
    with pytest.raises(ReaderError, match=r"depth_00002\.png: depth image of frame 2 is missing"):
        read_capture(tmp_path / "scan")


@pytest.mark.realdata
def test_real_3dscanner_corridor_reads(shared_data: Path) -> None:
    path = shared_data / "depth" / "3dscanner-corridor"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    cap = read_capture(path)
    assert cap.format == "3dscanner" and len(cap.frames) == 436 and len(cap.reference) == 436
    assert "renaissance_plaza_03_corridor" in cap.name
    assert 75 < cap.reference.stamps[-1] - cap.reference.stamps[0] < 76
    a, b = cap.frames[100], cap.frames[101]
    assert a.shape == (192, 256) and a.K[0, 0] == pytest.approx(1590.2 * 256 / 1920, rel=0.02)
    # neighbouring frames' high-confidence points meet in the world at ARKit's poses (OpenCV axes agreed)
    from scipy.spatial import cKDTree

    pa = a.points(min_confidence=2) @ a.T_world_camera[:3, :3].T + a.T_world_camera[:3, 3]
    pb = b.points(min_confidence=2) @ b.T_world_camera[:3, :3].T + b.T_world_camera[:3, 3]
    d, _ = cKDTree(pa).query(pb, k=1)
    assert np.median(d) < 0.05
