"""``lidarslam replay`` as a user runs it, against a real ``lidarslam serve`` subprocess: the live-view URL
first, a progress bar with the rate on the terminal, a readable summary (not a Python dict), and the note on
how long the capture's own pace takes."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
from cli_helpers import last_lines, run_on_terminal

from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with own_service(tmp_path_factory.mktemp("serve")) as url:
        yield url


@contextmanager
def own_service(folder: Path) -> Iterator[str]:
    """``lidarslam serve --port 0`` with its worker in a thread; its base URL."""
    db = folder / "replay.db"
    args = ["serve", "--port", "0", "--db", f"sqlite:///{db}", "--worker-mode", "thread", "--admin-token", "adm"]
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        found = re.match(r"lidarslam service on (http://127\.0\.0\.1:\d+) ", proc.stdout.readline())
        assert found, "serve printed no URL"
        yield found.group(1)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def office_log(path: Path, n: int, rate_hz: float = 10.0) -> Path:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(n), np.random.default_rng(0))
    write_carmen(path, [replace(scan, stamp=k / rate_hz) for k, scan in enumerate(scans)])
    return path


def test_replay_prints_the_view_url_first_a_bar_and_a_readable_summary(service: str, tmp_path: Path) -> None:
    log = office_log(tmp_path / "office.log", 30)
    out = tmp_path / "live"
    run = run_on_terminal(["replay", str(log), "--url", service, "--rate", "0", "--wait", "--out", str(out)],
                          tty="stderr", columns=80, timeout=240)  # fmt: skip
    assert run.code == 0, run.tty + run.piped
    assert "Traceback" not in run.tty
    lines = run.piped.splitlines()
    view = re.fullmatch(r"live view: (http://127\.0\.0\.1:\d+/view/([0-9a-f]+)#token=(\S+))", lines[0])
    assert view, lines[0]
    sid, token = view.group(2), view.group(3)
    assert httpx.get(view.group(1).split("#")[0], timeout=10).status_code == 200  # the page the URL opens
    status = httpx.get(f"{service}/api/v1/sessions/{sid}", headers={"Authorization": f"Bearer {token}"}).json()
    assert status["frames_processed"] == 30  # the URL's token opens that very session
    # the bars on the terminal: sending with its rate, then mapping
    assert re.search(r"replay sending .* 30/30 +\d+\.\d frames/s", run.tty), run.tty
    assert re.search(r"replay mapping .*/30 +\d+\.\d frames/s", run.tty), run.tty
    assert last_lines(run.tty) == []  # the bars are gone once the summary is printed
    summary = "\n".join(lines[1:])
    assert "{" not in summary and "'" not in summary  # not a Python dict
    assert re.match(rf"session {sid}: sent 30 frames in \d+\.\d s \(\d+\.\d frames/s, 95 % of uploads under \d+ ms",
                    lines[1])  # fmt: skip
    assert "mapped 30 frames, no errors" in summary
    assert f"wrote {out}: trajectory.tum, map.ply, map.pgm, map.yaml, map.png" in summary
    assert len((out / "trajectory.tum").read_text().splitlines()) == 30


def test_replay_at_the_capture_pace_says_how_long(service: str, tmp_path: Path) -> None:
    """A log of 40 s at its own pace: one line on stderr says so and names --rate 0 (Ctrl-C stops it)."""
    log = office_log(tmp_path / "slow.log", 41, rate_hz=1.0)
    run = run_on_terminal(["replay", str(log), "--url", service], tty="stderr",
                          interrupt_when=lambda shown: "frames/s" in shown, timeout=120)  # fmt: skip
    assert run.interrupted and run.code == 130
    assert run.piped.splitlines()[0].startswith("live view: ")
    assert "sending at the capture's own pace: 40 s (--rate 0: as fast as the service accepts" in run.tty
    assert "Traceback" not in run.tty


def test_replay_json_is_one_object_with_the_view_url(service: str, tmp_path: Path) -> None:
    import json

    log = office_log(tmp_path / "json.log", 3)
    proc = subprocess.run([*CLI, "replay", str(log), "--url", service, "--rate", "0", "--json"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (line,) = proc.stdout.splitlines()
    summary = json.loads(line)
    assert summary["frames"] == 3 and summary["view"].endswith(f"/view/{summary['session']}#token={summary['token']}")
    assert proc.stderr == ""


def test_replay_refuses_a_negative_rate(tmp_path: Path) -> None:
    log = office_log(tmp_path / "neg.log", 2)
    proc = subprocess.run([*CLI, "replay", str(log), "--rate", "-1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.splitlines() == ["error: --rate -1: a rate is 0 (as fast as the service accepts) or positive"]


def test_the_service_maps_like_slam2d_on_float32_ranges_without_finish(tmp_path: Path) -> None:
    """Why the service's mit-csail trajectory is not slam2d's (README, "The service and slam2d"): ranges travel
    as float32, and a live session never ends, so Slam2D.finish() (the final refinement) never runs. With both
    reproduced offline the trajectories agree to the TUM file's last digit. A serve of its own and the offline run
    in a subprocess: both load the SLAM code of this very minute (not the one the module's serve started with)."""
    from lidarslam.io.tum import read_tum

    log = office_log(tmp_path / "same.log", 60)
    with own_service(tmp_path) as url:
        out = tmp_path / "svc"
        proc = subprocess.run([*CLI, "replay", str(log), "--url", url, "--rate", "0", "--wait", "--out", str(out),
                               "--json"], capture_output=True, text=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
    offline = tmp_path / "offline.tum"
    script = (
        "import sys; from dataclasses import replace; import numpy as np\n"
        "from lidarslam.io.registry import read_scans\nfrom lidarslam.io.tum import write_tum\n"
        "from lidarslam.slam2d import Slam2D, Slam2DConfig\n"
        "slam = Slam2D(Slam2DConfig())\n"
        "for scan in read_scans(sys.argv[1]):\n"
        "    slam.add_scan(replace(scan, ranges=scan.ranges.astype(np.float32).astype(np.float64)))\n"
        "write_tum(sys.argv[2], slam.trajectory())  # no slam.finish(): a live session never ends\n"
    )
    subprocess.run([sys.executable, "-c", script, str(log), str(offline)], check=True, timeout=300)
    np.testing.assert_allclose(read_tum(out / "trajectory.tum").positions, read_tum(offline).positions, atol=2e-6)
