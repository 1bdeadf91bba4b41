"""The service's artefacts as bytes (plyfile, trimesh, Pillow): what Open3D, trimesh and Pillow read back."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from lidarslam.io.map_server import read_pgm
from lidarslam.io.pointcloud import read_ply
from lidarslam.service.render import pgm, ply_mesh, ply_points, png

VERTICES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.5]])
TRIANGLES = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3]], dtype=np.int64)


def test_ply_points_reads_back(tmp_path: Path) -> None:
    pts = np.random.default_rng(1).normal(size=(40, 3))
    data = ply_points(pts)
    head, _, body = data.partition(b"end_header\n")
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n") and b"element vertex 40\n" in head
    assert len(body) == 40 * 12
    (tmp_path / "map.ply").write_bytes(data)
    np.testing.assert_allclose(read_ply(tmp_path / "map.ply").points, pts, atol=1e-6)
    assert ply_points(np.zeros((0, 3))).endswith(b"end_header\n")


def test_ply_mesh_reads_back_in_open3d_and_trimesh(tmp_path: Path) -> None:
    import open3d as o3d
    import trimesh

    data = ply_mesh(VERTICES, TRIANGLES)
    head, _, body = data.partition(b"end_header\n")
    assert b"property list uchar int vertex_indices" in head and len(body) == 12 * 4 + 13 * 3
    (tmp_path / "mesh.ply").write_bytes(data)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(mesh.vertices), VERTICES, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(mesh.triangles), TRIANGLES)
    tm = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    np.testing.assert_array_equal(np.asarray(tm.faces), TRIANGLES)


def test_pgm_and_png_read_back(tmp_path: Path) -> None:
    from PIL import Image

    img = np.array([[0, 205, 254], [254, 0, 205]], dtype=np.uint8)
    data = pgm(img)
    assert data.startswith(b"P5")
    (tmp_path / "map.pgm").write_bytes(data)
    np.testing.assert_array_equal(read_pgm(tmp_path / "map.pgm"), img)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png(img)))), img)
