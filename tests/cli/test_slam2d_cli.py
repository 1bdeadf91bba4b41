"""CLI smoke: lidarslam slam2d on a simulated CARMEN log, eval relations and eval ate on its output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.carmen import write_carmen
from lidarslam.io.map_server import read_map_server
from lidarslam.io.pointcloud import read_ply
from lidarslam.io.tum import read_tum, write_tum
from lidarslam.sim import sensors, simulate_sequence, worlds

OUTPUTS = ("trajectory.tum", "map.pgm", "map.yaml", "map.png", "map.ply", "graph.g2o", "metrics.json", "config.json")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list]:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(60), np.random.default_rng(4))
    d = tmp_path_factory.mktemp("slam2d")
    log = d / "office.log"
    write_carmen(log, scans)
    config = d / "cfg.toml"
    config.write_text("[grid]\nresolution_m = 0.1\n")
    assert main(["slam2d", str(log), "--out", str(d / "out"), "--config", str(config), "--json", "--plot"]) == 0
    return log, d / "out", scans


def test_outputs_are_written(run_dir: tuple[Path, Path, list], capsys: pytest.CaptureFixture[str]) -> None:
    _, out, scans = run_dir
    for name in (*OUTPUTS, "map_trajectory.png"):
        assert (out / name).is_file(), name
    traj = read_tum(out / "trajectory.tum")
    assert len(traj) == len(scans)
    assert np.allclose(traj.stamps, [s.stamp for s in scans], atol=1e-6)
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("scans_per_s", "real_time_factor", "closures_accepted", "closures_rejected", "time_slam_s"):
        assert key in metrics
    assert json.loads((out / "config.json").read_text())["grid"]["resolution_m"] == 0.1
    assert read_map_server(out / "map.yaml").resolution_m == pytest.approx(0.1)
    assert len(read_ply(out / "map.ply").points) > 100


def test_eval_relations_and_ate(run_dir: tuple[Path, Path, list], capsys: pytest.CaptureFixture[str]) -> None:
    _, out, scans = run_dir
    stamps = np.array([s.stamp for s in scans])
    truth = [s.pose for s in scans]
    rel = out.parent / "truth.relations"
    lines = []
    for i in range(0, len(scans) - 5, 5):
        r = truth[i].between(truth[i + 5])
        lines.append(f"{stamps[i]:.6f} {stamps[i + 5]:.6f} {r.x:.6f} {r.y:.6f} 0 0 0 {r.theta:.6f}")
    rel.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main(["eval", "relations", str(out / "trajectory.tum"), str(rel), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["used"] == len(lines) and result["missing"] == 0
    assert result["trans_mean_m"] < 0.03
    ref = out.parent / "truth.tum"
    write_tum(ref, Trajectory.from_se2(stamps, truth))
    assert main(["eval", "ate", str(out / "trajectory.tum"), str(ref), "--json"]) == 0
    ate = json.loads(capsys.readouterr().out)
    assert ate["pairs"] == len(scans) and ate["rmse_m"] < 0.05


def test_bad_inputs_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["slam2d", str(tmp_path / "missing.log"), "--out", str(tmp_path / "o")]) == 1
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"frontend": {"nope": 1}}')
    log = tmp_path / "x.log"
    log.write_text("# empty\n")
    assert main(["slam2d", str(log), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "bad.json")]) == 1
    assert "unknown field" in capsys.readouterr().err
