"""``lidarslam localize``: a second pass of the simulated office localized in the first pass's saved map."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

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


def _arc(T: SE2, twist: np.ndarray, t: float) -> SE2:
    """``T`` moved for ``t`` seconds at the constant body ``twist``."""
    th = twist[2] * t
    a, b = (np.sin(th) / th, (1.0 - np.cos(th)) / th) if abs(th) > 1e-12 else (1.0, 0.0)
    return T @ SE2(a * twist[0] * t - b * twist[1] * t, b * twist[0] * t + a * twist[1] * t, th)


def test_a_spinning_scanners_sweeps_are_deskewed_as_the_map_took_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A handheld RPLIDAR (10 Hz, turning up to 80 deg/s) in a ROS bag with its beams' timing: a second pass
    localized in the map of the first lands where the map's run put the same places, the sweeps moved to their
    ends by the motion localized so far (1.2 cm median here; 4.6 cm with each sweep taken as one instant)."""
    import itertools

    import lidarslam.slam2d.deskew as deskew_module
    from lidarslam.io.rosbag.scans import write_rosbag
    from lidarslam.sim.simulate import simulate_scan
    from lidarslam.slam2d.localmap import scan_points

    path = worlds.office_path(241, step_m=0.1, max_turn_deg=8.0)
    twists = [a.between(b).as_vector() / 0.1 for a, b in itertools.pairwise(path)]
    sensor, rng, later_rng = sensors.RPLIDAR_A2, np.random.default_rng(0), np.random.default_rng(7)
    dt = 0.1 / sensor.beam_count

    def sweep(i: int, gen: np.random.Generator, t0: float) -> Any:
        return simulate_scan(worlds.office(), sensor, path[i], gen, stamp=t0 + 0.1 * i, twist=twists[i],
                             time_increment=dt)  # fmt: skip

    write_rosbag(tmp_path / "map.bag", [sweep(i, rng, 0.0) for i in range(240)])
    write_rosbag(tmp_path / "later.bag", [sweep(i, later_rng, 100.0) for i in range(40, 120)])
    assert main(["slam2d", str(tmp_path / "map.bag"), "--out", str(tmp_path / "map"), "--json"]) == 0
    mapped = read_tum(tmp_path / "map" / "trajectory.tum").to_se2()

    def tracked(out: str) -> list[dict[str, Any]]:
        assert main(["localize", str(tmp_path / "later.bag"), "--map", str(tmp_path / "map"), "--out",
                     str(tmp_path / out), "--json"]) == 0  # fmt: skip
        rows = [r for r in json.loads((tmp_path / out / "localization.json").read_text())["scans"]
                if r["status"] == "tracked"]  # fmt: skip
        assert len(rows) >= 60
        return rows

    def median_error_m(rows: list[dict[str, Any]]) -> float:
        return float(np.median([mapped[40 + r["scan"]].between(SE2(*r["pose"])).translation_norm for r in rows]))

    rows = tracked("loc")
    span = (sensor.beam_count - 1) * dt  # each scan stamped at its sweep's end, as the map's trajectory is
    assert [r["stamp"] for r in rows] == pytest.approx([100.0 + 0.1 * (40 + r["scan"]) + span for r in rows])
    deskewed = median_error_m(rows)
    def as_one_instant(scan: Any, lo: float, hi: float, twist: np.ndarray) -> tuple[float, np.ndarray]:
        return scan.stamp, scan_points(scan, lo, hi)

    monkeypatch.setattr(deskew_module, "swept_points", as_one_instant)
    as_instant = median_error_m(tracked("loc-instant"))
    assert deskewed < 0.025 and deskewed < 0.5 * as_instant, (deskewed, as_instant)
