"""``lidarslam localize``: a second pass of the simulated office localized in the first pass's saved map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.geometry import SE2
from lidarslam.io.carmen import write_carmen
from lidarslam.io.tum import read_tum
from lidarslam.sim import sensors, simulate_sequence, worlds

PATH = worlds.office_path(300)


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the map's run folder, a log of a later pass over part of the loop, its own noise and odometry)."""
    d = tmp_path_factory.mktemp("localize")
    write_carmen(d / "map.log", simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH, np.random.default_rng(1)))
    assert main(["slam2d", str(d / "map.log"), "--out", str(d / "map"), "--json"]) == 0
    later = simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[100:160], np.random.default_rng(2))
    write_carmen(d / "later.log", later)
    return d / "map", d / "later.log"


def _in_map_frame(k: int) -> SE2:
    """The simulated truth of scan ``k`` of PATH in the map's frame (the map's first scan is its origin)."""
    return PATH[0].between(PATH[k])


def test_a_later_pass_is_localized_without_an_initial_pose(
    mapped: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_dir, log = mapped
    assert main(["localize", str(log), "--map", str(map_dir), "--out", str(tmp_path / "loc"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scans"] == 60 and not summary["partial"]
    assert summary["first_localized_scan"] is not None and summary["first_localized_scan"] < 10
    assert summary["localized"] >= 50
    body = json.loads((tmp_path / "loc" / "localization.json").read_text())
    assert body["summary"] == summary and len(body["scans"]) == 60
    errors = []
    for row in body["scans"]:
        assert row["status"] in ("global", "tracked", "lost", "not localized")
        if row["pose"] is not None and row["status"] != "lost":
            errors.append(_in_map_frame(100 + row["scan"]).between(SE2(*row["pose"])).translation_norm)
            assert len(row["covariance"]) == 3 and 0.6 <= row["score"] <= 1.0
    assert max(errors) < 0.15 and float(np.median(errors)) < 0.05
    trajectory = read_tum(tmp_path / "loc" / "trajectory.tum")
    assert len(trajectory) == sum(row["pose"] is not None for row in body["scans"])


def test_a_given_initial_pose_is_used(mapped: tuple[Path, Path], tmp_path: Path) -> None:
    map_dir, log = mapped
    start = _in_map_frame(100) @ SE2(0.1, 0.05, 0.02)
    args = ["localize", str(log), "--map", str(map_dir), "--out", str(tmp_path / "loc"), "--json",
            "--initial", str(start.x), str(start.y), str(start.theta)]  # fmt: skip
    assert main(args) == 0
    first = json.loads((tmp_path / "loc" / "localization.json").read_text())["scans"][0]
    assert first["status"] == "tracked"
    assert _in_map_frame(100).between(SE2(*first["pose"])).translation_norm < 0.05


def test_a_folder_without_a_map_is_a_one_line_error(
    mapped: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, log = mapped
    (tmp_path / "empty").mkdir()
    assert main(["localize", str(log), "--map", str(tmp_path / "empty"), "--out", str(tmp_path / "loc")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and str(tmp_path / "empty") in err
    assert not (tmp_path / "loc").exists()
