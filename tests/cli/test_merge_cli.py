"""``lidarslam merge A B --out C`` on two slam2d runs of the simulated office."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.geometry import SE2
from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d.mapfile import load_map2d

PATH = worlds.office_path(300)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("merge")
    for name, poses, seed in (("a", PATH[:170], 1), ("b", PATH[130:], 2)):
        write_carmen(d / f"{name}.log",
                     simulate_sequence(worlds.office(), sensors.SICK_LMS, poses, np.random.default_rng(seed)))
        assert main(["slam2d", str(d / f"{name}.log"), "--out", str(d / name), "--json"]) == 0
    corridor = [SE2(1.0 + 0.2 * k, 0.0, 0.0) for k in range(40)]
    write_carmen(d / "corridor.log",
                 simulate_sequence(worlds.corridor(40.0), sensors.SICK_LMS, corridor, np.random.default_rng(3)))
    assert main(["slam2d", str(d / "corridor.log"), "--out", str(d / "corridor"), "--json"]) == 0
    return d


def test_two_runs_merge_into_one_map_folder(runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    out = tmp_path / "c"
    assert main(["merge", str(runs / "a"), str(runs / "b"), "--out", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    merged = load_map2d(out)
    assert len(merged.keyframes) == metrics["keyframes"] == metrics["keyframes_first"] + metrics["keyframes_second"]
    assert metrics["merge_edges"] >= 5
    for name in ("map.pgm", "map.yaml", "map.png", "map.ply", "graph.g2o", "config.json", "metrics.json"):
        assert (out / name).stat().st_size > 0
    truth = PATH[0].between(PATH[130])
    assert truth.between(SE2(*metrics["T_first_second"])).translation_norm < 0.1


def test_maps_that_do_not_overlap_are_one_line_and_nothing_is_written(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    out = tmp_path / "c"
    assert main(["merge", str(runs / "a"), str(runs / "corridor"), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: the maps do not overlap") and "\n" not in err
    assert not out.exists()
