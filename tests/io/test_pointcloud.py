"""PLY and PCD point clouds (plyfile, Open3D): roundtrips, what other tools read back, clean errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError, WriterError
from lidarslam.io.pointcloud import read_pcd, read_ply, write_pcd, write_ply

RNG = np.random.default_rng(7)
POINTS = RNG.normal(size=(50, 3)) * 5.0
NORMALS = POINTS / np.linalg.norm(POINTS, axis=1, keepdims=True)
COLORS = RNG.random((50, 3))


def test_ply_roundtrip_with_normals_and_colours(tmp_path: Path) -> None:
    write_ply(tmp_path / "a.ply", POINTS, normals=NORMALS, colors=COLORS)
    cloud = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(cloud.points, POINTS, atol=1e-5)  # float32 on disk
    assert cloud.normals is not None and cloud.colors is not None
    np.testing.assert_allclose(cloud.normals, NORMALS, atol=1e-6)
    np.testing.assert_allclose(cloud.colors, np.round(COLORS * 255) / 255)


def test_ply_layout_is_what_open3d_and_cloudcompare_read(tmp_path: Path) -> None:
    import open3d as o3d

    write_ply(tmp_path / "a.ply", POINTS, normals=NORMALS)
    head, _, body = (tmp_path / "a.ply").read_bytes().partition(b"end_header\n")
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert b"property float x\nproperty float y\nproperty float z\nproperty float nx" in head
    assert len(body) == 50 * 24
    cloud = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), POINTS, atol=1e-5)
    assert cloud.has_normals()


def test_ply_ascii_and_big_endian_with_faces_after_vertices(tmp_path: Path) -> None:
    head = "element vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
    head += "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    (tmp_path / "a.ply").write_text(f"ply\nformat ascii 1.0\n{head}0 1 2\n3 4 5\n3 0 1 1\n")
    np.testing.assert_array_equal(read_ply(tmp_path / "a.ply").points, [[0, 1, 2], [3, 4, 5]])
    body = np.arange(6, dtype=">f8").tobytes() + b"\x03" + np.array([0, 1, 1], ">i4").tobytes()
    (tmp_path / "b.ply").write_bytes(f"ply\nformat binary_big_endian 1.0\n{head}".encode() + body)
    np.testing.assert_array_equal(read_ply(tmp_path / "b.ply").points, [[0, 1, 2], [3, 4, 5]])


def test_ply_errors_name_the_file_and_the_fault(tmp_path: Path) -> None:
    write_ply(tmp_path / "a.ply", POINTS)
    raw = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:-7])
    with pytest.raises(ReaderError, match=r"cut\.ply: truncated .*vertex"):
        read_ply(tmp_path / "cut.ply")
    (tmp_path / "junk.ply").write_bytes(b"hello\n")
    with pytest.raises(ReaderError, match=r"junk\.ply: not a PLY file"):
        read_ply(tmp_path / "junk.ply")
    (tmp_path / "noxyz.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(ReaderError, match=r"noxyz\.ply: vertex element needs scalar x, y, z"):
        read_ply(tmp_path / "noxyz.ply")
    nan = raw.replace(np.float32(POINTS[0, 0]).tobytes(), np.float32("nan").tobytes(), 1)
    (tmp_path / "nan.ply").write_bytes(nan)
    with pytest.raises(ReaderError, match="NaN"):
        read_ply(tmp_path / "nan.ply")
    bomb = "ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
    bomb += "property float x\nproperty float y\nproperty float z\n"
    bomb += "element face 2147483648\nproperty list uchar int vertex_indices\nend_header\n"
    (tmp_path / "bomb.ply").write_bytes(bomb.encode() + bytes(16))  # faces would be 17 GB of Python objects
    with pytest.raises(ReaderError, match=r"bomb\.ply: truncated PLY: its header declares 2147483649 rows"):
        read_ply(tmp_path / "bomb.ply")
    with pytest.raises(ReaderError, match=r"missing\.ply: cannot read PLY"):
        read_ply(tmp_path / "missing.ply")
    with pytest.raises(WriterError, match="cannot write PLY"):
        write_ply(tmp_path / "no" / "such" / "dir.ply", POINTS)
    with pytest.raises(WriterError, match=r"\(N, 3\)"):
        write_ply(tmp_path / "flat.ply", POINTS[:, :2])


def test_pcd_roundtrip_and_errors(tmp_path: Path) -> None:
    write_pcd(tmp_path / "a.pcd", POINTS)
    head = (tmp_path / "a.pcd").read_bytes()[:200]
    assert b"FIELDS x y z" in head and b"SIZE 4 4 4" in head and b"DATA binary" in head
    np.testing.assert_allclose(read_pcd(tmp_path / "a.pcd").points, POINTS, atol=1e-5)
    with pytest.raises(WriterError, match="cannot write PCD"):
        write_pcd(tmp_path / "no" / "dir.pcd", POINTS)
