"""``lidarslam slam2d LOG --continue DIR``: a later log of the simulated office extends the saved map."""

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
from lidarslam.slam2d.mapfile import load_map2d

PATH = worlds.office_path(300)


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the run folder of the loop's first half, a log of a later pass from inside it round the rest)."""
    d = tmp_path_factory.mktemp("continue")
    write_carmen(d / "first.log",
                 simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[:150], np.random.default_rng(1)))
    assert main(["slam2d", str(d / "first.log"), "--out", str(d / "first"), "--json"]) == 0
    write_carmen(d / "later.log",
                 simulate_sequence(worlds.office(), sensors.SICK_LMS, PATH[120:], np.random.default_rng(2)))
    return d / "first", d / "later.log"


def test_the_later_log_extends_the_map(
    mapped: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, later = mapped
    out = tmp_path / "both"
    assert main(["slam2d", str(later), "--continue", str(first), "--out", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    saved = load_map2d(first)
    assert metrics["map_keyframes"] == len(saved.keyframes) < metrics["keyframes"]
    both = load_map2d(out)
    assert len(both.keyframes) == metrics["keyframes"]
    trajectory = read_tum(out / "trajectory.tum")
    assert len(trajectory) == len(PATH) - 120
    # in the saved map's frame: the scans inside the first session's map sit where the map has them
    for k in (0, 15, 29):
        T = SE2(float(trajectory.positions[k, 0]), float(trajectory.positions[k, 1]), 0.0)
        assert PATH[0].between(PATH[120 + k]).between(T).translation_norm < 0.08
    # the map of both sessions covers the whole loop: larger than the first session's
    first_grid = (first / "map.pgm").stat().st_size
    assert (out / "map.pgm").stat().st_size > first_grid


def test_a_folder_without_a_map_is_a_one_line_error(
    mapped: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, later = mapped
    (tmp_path / "empty").mkdir()
    assert main(["slam2d", str(later), "--continue", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "map2d.npz" in err
    assert not (tmp_path / "o").exists()


def test_a_log_of_another_place_is_refused_and_nothing_is_written(
    mapped: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, _ = mapped
    path = [SE2(1.0 + 0.2 * k, 0.0, 0.0) for k in range(30)]
    write_carmen(tmp_path / "corridor.log",
                 simulate_sequence(worlds.corridor(40.0), sensors.SICK_LMS, path, np.random.default_rng(5)))
    out = tmp_path / "o"
    assert main(["slam2d", str(tmp_path / "corridor.log"), "--continue", str(first), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: not localized in the map") and "\n" not in err
    assert not out.exists()
