"""CLI smoke: lidarslam map3d on a small synthetic Stray capture, and eval clouds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.io.pointcloud import write_ply
from lidarslam.io.stray import write_stray
from lidarslam.io.tum import read_tum
from lidarslam.sim.depth_camera import synthetic_frames


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("stray") / "room"
    write_stray(root, synthetic_frames(40, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    return root


@pytest.mark.parametrize("backend", [None, "seed"])
def test_map3d_writes_the_run_folder(capture: Path, tmp_path: Path, backend: str | None,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    args = ["map3d", str(capture), "--out", str(tmp_path / "run"), "--json"]
    if backend:  # the seed replica grows its map every frame: a quarter of the frames keeps the test quick
        args += ["--backend", backend, "--rate", "15"]
    else:
        args += ["--mesh"]
    assert main(args) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("frames", "processing_s", "frames_per_s", "lost_frames", "ate_rmse_m", "end_drift_m",
                "clouds_estimate", "clouds_reference"):
        assert key in metrics
    n, step = (10, 4) if backend else (40, 1)
    assert metrics["frames"] == n
    traj = read_tum(tmp_path / "run" / "trajectory.tum")
    assert len(traj) == n
    np.testing.assert_allclose(traj.stamps, np.arange(0, 40, step) / 60.0, atol=1e-6)
    assert (tmp_path / "run" / "map.ply").stat().st_size > 1000
    assert json.loads((tmp_path / "run" / "config.json").read_text())["mode"] == (backend or "default")
    assert (tmp_path / "run" / "mesh.ply").exists() == (backend is None)
    if backend is None:
        assert metrics["ate_rmse_m"] < 0.02
        # the map's crispness beside the same keyframes' map at the reference's poses, and that map's file
        assert metrics["crispness"]["spread_p50_cm"] < 2 * metrics["crispness_reference"]["spread_p50_cm"] + 0.5
        assert (tmp_path / "run" / "map_reference.ply").exists()


def test_map3d_rate_and_config_file(capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text('[registration]\nbackend = "small-gicp"\n[loop]\nenabled = false\n')
    args = ["map3d", str(capture), "--out", str(tmp_path / "r"), "--rate", "30", "--config", str(cfg), "--json"]
    assert main(args) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["frames"] == 20 and metrics["backend"] == "small-gicp"


def test_map3d_bad_input_is_one_line_and_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map3d", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "unknown capture layout" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"nope": 1}')
    assert main(["map3d", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(bad)]) == 1
    assert "unknown field" in capsys.readouterr().err


def test_eval_clouds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pts = np.random.default_rng(0).uniform(size=(500, 3))
    write_ply(tmp_path / "a.ply", pts)
    write_ply(tmp_path / "b.ply", pts + np.array([0.0, 0.0, 0.01]))
    assert main(["eval", "clouds", str(tmp_path / "b.ply"), str(tmp_path / "a.ply"), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["hausdorff_m"] <= 0.0101 and m["overlap_fraction"] == 1.0
    assert m["crispness"] is None  # random points in a cube: no surface to measure, the distances still are


def test_eval_clouds_crispness_of_one_map_and_of_two(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(0, 2, (8000, 2)), rng.normal(0, 0.002, 8000)])
    doubled = wall.copy()
    doubled[::2, 2] += 0.06
    write_ply(tmp_path / "wall.ply", wall)
    write_ply(tmp_path / "doubled.ply", doubled)
    assert main(["eval", "clouds", str(tmp_path / "wall.ply"), "--json"]) == 0
    single = json.loads(capsys.readouterr().out)["crispness"]
    assert single["spread_p50_cm"] < 0.5
    assert main(["eval", "clouds", str(tmp_path / "doubled.ply"), str(tmp_path / "wall.ply")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].startswith("crispness of doubled.ply: spread p50 ") and out[2].startswith("crispness of wall.ply")
    assert main(["eval", "clouds", str(tmp_path / "doubled.ply"), str(tmp_path / "wall.ply"), "--json"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert both["crispness"]["spread_p50_cm"] > 2.0 > both["crispness_target"]["spread_p50_cm"]


def test_map3d_mesh_as_obj(capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import open3d as o3d

    args = ["map3d", str(capture), "--out", str(tmp_path / "run"), "--rate", "15", "--mesh", "--mesh-format", "obj",
            "--json"]
    assert main(args) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "run" / "mesh.obj"))
    assert len(mesh.triangles) == metrics["mesh_triangles"] > 100
    assert not (tmp_path / "run" / "mesh.ply").exists()
    assert main(["map3d", str(capture), "--out", str(tmp_path / "o"), "--mesh-format", "stl"]) == 1
    assert "--mesh-format" in capsys.readouterr().err
