"""``lidarslam slam2d``'s odometry modes and bad input, run as a user runs it (subprocess): ``--no-odometry``;
lidar only chosen by itself for a log without odometry; metrics.json's ``"odometry"``; a log whose last
line is cut mid-record warns once naming the file and line; other malformed lines stay one error line, exit 1."""

from __future__ import annotations

import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.io.carmen import write_carmen
from lidarslam.io.rosbag.scans import write_rosbag
from lidarslam.sim import sensors, simulate_sequence, worlds

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("odometry")
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(40), np.random.default_rng(4))
    write_carmen(root / "office.log", scans)
    write_rosbag(root / "office.bag", scans)  # LaserScan messages only: no odometry
    lines = (root / "office.log").read_text().splitlines(keepends=True)
    with gzip.open(root / "cut.log.gz", "wt", encoding="ascii") as fh:
        fh.write("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])  # the gzip stream itself is whole
    (root / "bad.log").write_text("".join(lines[:5]) + lines[5][:60] + "\n" + "".join(lines[6:]))
    return root


def slam2d(log: Path, out: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str], dict, dict]:
    proc = subprocess.run([*CLI, "slam2d", str(log), "--out", str(out), *extra], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    config = json.loads((out / "config.json").read_text())
    return proc, metrics, config


def test_logged_odometry_and_no_odometry(logs: Path) -> None:
    _, metrics, config = slam2d(logs / "office.log", logs / "a")
    assert metrics["odometry"] == "logged" and config["frontend"]["use_odometry"] is True
    proc, metrics, config = slam2d(logs / "office.log", logs / "c", "--no-odometry", "--json")
    assert json.loads(proc.stdout)["odometry"] == metrics["odometry"] == "none (--no-odometry)"
    assert config["frontend"]["use_odometry"] is False
    assert metrics["scans_used"] == 40


def test_a_log_without_odometry_is_lidar_only_by_itself(logs: Path) -> None:
    _, metrics, config = slam2d(logs / "office.bag", logs / "bag")
    assert metrics["odometry"] == "none (the log has none)"
    assert config["frontend"]["use_odometry"] is False


def test_config_turning_odometry_off_is_said(logs: Path) -> None:
    cfg = logs / "off.toml"
    cfg.write_text("[frontend]\nuse_odometry = false\n")
    _, metrics, _ = slam2d(logs / "office.log", logs / "off", "--config", str(cfg))
    assert metrics["odometry"] == "none (frontend.use_odometry = false)"


def test_cut_last_line_warns_once_and_runs(logs: Path) -> None:
    proc, metrics, _ = slam2d(logs / "cut.log.gz", logs / "cut")
    warning = f"warning: {logs / 'cut.log.gz'}: line 42: the last line is cut mid-record"
    assert [line for line in proc.stderr.splitlines() if line.startswith("warning:")] == [
        next(line for line in proc.stderr.splitlines() if line.startswith(warning))
    ]
    assert metrics["scans_in"] == 39 and metrics["warnings"][0].startswith(warning.removeprefix("warning: "))
    assert proc.stdout.startswith("39 scans")


def test_other_malformed_lines_stay_one_error_line(logs: Path) -> None:
    proc = subprocess.run([*CLI, "slam2d", str(logs / "bad.log"), "--out", str(logs / "bad")], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 1
    (line,) = proc.stderr.splitlines()
    assert re.fullmatch(rf"error: {re.escape(str(logs / 'bad.log'))}: line 6: FLASER with 361 beams needs 370 "
                        r"fields, has \d+", line), line  # fmt: skip
    assert not (logs / "bad").exists()
