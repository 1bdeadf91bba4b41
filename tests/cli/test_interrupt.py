"""Ctrl-C: exit code 130 and one line; a run folder that is whole (``"partial": true`` when cut short) or
absent, never one that looks complete. The subprocess tests run the real entry point with stderr on a
pseudo-terminal, so the progress bar is drawn and SIGINT is sent once it shows scans being mapped."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import last_lines, run_on_terminal

from lidarslam.cli.slam2d import feed_scans
from lidarslam.io.carmen import write_carmen
from lidarslam.io.stray import write_stray
from lidarslam.runs.folder import staged_run_folder, staging_path
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.sim.depth_camera import synthetic_frames


def progress_reached(total: int, after: int) -> Callable[[str], bool]:
    """True once a progress bar shows at least ``after`` of ``total`` done."""

    def reached(shown: str) -> bool:
        return any(int(m) >= after for m in re.findall(rf"(\d+)/{total}\b", shown))

    return reached


def run_and_interrupt(args: list[str], total: int, *, after: int) -> tuple[int, str, str]:
    """Run the CLI with stderr on a terminal; SIGINT once its progress bar shows ``after`` of ``total``.
    (exit code, stdout, what stderr showed)."""
    run = run_on_terminal(args, interrupt_when=progress_reached(total, after))
    assert run.interrupted, f"the progress bar never reached {after}/{total}: {run.tty}"
    return run.code, run.piped, run.tty


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(1500), np.random.default_rng(4))
    log = tmp_path_factory.mktemp("ctrl_c") / "office.log"
    write_carmen(log, scans)
    return log


def test_slam2d_ctrl_c_writes_a_partial_run_and_exits_130(long_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, stdout, stderr = run_and_interrupt(["slam2d", str(long_log), "--out", str(out)], 1500, after=50)
    assert code == 130, stderr
    assert "Traceback" not in stderr
    lines = last_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("interrupted (Ctrl-C) after "), lines
    assert "partial" in lines[0] and str(out) in lines[0]
    assert stdout == ""
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["partial"] is True and metrics["scans_in_log"] == 1500
    assert 50 <= metrics["scans_used"] < 1500
    assert len((out / "trajectory.tum").read_text().splitlines()) == metrics["scans_used"]
    assert not staging_path(out).exists()


def test_map3d_ctrl_c_writes_nothing_and_exits_130(tmp_path: Path) -> None:
    capture = tmp_path / "room"
    write_stray(capture, synthetic_frames(200, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    out = tmp_path / "run"
    code, stdout, stderr = run_and_interrupt(["map3d", str(capture), "--out", str(out)], 200, after=5)
    assert code == 130, stderr
    assert "Traceback" not in stderr
    assert last_lines(stderr) == ["interrupted (Ctrl-C): nothing written"]
    assert stdout == ""
    assert not out.exists() and not staging_path(out).exists()


class FakeSlam:
    """Counts scans; sends itself SIGINT while adding the scans listed in ``interrupt_at`` (one per entry)."""

    def __init__(self, interrupt_at: list[int]) -> None:
        self.added: list[int] = []
        self.interrupt_at = interrupt_at

    def add_scan(self, scan: Any) -> None:
        for _ in range(self.interrupt_at.count(scan)):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # the handler runs here, in the middle of the scan
        self.added.append(scan)


def test_first_ctrl_c_lets_the_scan_finish_then_stops() -> None:
    slam = FakeSlam([3])
    progress: list[int] = []
    assert feed_scans(slam, list(range(10)), progress.append) == (4, True)  # type: ignore[arg-type]
    assert slam.added == [0, 1, 2, 3] and progress == [1, 2, 3, 4]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the usual Ctrl-C is back


def test_second_ctrl_c_stops_at_once() -> None:
    slam = FakeSlam([3, 3])
    with pytest.raises(KeyboardInterrupt):
        feed_scans(slam, list(range(10)), lambda done: None)  # type: ignore[arg-type]
    assert slam.added == [0, 1, 2]
    assert feed_scans(FakeSlam([]), list(range(5)), lambda done: None) == (5, False)  # type: ignore[arg-type]


def test_staged_folder_appears_whole(tmp_path: Path) -> None:
    out = tmp_path / "new" / "run"
    with staged_run_folder(out, outputs=("a.txt", "metrics.json")) as stage:
        (stage / "a.txt").write_text("a")
        assert not out.exists()
        (stage / "metrics.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "metrics.json"]
    assert not staging_path(out).exists()


def test_staged_folder_left_by_an_error_or_ctrl_c_is_removed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    for exc in (RuntimeError("disk full"), KeyboardInterrupt()):
        with pytest.raises(type(exc)), staged_run_folder(out) as stage:
            (stage / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\n")
            raise exc
        assert not out.exists() and not staging_path(out).exists()


def test_staged_folder_replaces_an_earlier_run_and_keeps_other_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    for name in ("trajectory.tum", "map_trajectory.png", "metrics.json", "notes.txt"):
        (out / name).write_text("old")
    with staged_run_folder(out, outputs=("trajectory.tum", "map_trajectory.png", "metrics.json")) as stage:
        (stage / "trajectory.tum").write_text("new")
        (stage / "metrics.json").write_text("new")
    assert {p.name: p.read_text() for p in out.iterdir()} == {
        "trajectory.tum": "new", "metrics.json": "new", "notes.txt": "old"}  # fmt: skip
