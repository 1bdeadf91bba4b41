"""Export formats read back by the libraries the field uses: laspy (LAS/LAZ), Open3D (PCD), trimesh (GLB/glTF),
KITTI rows parsed; and a run folder converted whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.geometry.se3 import matrix_from_quaternion
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.export import export_run, read_kitti, read_mesh, write_gltf, write_kitti, write_las, write_pcd_open3d
from lidarslam.io.pointcloud import write_ply
from lidarslam.io.tum import write_tum

POINTS = np.random.default_rng(1).uniform([-5, -3, 0], [5, 3, 2.5], (500, 3))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_and_laz_read_back_with_laspy(tmp_path: Path, suffix: str) -> None:
    import laspy

    path = tmp_path / f"map{suffix}"
    write_las(path, POINTS)
    las = laspy.read(path)
    assert las.header.point_count == len(POINTS) and las.header.are_points_compressed == (suffix == ".laz")
    np.testing.assert_allclose(np.column_stack((las.x, las.y, las.z)), POINTS, atol=1e-4)


def test_pcd_reads_back_with_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    write_pcd_open3d(tmp_path / "map.pcd", POINTS)
    cloud = o3d.io.read_point_cloud(str(tmp_path / "map.pcd"))
    np.testing.assert_allclose(np.asarray(cloud.points), POINTS, atol=1e-6)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_loads_in_trimesh(tmp_path: Path, suffix: str) -> None:
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    colors = np.tile(np.array([[200, 100, 50, 255]], np.uint8), (len(box.vertices), 1))
    write_gltf(tmp_path / f"mesh{suffix}", box.vertices, box.faces, colors)
    loaded = trimesh.load(tmp_path / f"mesh{suffix}", force="mesh")
    assert len(loaded.faces) == len(box.faces)
    np.testing.assert_allclose(loaded.bounds, box.bounds, atol=1e-6)
    assert tuple(loaded.visual.vertex_colors[0]) == (200, 100, 50, 255)


def test_kitti_rows(tmp_path: Path) -> None:
    poses = np.stack([matrix_from_quaternion([k, 2.0 * k, 0.5], np.array([0.0, 0.0, np.sin(k / 10), np.cos(k / 10)]))
                      for k in range(5)])
    traj = Trajectory(np.arange(5) * 0.1 + 3.0, poses)
    write_kitti(tmp_path / "t.kitti", traj, times_path=tmp_path / "times.txt")
    rows = [line.split() for line in (tmp_path / "t.kitti").read_text().splitlines()]
    assert len(rows) == 5 and all(len(r) == 12 for r in rows)
    assert float(rows[3][3]) == pytest.approx(3.0) and float(rows[3][7]) == pytest.approx(6.0)
    np.testing.assert_allclose(read_kitti(tmp_path / "t.kitti"), poses, atol=1e-8)
    assert (tmp_path / "times.txt").read_text().split()[1] == "3.100000"
    (tmp_path / "bad.kitti").write_text("1 2 3\n")
    with pytest.raises(ReaderError, match=r"bad\.kitti:1"):
        read_kitti(tmp_path / "bad.kitti")


def run_folder(root: Path, *, mesh: bool) -> Path:
    import trimesh

    root.mkdir()
    (root / "metrics.json").write_text("{}\n")
    write_ply(root / "map.ply", POINTS)
    write_tum(root / "trajectory.tum", Trajectory(np.arange(3.0), np.tile(np.eye(4), (3, 1, 1))))
    if mesh:
        trimesh.creation.icosphere().export(root / "mesh.ply")
    return root


def test_export_run_converts_every_format_with_a_source(tmp_path: Path) -> None:
    run = run_folder(tmp_path / "run", mesh=True)
    written = export_run(run, [])
    assert [p.name for p in written] == ["map.pcd", "map.las", "map.laz", "mesh.glb", "mesh.gltf", "trajectory.kitti"]
    assert (run / "times.txt").is_file()
    assert len(read_mesh(run / "mesh.glb")[1]) == 1280  # icosphere(subdivisions=3)
    only = export_run(run_folder(tmp_path / "flat", mesh=False), ["kitti"], out_dir=tmp_path / "elsewhere")
    assert only == [tmp_path / "elsewhere" / "trajectory.kitti"]


def test_export_run_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="no such run folder"):
        export_run(tmp_path / "none", [])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReaderError, match=r"no metrics\.json"):
        export_run(tmp_path / "empty", [])
    run = run_folder(tmp_path / "run", mesh=False)
    with pytest.raises(ReaderError, match=r"no mesh\.ply or mesh\.obj"):
        export_run(run, ["glb"])
    with pytest.raises(ReaderError, match="unknown export format"):
        export_run(run, ["xyz"])
    (run / "map.ply").write_bytes(b"garbage")
    with pytest.raises(ReaderError, match=r"map\.ply: not a PLY file"):
        export_run(run, ["las"])
