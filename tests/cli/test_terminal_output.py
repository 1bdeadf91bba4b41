"""What a terminal shows: slam2d's progress bar (not with --json), bench tables that fit 80 columns
without cutting a number, and that are never cut when piped."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_on_terminal

from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

BENCH = ["bench", "match", "sim:office", "--pairs", "3", "--methods", "icp,plicp"]
HEADERS = ("pairs", "t err med cm", "t err p90 cm", "θ err med °", "success", "feat err mean mm", "feat err max mm",
           "ms med", "ms p90", "failures")  # fmt: skip


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(300), np.random.default_rng(2))
    path = tmp_path_factory.mktemp("terminal") / "office.log"
    write_carmen(path, scans)
    return path


def test_slam2d_shows_a_progress_bar_on_a_terminal(log: Path, tmp_path: Path) -> None:
    run = run_on_terminal(["slam2d", str(log), "--out", str(tmp_path / "run")])
    assert run.code == 0, run.tty
    assert re.search(r"slam2d office\.log .* \d+/300 +\d+\.\d scans/s", run.tty), run.tty  # drawn at 10 Hz
    assert run.piped.strip().endswith(f"-> {tmp_path / 'run'}")  # the result line stays on stdout


def test_slam2d_json_draws_no_bar(log: Path, tmp_path: Path) -> None:
    run = run_on_terminal(["slam2d", str(log), "--out", str(tmp_path / "run"), "--json"])
    assert run.code == 0, run.tty
    assert "scans/s" not in run.tty
    assert json.loads(run.piped)["scans_used"] == 300


def test_bench_table_fits_80_columns_without_cutting_numbers() -> None:
    run = run_on_terminal(BENCH, tty="stdout", columns=80)
    assert run.code == 0, run.piped
    lines = run.tty.replace("\r\n", "\n").splitlines()
    assert "…" not in run.tty
    assert max(len(line) for line in lines) <= 80
    for header in HEADERS:  # one row per measure, one column per method
        assert any(line.startswith(f"│ {header} ") for line in lines), header
    assert any(line.startswith("┃ method ") and " icp " in line and " plicp " in line for line in lines)


def test_bench_table_is_whole_when_piped() -> None:
    proc = subprocess.run([sys.executable, "-m", "lidarslam.cli.main", *BENCH], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "…" not in proc.stdout
    header = next(line for line in proc.stdout.splitlines() if line.startswith("┃ method"))
    assert all(h in header for h in HEADERS)
    rows = [line for line in proc.stdout.splitlines() if line.startswith(("│ icp ", "│ plicp "))]
    assert len(rows) == 2 and all(row.count("│") == len(HEADERS) + 2 for row in rows)
