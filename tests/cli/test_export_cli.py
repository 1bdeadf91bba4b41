"""``lidarslam export``: a run folder of map3d --mesh converted, and bad input as one line with exit code 1."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lidarslam.cli.main import main
from lidarslam.io.stray import write_stray
from lidarslam.sim.depth_camera import synthetic_frames


def test_export_a_map3d_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import laspy
    import trimesh

    capture = tmp_path / "room"
    write_stray(capture, synthetic_frames(12, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    run = tmp_path / "run"
    assert main(["map3d", str(capture), "--out", str(run), "--mesh", "--json"]) == 0
    capsys.readouterr()
    assert main(["export", str(run), "--format", "laz,glb", "--format", "kitti", "--json"]) == 0
    written = [Path(p).name for p in json.loads(capsys.readouterr().out)["written"]]
    assert written == ["map.laz", "mesh.glb", "trajectory.kitti"]
    assert laspy.read(run / "map.laz").header.point_count > 100
    assert len(trimesh.load(run / "mesh.glb", force="mesh").faces) > 100
    assert len((run / "trajectory.kitti").read_text().splitlines()) == 12


@pytest.mark.parametrize("case", ["missing", "not-a-run", "bad-format"])
def test_export_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str) -> None:
    folder = tmp_path / "run"
    if case != "missing":
        folder.mkdir()
    if case == "bad-format":
        (folder / "metrics.json").write_text("{}")
    assert main(["export", str(folder), "--format", "obj2"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert ("obj2" if case == "bad-format" else str(folder)) in err


def test_the_help_names_every_export_format() -> None:
    from lidarslam.cli.export import FORMAT_NAMES  # spelt out there so that --help needs no numpy
    from lidarslam.io.export import EXPORT_FORMATS

    assert tuple(EXPORT_FORMATS) == FORMAT_NAMES
