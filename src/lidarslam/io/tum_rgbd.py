"""TUM RGB-D benchmark sequences (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012).

Layout (``rgbd_dataset_freiburgN_<name>/``; ICL-NUIM ships in the same layout)::

    depth.txt           '# ...' header lines, then 'timestamp filename' a line (seconds, path in the folder)
    depth/<stamp>.png   uint16, 5000 units per metre, 0 = no depth; registered to the RGB camera (1:1 pixels)
    rgb.txt, rgb/       the colour stream (not read: the mapper is colour-free)
    groundtruth.txt     'timestamp tx ty tz qx qy qz qw' (~100 Hz, motion capture, its own stamps):
                        T_world_camera of the colour camera's optical centre, OpenCV axes
    accelerometer.txt   the Kinect's tilt accelerometer (not used; mentioned in Capture.notes)
    camera-intrinsics.txt  optional 3x3 K (as for 7-Scenes) overriding the per-camera values below

Intrinsics: the published colour-camera calibration of the sequence's Kinect, picked from ``freiburgN`` in the
folder name (freiburg1 fx 517.3 fy 516.5 cx 318.6 cy 255.3; freiburg2 520.9 521.0 325.1 249.7; freiburg3
535.4 539.2 320.1 247.6), otherwise the ROS default 525 / 525 / 319.5 / 239.5 (noted in Capture.notes). TUM's
own point-cloud recipe uses the ROS default for every sequence, since the OpenNI driver already reprojected
depth into the colour image; neither distortion nor TUM's depth scale correction (1.035 / 1.031) is applied.

Ground truth is interpolated to each depth stamp (linear in position, slerp in rotation) between the two
samples around it. Frames outside its span, or in a gap between samples wider than ``max_gt_gap_s``, keep
no reference pose (``T_world_camera`` None, absent from ``Capture.reference``), counted in ``Capture.notes``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from lidarslam.errors import DepthError, ReaderError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io._depth_common import path_inside, read_matrix_txt, read_png
from lidarslam.io.tum import read_tum
from lidarslam.types.depth import Capture, DepthFrame, LazyFrames

TUM_DEPTH_UNITS_PER_M = 5000.0

#: (fx, fy, cx, cy) of the colour camera of each Kinect, pixels at 640x480 (TUM's published calibration).
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
#: The ROS / OpenNI default for a 640x480 Kinect, used when the folder name names no known camera.
ROS_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)

_CAMERA_NAME = re.compile(r"freiburg([123])")
_STAMP_NAME = re.compile(r"^\d+\.\d+$")  # depth/1305031102.160407.png


def is_tum_rgbd(path: Path) -> bool:
    """A folder with depth.txt (the depth images' stamp list)."""
    return path.is_dir() and (path / "depth.txt").is_file()


def _K(fx: float, fy: float, cx: float, cy: float) -> NDArray[np.float64]:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def tum_intrinsics(root: Path) -> tuple[NDArray[np.float64], str]:
    """K (3, 3) for a sequence folder and where it came from: camera-intrinsics.txt, the freiburgN camera named
    in the folder's name, or the ROS default."""
    override = root / "camera-intrinsics.txt"
    if override.is_file():
        return read_matrix_txt(override, (3, 3)), f"intrinsics from {override.name}"
    match = _CAMERA_NAME.search(root.resolve().name)
    if match:
        camera = f"freiburg{match.group(1)}"
        return _K(*TUM_INTRINSICS[camera]), f"intrinsics of the {camera} Kinect (from the folder name)"
    return _K(*ROS_DEFAULT_INTRINSICS), (
        "no freiburg1/2/3 in the folder name and no camera-intrinsics.txt: ROS default intrinsics"
        " fx = fy = 525, cx = 319.5, cy = 239.5"
    )


def read_stamp_list(path: Path, root: Path) -> tuple[NDArray[np.float64], list[Path], list[int]]:
    """A TUM 'timestamp filename' list: stamps (N,) s, strictly increasing; files inside ``root``; line numbers."""
    try:
        text = path.read_text()
    except FileNotFoundError as err:
        raise ReaderError(f"{path}: file is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ReaderError(f"{path}: cannot read: {err}") from err
    stamps: list[float] = []
    files: list[Path] = []
    lines: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{lineno}"
        fields = line.split()
        if len(fields) != 2:
            raise ReaderError(f"{where}: expected 'timestamp filename', got {len(fields)} fields")
        try:
            stamp = float(fields[0])
        except ValueError as err:
            raise ReaderError(f"{where}: timestamp {fields[0]!r} is not a number") from err
        if not np.isfinite(stamp):
            raise ReaderError(f"{where}: timestamp {fields[0]!r} is not finite")
        if stamps and stamp <= stamps[-1]:
            raise ReaderError(f"{where}: timestamp {fields[0]} does not increase (previous {stamps[-1]:.6f})")
        stem = Path(fields[1]).stem
        if _STAMP_NAME.match(stem) and abs(float(stem) - stamp) > 1e-5:
            # TUM names each image after its stamp: a disagreement means a shifted or edited list
            raise ReaderError(f"{where}: timestamp {fields[0]} differs from the image's name {fields[1]!r}")
        files.append(path_inside(root, fields[1], "filename", where, len(files)))
        stamps.append(stamp)
        lines.append(lineno)
    if not stamps:
        raise ReaderError(f"{path}: no 'timestamp filename' lines")
    return np.array(stamps), files, lines


def interpolate_poses(
    reference: Trajectory, stamps: NDArray[np.float64], *, max_gap_s: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Poses (N, 4, 4) at ``stamps`` (N,) s from the samples around each (position linear, rotation slerp),
    and a mask (N,) of the stamps that have one: on a sample, or inside the reference's span between samples at
    most ``max_gap_s`` apart. Poses where the mask is False are left as identity."""
    ref_t = reference.stamps
    if len(ref_t) == 1:
        left = right = np.zeros(len(stamps), dtype=np.intp)
    else:
        right = np.clip(np.searchsorted(ref_t, stamps, side="right"), 1, len(ref_t) - 1)
        left = right - 1
    inside = (stamps >= ref_t[0]) & (stamps <= ref_t[-1])
    span = ref_t[right] - ref_t[left]
    on_sample = (stamps == ref_t[left]) | (stamps == ref_t[right])  # exact, whatever the gap beside it
    ok = inside & ((span <= max_gap_s) | on_sample)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    if not np.any(ok):
        return poses, ok
    a, b = left[ok], right[ok]
    alpha = np.where(span[ok] > 0, (stamps[ok] - ref_t[a]) / np.where(span[ok] > 0, span[ok], 1.0), 0.0)
    alpha = np.clip(alpha, 0.0, 1.0)
    R_a = Rotation.from_matrix(reference.poses[a, :3, :3])
    R_b = Rotation.from_matrix(reference.poses[b, :3, :3])
    R_a_b = (R_a.inv() * R_b).as_rotvec()  # the shortest rotation from sample a to sample b
    poses[ok, :3, :3] = (R_a * Rotation.from_rotvec(alpha[:, None] * R_a_b)).as_matrix()
    t_a, t_b = reference.poses[a, :3, 3], reference.poses[b, :3, 3]
    poses[ok, :3, 3] = t_a + alpha[:, None] * (t_b - t_a)
    return poses, ok


def read_tum_depth_png(path: Path) -> NDArray[np.float32]:
    """A TUM depth image: single-channel 16-bit PNG, 5000 units a metre -> (H, W) float32 metres, 0 = none."""
    raw = read_png(path, what="depth")
    # Pillow decodes 16-bit greyscale PNGs as uint16 (mode I;16) or int32 (mode I); 8-bit is not TUM depth.
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32):
        raise ReaderError(
            f"{path}: TUM depth must be a single-channel 16-bit PNG, got shape {raw.shape} dtype {raw.dtype}"
        )
    return np.asarray(raw.astype(np.float32) / np.float32(TUM_DEPTH_UNITS_PER_M), dtype=np.float32)


def read_tum_rgbd(path: str | Path, *, max_gt_gap_s: float = 0.1) -> Capture:
    """Read a TUM RGB-D sequence folder (depth frames load lazily; every listed image must exist).

    Frames are stamped with depth.txt's stamps; groundtruth.txt (optional) interpolated to them is the
    reference trajectory and each frame's ``T_world_camera``.
    """
    root = Path(path)
    if not is_tum_rgbd(root):
        raise ReaderError(f"{root}: not a TUM RGB-D sequence (depth.txt is missing)")
    depth_list = root / "depth.txt"
    stamps, files, lines = read_stamp_list(depth_list, root)
    for i, f in enumerate(files):
        if not f.is_file():
            raise ReaderError(f"{depth_list}:{lines[i]}: depth image {f} of frame {i} is missing")
    K, intrinsics_note = tum_intrinsics(root)
    notes: list[str] = [intrinsics_note]
    poses: NDArray[np.float64] | None = None
    has_pose = np.zeros(len(stamps), dtype=bool)
    reference: Trajectory | None = None
    gt_path = root / "groundtruth.txt"
    if gt_path.is_file():
        ground_truth = read_tum(gt_path)
        poses, has_pose = interpolate_poses(ground_truth, stamps, max_gap_s=max_gt_gap_s)
        if np.any(has_pose):
            reference = Trajectory(stamps[has_pose], poses[has_pose])
        outside = int(np.count_nonzero(~has_pose))
        if outside:
            first = int(np.flatnonzero(~has_pose)[0])
            notes.append(
                f"{outside} of {len(stamps)} depth frames (first: frame {first}, stamp {stamps[first]:.6f}) lie"
                f" outside groundtruth.txt's span {ground_truth.stamps[0]:.6f}-{ground_truth.stamps[-1]:.6f} s"
                f" or in a gap over {max_gt_gap_s} s: they have no reference pose"
            )
    else:
        notes.append("no groundtruth.txt: no reference trajectory")
    if (root / "accelerometer.txt").is_file():
        notes.append("accelerometer.txt (the Kinect's tilt sensor) is not used")
    first_depth = read_tum_depth_png(files[0])
    shape = first_depth.shape

    def load(i: int, depth: NDArray[np.float32] | None = None) -> DepthFrame:
        depth = read_tum_depth_png(files[i]) if depth is None else depth
        if depth.shape != shape:
            raise ReaderError(
                f"{files[i]}: depth frame {i} is {depth.shape[1]}x{depth.shape[0]}, the sequence is"
                f" {shape[1]}x{shape[0]}"
            )
        pose = poses[i] if poses is not None and has_pose[i] else None
        try:
            return DepthFrame(depth, K, float(stamps[i]), i, None, pose, str(files[i]))
        except DepthError as err:
            raise ReaderError(str(err)) from err

    load(0, first_depth)  # intrinsics that do not fit the images fail here, not in the middle of a run
    return Capture(root.name, LazyFrames(len(stamps), load), reference, None, "tum-rgbd", tuple(notes))
