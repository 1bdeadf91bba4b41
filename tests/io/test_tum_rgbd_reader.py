"""TUM RGB-D sequences: a synthetic sequence written here (depth at 30 Hz, ground truth at 100 Hz on other
stamps), read back exactly; detection, intrinsics choice, bad input; and ``lidarslam map3d`` mapping it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation, Slerp

from lidarslam.cli.main import main
from lidarslam.errors import ReaderError
from lidarslam.geometry.se3 import quaternion_from_matrix, se3_matrix
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.depth_registry import detect_format, read_capture
from lidarslam.io.tum import read_tum
from lidarslam.io.tum_rgbd import ROS_DEFAULT_INTRINSICS, TUM_INTRINSICS, interpolate_poses
from lidarslam.sim.depth_camera import box_room, look_at, render_depth

T0 = 1305031102.175304  # a freiburg1-like epoch stamp: float64 keeps ~0.2 us at this magnitude
FRAMES = 30
DEPTH_HZ = 30.0
# ground truth: 100 Hz, starting after the first depth frame and ending before the last one
GT_STAMPS = T0 + 0.0123 + np.arange(0.0, (FRAMES - 1) / DEPTH_HZ - 0.0123 - 0.02, 0.01)


def true_pose(t: float) -> np.ndarray:
    """T_world_camera at ``t``: a constant twist (pan about the world's z at 90 deg/s, constant velocity), so
    linear position and slerp rotation interpolation between any two samples are exact."""
    dt = t - T0
    p0 = np.array([-0.4, -0.2, 1.3])
    R0 = look_at(p0, p0 + np.array([1.0, 0.0, -0.25]))[:3, :3]
    R = Rotation.from_euler("z", np.radians(-45.0 + 90.0 * dt)).as_matrix() @ R0
    return se3_matrix(R, p0 + dt * np.array([0.0, 0.3, 0.05]))


def tum_line(stamp: float, T: np.ndarray) -> str:
    t, q = quaternion_from_matrix(T)
    return f"{stamp:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q))


def write_sequence(root: Path, depth_units: list[np.ndarray], stamps: np.ndarray,
                   gt_stamps: np.ndarray | None = None) -> None:
    """A TUM RGB-D folder: depth.txt + depth/<stamp>.png (uint16 as given) + groundtruth.txt of true_pose."""
    (root / "depth").mkdir(parents=True)
    lines = ["# depth maps", "# file: 'rgbd_dataset_synthetic.bag'", "# timestamp filename"]
    for stamp, raw in zip(stamps, depth_units, strict=True):
        Image.fromarray(raw).save(root / "depth" / f"{stamp:.6f}.png")
        lines.append(f"{stamp:.6f} depth/{stamp:.6f}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    if gt_stamps is not None:
        gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        gt += [tum_line(s, true_pose(s)) for s in gt_stamps]
        (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (root / "accelerometer.txt").write_text("# accelerometer data\n# timestamp ax ay az\n")


def K_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 frames of the box room at 640x480 through the freiburg1 Kinect's intrinsics, 5000 units a metre."""
    root = tmp_path_factory.mktemp("tum") / "rgbd_dataset_freiburg1_synthetic"
    stamps = T0 + np.arange(FRAMES) / DEPTH_HZ
    K = K_of(*TUM_INTRINSICS["freiburg1"])
    scene = box_room()
    depth = [np.round(render_depth(scene, K, true_pose(t), (480, 640)) * 5000.0).astype(np.uint16) for t in stamps]
    write_sequence(root, depth, stamps, GT_STAMPS)
    return root


def test_reads_depth_stamps_and_ground_truth_interpolated_exactly(sequence: Path) -> None:
    assert detect_format(sequence) == "tum-rgbd"
    cap = read_capture(sequence)
    assert cap.format == "tum-rgbd" and len(cap.frames) == FRAMES
    stamps = np.array([f.stamp for f in cap.frames])
    np.testing.assert_allclose(stamps - T0, np.arange(FRAMES) / DEPTH_HZ, atol=1e-6)
    raw = np.asarray(Image.open(sequence / "depth" / f"{stamps[7]:.6f}.png"))
    np.testing.assert_array_equal(cap.frames[7].depth, raw.astype(np.float32) / np.float32(5000.0))
    assert np.all(cap.frames[7].depth[raw == 0] == 0) and 1.0 < float(np.median(cap.frames[7].depth)) < 4.0
    np.testing.assert_array_equal(cap.frames[0].K, K_of(*TUM_INTRINSICS["freiburg1"]))
    # frame 0 precedes the ground truth and the last frame follows it: no reference pose, said in the notes
    assert cap.frames[0].T_world_camera is None and cap.frames[FRAMES - 1].T_world_camera is None
    assert any("2 of 30 depth frames (first: frame 0" in n and "no reference pose" in n for n in cap.notes)
    assert any("accelerometer.txt" in n for n in cap.notes)
    ref = cap.reference
    assert isinstance(ref, Trajectory) and len(ref) == FRAMES - 2
    np.testing.assert_array_equal(ref.stamps, stamps[1:-1])
    for k, (t, T) in enumerate(zip(ref.stamps, ref.poses, strict=True)):
        # no depth stamp is a ground-truth stamp: every pose is interpolated, and exact for a constant twist
        assert np.min(np.abs(GT_STAMPS - t)) > 1e-4
        np.testing.assert_allclose(T, true_pose(t), atol=2e-6)
        np.testing.assert_array_equal(cap.frames[k + 1].T_world_camera, T)


def test_interpolation_is_slerp_between_the_samples_around_and_skips_gaps() -> None:
    rng = np.random.default_rng(3)
    gt_t = np.array([0.0, 0.01, 0.02, 0.03, 0.5, 0.51])  # a 0.47 s gap after 0.03
    rots = Rotation.from_rotvec(rng.normal(0.0, 0.3, (6, 3)))
    poses = np.stack([se3_matrix(r.as_matrix(), rng.normal(0.0, 1.0, 3)) for r in rots])
    query = np.array([-0.001, 0.0, 0.004, 0.017, 0.03, 0.2, 0.505, 0.51, 0.52])
    out, ok = interpolate_poses(Trajectory(gt_t, poses), query, max_gap_s=0.1)
    np.testing.assert_array_equal(ok, [False, True, True, True, True, False, True, True, False])
    expected_R = Slerp(gt_t, rots)(query[ok]).as_matrix()
    expected_t = np.stack([np.interp(query[ok], gt_t, poses[:, k, 3]) for k in range(3)], axis=1)
    np.testing.assert_allclose(out[ok, :3, :3], expected_R, atol=1e-12)
    np.testing.assert_allclose(out[ok, :3, 3], expected_t, atol=1e-12)
    np.testing.assert_allclose(out[1], poses[0], atol=1e-12)  # on a sample: that sample
    single, ok1 = interpolate_poses(Trajectory(gt_t[:1], poses[:1]), np.array([0.0, 0.01]), max_gap_s=0.1)
    np.testing.assert_array_equal(ok1, [True, False])
    np.testing.assert_allclose(single[0], poses[0], atol=1e-12)


def flat_sequence(root: Path, shape: tuple[int, int] = (480, 640), n: int = 2) -> np.ndarray:
    stamps = T0 + np.arange(n) / DEPTH_HZ
    write_sequence(root, [np.full(shape, 10000, np.uint16) for _ in range(n)], stamps, stamps)
    return stamps


@pytest.mark.parametrize(("name", "camera"), [
    ("rgbd_dataset_freiburg1_xyz", "freiburg1"), ("rgbd_dataset_freiburg2_desk", "freiburg2"),
    ("rgbd_dataset_freiburg3_long_office_household", "freiburg3"), ("living_room_traj0_frei_png", None),
])
def test_intrinsics_follow_the_camera_named_by_the_folder(tmp_path: Path, name: str, camera: str | None) -> None:
    flat_sequence(tmp_path / name)
    cap = read_capture(tmp_path / name)
    expected = TUM_INTRINSICS[camera] if camera else ROS_DEFAULT_INTRINSICS
    np.testing.assert_array_equal(cap.frames[1].K, K_of(*expected))
    assert np.all(cap.frames[1].depth == 2.0)
    assert any(("ROS default" in n) for n in cap.notes) == (camera is None)


def test_camera_intrinsics_txt_overrides_the_folder_name(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_small"
    flat_sequence(root, shape=(120, 160))
    K = K_of(130.0, 131.0, 80.5, 60.25)
    np.savetxt(root / "camera-intrinsics.txt", K)
    cap = read_capture(root)
    np.testing.assert_array_equal(cap.frames[0].K, K)
    assert any("camera-intrinsics.txt" in n for n in cap.notes)
    # without the override the freiburg2 intrinsics (cx 325.1) do not fit 160x120 images: refused when read
    (root / "camera-intrinsics.txt").unlink()
    with pytest.raises(ReaderError, match=r"depth frame 0 .*intrinsics do not fit the 160x120 image"):
        read_capture(root)


def test_other_layouts_are_not_taken_for_tum(tmp_path: Path) -> None:
    (tmp_path / "depth").mkdir()
    np.savetxt(tmp_path / "camera_matrix.csv", np.eye(3), delimiter=",")
    assert detect_format(tmp_path) == "stray"
    (tmp_path / "camera_matrix.csv").unlink()
    with pytest.raises(ReaderError, match=r"unknown capture layout.*depth.txt \(TUM RGB-D\)"):
        detect_format(tmp_path)


def test_bad_depth_lists_name_the_file_and_line(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_bad"
    stamps = flat_sequence(root, n=3)
    listing = root / "depth.txt"
    good = listing.read_text().splitlines()  # 3 header lines, then one line a frame
    cases = [
        ([*good[:4], "1305031102.2 depth/a.png extra", *good[5:]], r"depth.txt:5: expected 'timestamp filename'"),
        ([*good[:4], "13050x1102.2 depth/a.png", *good[5:]], r"depth.txt:5: timestamp '13050x1102.2' is not"),
        ([*good[:4], good[5], good[4]], r"depth.txt:6: timestamp .* does not increase"),
        ([*good[:4], good[3]], r"depth.txt:5: timestamp .* does not increase"),
        ([*good[:4], f"{stamps[1]:.6f} ../../etc/passwd"], r"depth.txt:5: frame 1: 'filename' .* outside"),
        ([*good[:4], f"{stamps[1]:.6f} depth/{stamps[2]:.6f}.png"], r"depth.txt:5: timestamp .* differs from the"),
        (good[:3], r"depth.txt: no 'timestamp filename' lines"),
    ]
    for lines, message in cases:
        listing.write_text("\n".join(lines) + "\n")
        with pytest.raises(ReaderError, match=message):
            read_capture(root)
    listing.write_text("\n".join(good) + "\n")
    (root / "depth" / f"{stamps[2]:.6f}.png").unlink()
    with pytest.raises(ReaderError, match=rf"depth.txt:6: depth image .*{stamps[2]:.6f}.png of frame 2 is missing"):
        read_capture(root)


def test_bad_images_and_ground_truth_are_errors_naming_them(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_bad"
    stamps = flat_sequence(root, n=3)
    second = root / "depth" / f"{stamps[1]:.6f}.png"
    Image.fromarray(np.full((480, 640), 200, np.uint8)).save(second)
    cap = read_capture(root)
    with pytest.raises(ReaderError, match=rf"{second.name}: TUM depth must be a single-channel 16-bit PNG.*uint8"):
        cap.frames[1]
    Image.fromarray(np.full((240, 320), 10000, np.uint16)).save(second)
    with pytest.raises(ReaderError, match=rf"{second.name}: depth frame 1 is 320x240, the sequence is 640x480"):
        read_capture(root).frames[1]
    second.write_bytes(b"not a png")
    with pytest.raises(ReaderError, match=rf"{second.name}: cannot read depth image"):
        read_capture(root).frames[1]
    gt = root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    for bad, message in [
        ([*lines[:3], "1305031102.21 1 2 3 0 0 0", *lines[4:]], r"groundtruth.txt:4: a TUM line has 8 fields"),
        ([*lines[:3], "1305031102.21 1 2 3 0 0 0 one", *lines[4:]], r"groundtruth.txt:4: non-numeric"),
        ([*lines[:2], lines[3], lines[2], *lines[4:]], r"groundtruth.txt:4: stamp .* does not increase"),
    ]:
        gt.write_text("\n".join(bad) + "\n")
        with pytest.raises(ReaderError, match=message):
            read_capture(root)


def test_map3d_maps_the_synthetic_tum_sequence(sequence: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["map3d", str(sequence), "--out", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["format"] == "tum-rgbd" and metrics["frames"] == FRAMES and metrics["lost_frames"] == 0
    assert metrics["ate_pairs"] == FRAMES - 2  # the frames with a ground-truth pose
    # 0.2 mm measured; the ROS default intrinsics instead of freiburg1's give 15 mm: the bound sees a wrong K
    assert metrics["ate_rmse_m"] < 0.002 and metrics["end_drift_m"] < 0.004
    assert any("no reference pose" in n for n in metrics["notes"])
    traj = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(traj.stamps - T0, np.arange(FRAMES) / DEPTH_HZ, atol=2e-6)


def test_a_lower_rate_keeps_the_ground_truth_poses_of_the_frames_it_takes(sequence: Path, tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    # two frames lie outside the ground truth's span, so the reference is not one pose a frame
    assert main(["map3d", str(sequence), "--out", str(tmp_path / "run"), "--rate", "10", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "eval_error" not in metrics and metrics["frames"] == FRAMES // 3
    assert metrics["ate_pairs"] >= FRAMES // 3 - 2 and metrics["ate_rmse_m"] < 0.005


def test_a_sequence_without_ground_truth_has_no_reference(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_nostructure"
    flat_sequence(root, n=3)
    (root / "groundtruth.txt").unlink()
    cap = read_capture(root)
    assert cap.reference is None and len(cap.frames) == 3
    assert all(f.T_world_camera is None for f in cap.frames)
    assert any("no groundtruth.txt" in n for n in cap.notes)
