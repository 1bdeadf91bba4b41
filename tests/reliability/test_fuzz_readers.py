"""Property-based fuzzing of every reader: truncated, corrupted and random inputs either parse or raise a
:class:`LidarSlamError` with a message; nothing else escapes and nothing hangs.

Seeds are valid files written by the project's own writers (and, when ../shared/data is present, the head of
the real recordings); hypothesis then truncates them, flips bits, deletes and inserts bytes, and replaces
whitespace-separated tokens with hostile numbers. Folder formats (ROS2 bag, Stray, ARKit raw, 7-Scenes) get one
of their files mutated. ``LIDARSLAM_FUZZ_EXAMPLES`` sets the examples per reader (default 30, ``make soak``
runs thousands); ``LIDARSLAM_FUZZ_STATS`` names a JSON file that receives the counts per reader.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidarslam.errors import LidarSlamError

SHARED = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data").resolve()
EXAMPLES = int(os.environ.get("LIDARSLAM_FUZZ_EXAMPLES", "30"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=5000,  # ms per example: a reader that loops on bad input fails here
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    derandomize=EXAMPLES <= 100,  # the quick run in `make test` is reproducible; long runs explore
    database=None,
)
HOSTILE_TOKENS = ["nan", "-nan", "inf", "-inf", "1e309", "-1", "0", "-0", "1e-320", "99999999999999999999",
                  "2147483648", "-2147483649", "abc", "", "1,5", "0x10", "\x00", "é", "1e5", "3"]  # fmt: skip

SOUP_TOKENS = [*HOSTILE_TOKENS, "FLASER", "ODOM", "RAWLASER1", "ROBOTLASER1", "ply", "end_header", "element",
               "vertex", "property", "float", "x", "FIELDS", "DATA", "ascii", "#", "1", "2", "10", "361"]  # fmt: skip
STATS: dict[str, dict[str, int]] = {}


@pytest.fixture(scope="module", autouse=True)
def _write_stats() -> Iterator[None]:
    yield
    out = os.environ.get("LIDARSLAM_FUZZ_STATS")
    if out:
        Path(out).write_text(json.dumps(STATS, indent=1, sort_keys=True))


def _count(reader: str, outcome: str) -> None:
    row = STATS.setdefault(reader, {"tried": 0, "parsed": 0, "rejected": 0, "escaped": 0})
    row["tried"] += 1
    row[outcome] += 1


def check_clean(reader: str, call: Callable[[], Any], what: str) -> None:
    """Run ``call``: parsing or a LidarSlamError with a message is clean, anything else fails the test."""
    try:
        call()
    except LidarSlamError as err:
        if not str(err).strip():
            _count(reader, "escaped")
            raise AssertionError(f"{reader}: {type(err).__name__} without a message on {what}") from err
        _count(reader, "rejected")
        return
    except Exception as err:
        _count(reader, "escaped")
        raise AssertionError(f"{reader}: {type(err).__name__} escaped on {what}: {err}") from err
    _count(reader, "parsed")


# ---------------------------------------------------------------- mutations


@st.composite
def mutations(draw: st.DrawFn, text: bool) -> list[tuple[Any, ...]]:
    ops = ["flip", "delete", "insert", "truncate", "duplicate"] + (["token", "token", "line"] if text else [])
    count = draw(st.integers(1, 4))
    out: list[tuple[Any, ...]] = []
    for _ in range(count):
        op = draw(st.sampled_from(ops))
        pos = draw(st.floats(0.0, 1.0, exclude_max=True))
        if op == "flip":
            out.append((op, pos, draw(st.integers(0, 7))))
        elif op == "delete":
            out.append((op, pos, draw(st.integers(1, 64))))
        elif op == "insert":
            out.append((op, pos, draw(st.binary(min_size=1, max_size=16))))
        elif op == "token":
            out.append((op, pos, draw(st.sampled_from(HOSTILE_TOKENS))))
        else:
            out.append((op, pos, 0))
    return out


def mutate(data: bytes, ops: list[tuple[Any, ...]]) -> bytes:
    buf = bytearray(data)
    for op, pos, arg in ops:
        i = int(pos * len(buf)) if buf else 0
        if op == "flip" and buf:
            buf[i] ^= 1 << arg
        elif op == "delete":
            del buf[i : i + arg]
        elif op == "insert":
            buf[i:i] = arg
        elif op == "truncate":
            del buf[i:]
        elif op == "duplicate":  # a repeated slice: lengths and counts stop matching
            buf[i:i] = buf[i : i + 32]
        elif op == "token":
            tokens = bytes(buf).split(b" ")
            k = int(pos * len(tokens))
            tokens[k] = arg.encode("utf-8")
            buf = bytearray(b" ".join(tokens))
        elif op == "line":
            lines = bytes(buf).split(b"\n")
            del lines[int(pos * len(lines))]
            buf = bytearray(b"\n".join(lines))
    return bytes(buf)


# ---------------------------------------------------------------- seeds


def _sim_scans(sensor_name: str, n: int) -> list[Any]:
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = getattr(sensors, sensor_name)
    return list(simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(3)))


def _real_head(rel: str, lines: int) -> bytes | None:
    path = SHARED / rel
    if not path.is_file():
        return None
    opener: Callable[..., Any] = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rb") as fh:
        return b"".join(fh.readline() for _ in range(lines))


def _depth_frames(n: int = 3, w: int = 16, h: int = 12) -> list[Any]:
    from lidarslam.types.depth import DepthFrame

    rng = np.random.default_rng(5)
    K = np.array([[14.0, 0.0, w / 2], [0.0, 14.0, h / 2], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = (0.1 * i, 0.0, 0.0)
        depth = (1.0 + rng.random((h, w))).astype(np.float32)
        frames.append(DepthFrame(depth, K, 0.1 * i, i, np.full((h, w), 2, np.uint8), T))
    return frames


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Valid seed files per reader: bytes for single files, a folder for folder formats."""
    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.io.carmen import write_carmen
    from lidarslam.io.hokuyo_dat import write_hokuyo_dat
    from lidarslam.io.pointcloud import write_pcd, write_ply
    from lidarslam.io.rosbag.scans import write_rosbag
    from lidarslam.io.stray import write_stray
    from lidarslam.io.tum import write_tum

    root = tmp_path_factory.mktemp("seeds")
    out: dict[str, Any] = {}
    sick = _sim_scans("SICK_LMS", 4)
    write_carmen(root / "a.clf", sick)
    out["carmen"] = [(root / "a.clf").read_bytes()]
    out["carmen_gz"] = [gzip.compress(out["carmen"][0], mtime=0)]
    out["carmen_gz_content"] = out["carmen"]
    real = _real_head("lidar2d/mit-csail/mit-csail.clf", 12)
    if real:
        out["carmen"].append(real)
    real_gz = _real_head("lidar2d/radish-corrected/orebro-corrected.log.gz", 12)
    if real_gz:
        out["carmen_gz"].append(gzip.compress(real_gz, mtime=0))

    urg = _sim_scans("HOKUYO_URG", 4)
    bags = []
    for comp in (None, "bz2", "lz4"):
        path = root / f"b_{comp}.bag"
        write_rosbag(path, [_stamped(s, 1_600_000_000.0) for s in urg], compression=comp)
        bags.append(path.read_bytes())
    if (SHARED / "lidar2d/hokuyo-rosbag1/demo.bag").is_file():  # the bag with the broken index, cut short
        bags.append((SHARED / "lidar2d/hokuyo-rosbag1/demo.bag").read_bytes()[:60_000])
    out["rosbag1"] = bags

    ros2 = root / "ros2bag"
    write_rosbag(ros2, [_stamped(s, 1_600_000_000.0) for s in urg], ros2=True)
    out["rosbag2"] = ros2

    mm = np.stack([np.clip(s.ranges * 1000, 0, 5600) for s in urg[:3]]).astype(np.int64)
    mm = np.nan_to_num(mm, nan=0).astype(np.int64)
    n = mm.shape[0]
    write_hokuyo_dat(root / "h.dat", np.arange(n) * 100_000, np.arange(n) * 40, np.arange(n) * 42, mm)
    out["hokuyo_dat"] = [(root / "h.dat").read_bytes()]
    real = _real_head("lidar2d/hokuyo-urg-mines/exp1.dat", 2)
    if real:
        out["hokuyo_dat"].append(real)

    yd_lines = [", ".join(["12.5", "3.0", "0.14"] + [f"{v:.3f}" for v in np.linspace(0.2, 4.0, 40)]) for _ in range(3)]
    out["ydlidar_dat"] = [("\n".join(yd_lines) + "\n").encode()]
    real = _real_head("lidar2d/ydlidar-x4/run-193828.dat", 2)
    if real:
        out["ydlidar_dat"].append(real)

    frames = _depth_frames()
    write_stray(root / "stray", frames, color_size=(160, 120))
    out["stray"] = root / "stray"
    out["arkit"] = _write_arkit(root / "arkit", frames)
    out["sevenscenes"] = _write_sevenscenes(root / "7scenes", frames)
    out["tum_rgbd"] = _write_tum_rgbd(root / "rgbd_dataset_freiburg1_fuzz", frames)

    pts = np.random.default_rng(2).normal(size=(20, 3))
    write_ply(root / "a.ply", pts, normals=pts / np.linalg.norm(pts, axis=1, keepdims=True), colors=np.abs(pts) % 1)
    ascii_ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    ascii_ply += "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    out["ply"] = [(root / "a.ply").read_bytes(), ascii_ply.encode()]
    write_pcd(root / "a.pcd", pts)
    ascii_pcd = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
    ascii_pcd += "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n0 0 0\n1 nan 2\n"
    out["pcd"] = [(root / "a.pcd").read_bytes(), ascii_pcd.encode()]

    poses = np.stack([f.T_world_camera for f in frames])
    write_tum(root / "t.tum", Trajectory(np.array([0.0, 0.1, 0.2]), poses))
    out["tum"] = [(root / "t.tum").read_bytes()]
    return out


def _stamped(scan: Any, offset: float) -> Any:
    from lidarslam.types import LaserScan

    return LaserScan(ranges=scan.ranges, angles=scan.angles, stamp=offset + scan.stamp,
                     range_min=scan.range_min, range_max=scan.range_max)  # fmt: skip


def _write_arkit(root: Path, frames: list[Any]) -> Path:
    (root / "depth").mkdir(parents=True)
    (root / "confidence").mkdir()
    (root / "metadata.json").write_text(json.dumps({"device_model": "iPhone", "scan_mode": "object"}))
    lines = []
    for i, f in enumerate(frames):
        h, w = f.shape
        f.depth.astype("<f4").tofile(root / "depth" / f"frame_{i:06d}.float32")
        f.confidence.astype(np.uint8).tofile(root / "confidence" / f"frame_{i:06d}.uint8")
        rec = {
            "timestamp": f.stamp,
            "depth_path": f"depth/frame_{i:06d}.float32",
            "confidence_path": f"confidence/frame_{i:06d}.uint8",
            "depth_width": w,
            "depth_height": h,
            "intrinsics_depth": f.K.tolist(),
            "camera_to_world": f.T_world_camera.tolist(),
        }
        lines.append(json.dumps(rec))
    (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
    return root


def _write_sevenscenes(root: Path, frames: list[Any]) -> Path:
    from PIL import Image

    root.mkdir(parents=True)
    for i, f in enumerate(frames):
        Image.fromarray((f.depth * 1000).astype(np.uint16)).save(root / f"frame-{i:06d}.depth.png")
        np.savetxt(root / f"frame-{i:06d}.pose.txt", f.T_world_camera)
    np.savetxt(root / "camera-intrinsics.txt", frames[0].K)
    return root


def _write_tum_rgbd(root: Path, frames: list[Any]) -> Path:
    from PIL import Image

    from lidarslam.geometry.se3 import quaternion_from_matrix

    (root / "depth").mkdir(parents=True)
    lines, gt = ["# depth maps", "# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for f in frames:
        stamp = f"{1305031102.0 + f.stamp:.6f}"
        Image.fromarray((f.depth * 5000).astype(np.uint16)).save(root / "depth" / f"{stamp}.png")
        lines.append(f"{stamp} depth/{stamp}.png")
        t, q = quaternion_from_matrix(f.T_world_camera)
        gt.append(" ".join([stamp, *(f"{v:.9f}" for v in (*t, *q))]))
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    np.savetxt(root / "camera-intrinsics.txt", frames[0].K)  # the small frames' own K, not freiburg1's
    return root


# ---------------------------------------------------------------- readers under test


def _read_scans(path: Path) -> None:
    from lidarslam.io.registry import read_scans

    for scan in read_scans(path):
        scan.points()


def _read_capture(path: Path) -> None:
    from lidarslam.io.depth_registry import read_capture

    capture = read_capture(path)
    for frame in capture.frames:
        frame.points()


def _read_ply(path: Path) -> None:
    from lidarslam.io.pointcloud import read_points

    read_points(path)


def _read_tum(path: Path) -> None:
    from lidarslam.io.tum import read_tum

    read_tum(path)


FILE_READERS: dict[str, tuple[str, Callable[[Path], None], bool]] = {
    # name: (file name, reader, text format)
    "carmen": ("log.clf", _read_scans, True),
    "carmen_gz": ("log.clf.gz", _read_scans, False),
    "carmen_gz_content": ("log.clf.gz", _read_scans, True),  # the text is corrupted, then gzipped
    "rosbag1": ("scans.bag", _read_scans, False),
    "hokuyo_dat": ("exp.dat", _read_scans, True),
    "ydlidar_dat": ("run.dat", _read_scans, True),
    "ply": ("cloud.ply", _read_ply, False),
    "pcd": ("cloud.pcd", _read_ply, False),
    "tum": ("traj.tum", _read_tum, True),
}
FOLDER_READERS: dict[str, Callable[[Path], None]] = {
    "rosbag2": _read_scans,
    "stray": _read_capture,
    "arkit": _read_capture,
    "sevenscenes": _read_capture,
    "tum_rgbd": _read_capture,
}


@pytest.mark.parametrize("reader", sorted(FILE_READERS))
@FUZZ
@given(data=st.data())
def test_corrupted_files_parse_or_fail_cleanly(seeds: dict[str, Any], reader: str, data: st.DataObject) -> None:
    name, read, text = FILE_READERS[reader]
    seed = data.draw(st.sampled_from(seeds[reader]), label="seed")
    ops = data.draw(mutations(text), label="ops")
    blob = mutate(seed, ops)
    if reader == "carmen_gz_content":
        blob = gzip.compress(blob, mtime=0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(blob)
        check_clean(reader, lambda: read(path), f"{len(blob)} bytes after {ops}")


@pytest.mark.parametrize("reader", sorted(FILE_READERS))
@FUZZ
@given(blob=st.binary(max_size=2048))
def test_random_bytes_fail_cleanly(reader: str, blob: bytes) -> None:
    name, read, _ = FILE_READERS[reader]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(blob)
        check_clean(reader, lambda: read(path), f"random {blob[:64]!r}")


@pytest.mark.parametrize("reader", sorted(FOLDER_READERS))
@FUZZ
@given(data=st.data())
def test_corrupted_folders_parse_or_fail_cleanly(seeds: dict[str, Any], reader: str, data: st.DataObject) -> None:
    seed: Path = seeds[reader]
    files = sorted(p.relative_to(seed) for p in seed.rglob("*") if p.is_file())
    target = data.draw(st.sampled_from(files), label="file")
    action = data.draw(st.sampled_from(["mutate", "mutate", "mutate", "remove", "empty"]), label="action")
    ops = data.draw(mutations(target.suffix in (".csv", ".txt", ".jsonl", ".json", ".yaml")), label="ops")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / seed.name
        shutil.copytree(seed, root)
        victim = root / target
        if action == "remove":
            victim.unlink()
        elif action == "empty":
            victim.write_bytes(b"")
        else:
            victim.write_bytes(mutate(victim.read_bytes(), ops))
        check_clean(reader, lambda: FOLDER_READERS[reader](root), f"{action} {target} {ops}")


@pytest.mark.parametrize("reader", sorted(FILE_READERS))
@FUZZ
@given(lines=st.lists(st.lists(st.sampled_from(SOUP_TOKENS), max_size=30), max_size=8))
def test_hostile_token_soup_fails_cleanly(reader: str, lines: list[list[str]]) -> None:
    name, read, _ = FILE_READERS[reader]
    text = "\n".join(" ".join(tokens) for tokens in lines).encode("utf-8")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(text)
        check_clean(reader, lambda: read(path), f"token soup {text[:80]!r}")


def test_the_seeds_themselves_parse(seeds: dict[str, Any]) -> None:
    """The fuzzing starts from valid files: each seed parses (else the mutations prove little)."""
    with tempfile.TemporaryDirectory() as tmp:
        for reader, (name, read, _) in FILE_READERS.items():
            for k, seed in enumerate(seeds[reader][:2] if reader != "rosbag1" else seeds[reader][:3]):
                path = Path(tmp) / f"{k}_{name}"
                path.write_bytes(seed)
                read(path)
    for reader, read_folder in FOLDER_READERS.items():
        read_folder(seeds[reader])


def bomb_png(width: int, height: int, bit_depth: int = 16) -> bytes:
    """A valid-looking greyscale PNG whose IHDR claims ``width`` x ``height`` but holds a few bytes of data."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("reader", ["stray", "sevenscenes", "tum_rgbd"])
@pytest.mark.parametrize("size", [(20_000, 20_000), (100_000, 100_000)])
def test_decompression_bomb_depth_png_is_refused(seeds: dict[str, Any], reader: str, size: tuple[int, int]) -> None:
    import resource

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "capture"
        shutil.copytree(seeds[reader], root)
        pngs = sorted(root.glob("*.depth.png")) if reader == "sevenscenes" else sorted((root / "depth").glob("*.png"))
        pngs[0].write_bytes(bomb_png(*size))
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with pytest.raises(LidarSlamError, match="pixels"):
            FOLDER_READERS[reader](root)
        grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        assert grown_mb < 100, f"reading a bomb PNG grew the peak memory by {grown_mb:.0f} MB"
