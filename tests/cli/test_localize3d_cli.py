"""``lidarslam map3d CAPTURE --map DIR --out OUT``: a synthetic capture localized in the map of an earlier run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.geometry.se3 import matrix_from_quaternion, se3_inverse
from lidarslam.io.stray import write_stray
from lidarslam.io.tum import read_tum
from lidarslam.sim.depth_camera import synthetic_frames


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[np.ndarray]]:
    """(a map3d run folder, a later capture over part of the same sweep, its true poses in the map's frame)."""
    d = tmp_path_factory.mktemp("localize3d")
    frames = synthetic_frames(40, shape=(96, 128), rate_hz=60.0, noise_m=0.002)
    write_stray(d / "room", frames, color_size=(1920, 1440))
    assert main(["map3d", str(d / "room"), "--out", str(d / "map"), "--json"]) == 0
    later = synthetic_frames(40, shape=(96, 128), rate_hz=60.0, noise_m=0.002, seed=1)[20:32]
    write_stray(d / "later", later, color_size=(1920, 1440))
    T_world_map = frames[0].T_world_camera  # the mapper's frame is its first camera
    assert T_world_map is not None
    truth = [se3_inverse(T_world_map) @ f.T_world_camera for f in later if f.T_world_camera is not None]
    return d / "map", d / "later", truth


def test_a_later_capture_is_localized_in_the_map(
    mapped: tuple[Path, Path, list[np.ndarray]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_dir, later, truth = mapped
    out = tmp_path / "loc"
    assert main(["map3d", str(later), "--map", str(map_dir), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == 12 and not summary["partial"]
    assert summary["first_localized_frame"] is not None and summary["first_localized_frame"] <= 2
    assert summary["localized"] >= 10
    body = json.loads((out / "localization.json").read_text())
    assert body["summary"] == summary and len(body["frames"]) == 12
    for row in body["frames"]:
        assert row["status"] in ("global", "tracked", "lost", "not localized")
        if row["pose"] is not None:
            T = matrix_from_quaternion(row["pose"][:3], row["pose"][3:])
            assert np.linalg.norm(T[:3, 3] - truth[row["frame"]][:3, 3]) < 0.05
            assert len(row["covariance"]) == 6 and row["score"] > 0.5
    assert len(read_tum(out / "trajectory.tum")) == summary["localized"]
    assert not (map_dir / "localization.json").exists()  # the map folder is left as it was


@pytest.mark.parametrize("layout", ["missing", "empty", "no map.ply", "bad config"])
def test_a_folder_that_is_no_map3d_run_is_a_one_line_error(
    mapped: tuple[Path, Path, list[np.ndarray]], tmp_path: Path, capsys: pytest.CaptureFixture[str], layout: str
) -> None:
    map_dir, later, _ = mapped
    bad = tmp_path / "bad"
    if layout != "missing":
        bad.mkdir()
    if layout in ("no map.ply", "bad config"):
        for name in ("config.json", "trajectory.tum", "map.ply"):
            (bad / name).write_bytes((map_dir / name).read_bytes())
        if layout == "no map.ply":
            (bad / "map.ply").unlink()
        else:
            (bad / "config.json").write_text('{"mode": "sideways"}')
    assert main(["map3d", str(later), "--map", str(bad), "--out", str(tmp_path / "loc")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and str(bad) in err
    assert not (tmp_path / "loc").exists()


def test_mapping_options_are_refused_with_map(
    mapped: tuple[Path, Path, list[np.ndarray]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_dir, later, _ = mapped
    assert main(["map3d", str(later), "--map", str(map_dir), "--out", str(tmp_path / "loc"), "--mesh"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --mesh") and "\n" not in err
