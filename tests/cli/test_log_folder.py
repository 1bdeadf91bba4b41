"""A folder given as LOG (or CAPTURE) that is not one itself: one line naming the logs inside, exit 1."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("logs")
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(3), np.random.default_rng(0))
    write_carmen(root / "office.clf", scans)
    write_carmen(root / "again.log.gz", scans)
    (root / "office.relations").write_text("0.0 1.0 0.1 0.0 0 0 0 0.01\n")  # a sibling that is no log
    (root / "notes.txt").write_text("hello\n")
    return root


def one_error_line(args: list[str]) -> str:
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    (line,) = proc.stderr.splitlines()
    return line


@pytest.mark.parametrize("command", [["slam2d", "{}", "--out", "{}/out"], ["match", "{}"], ["bench", "match", "{}"]])
def test_a_folder_of_logs_names_them(folder: Path, command: list[str]) -> None:
    line = one_error_line([part.format(folder) for part in command])
    assert line == (f"error: {folder} is a folder, not a 2D log; the ones in it: again.log.gz, office.clf; "
                    f"give one, e.g. {folder / 'again.log.gz'}")  # fmt: skip
    assert not (folder / "out").exists()


def test_a_folder_with_one_log_names_it(tmp_path: Path) -> None:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(2), np.random.default_rng(0))
    write_carmen(tmp_path / "only.clf", scans)
    line = one_error_line(["match", str(tmp_path)])
    only = tmp_path / "only.clf"
    assert line == f"error: {tmp_path} is a folder, not a 2D log; the one in it is only.clf: give {only}"


def test_replay_of_a_folder_without_captures_says_what_it_looks_for(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("nothing to map\n")
    line = one_error_line(["replay", str(tmp_path), "--url", "http://127.0.0.1:9"])
    assert line == (f"error: {tmp_path} is a folder, not a 2D log or a depth capture, and holds no 2D log "
                    "(CARMEN .clf/.log, ROS bag, Hokuyo/YDLIDAR .dat) or depth capture")  # fmt: skip


def test_map3d_of_a_folder_of_captures_names_them(tmp_path: Path) -> None:
    from lidarslam.io.stray import write_stray
    from lidarslam.sim.depth_camera import synthetic_frames

    frames = synthetic_frames(2, shape=(48, 64), rate_hz=10.0)
    for name in ("office", "kitchen"):
        write_stray(tmp_path / name, frames, color_size=(640, 480))
    line = one_error_line(["map3d", str(tmp_path), "--out", str(tmp_path / "out")])
    assert line == (f"error: {tmp_path} is a folder of depth captures, not one: kitchen/, office/; give one, "
                    f"e.g. {tmp_path / 'kitchen'}")  # fmt: skip
