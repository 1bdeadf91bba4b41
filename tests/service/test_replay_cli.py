"""``lidarslam replay CAPTURE --url URL --rate 0 --wait --out DIR`` against a live server on loopback."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main


def write_carmen(path: Path, n: int) -> list[float]:
    """A CARMEN FLASER log of a simulated SICK LMS (361 beams over 180°) in the office world; returns stamps."""
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = sensors.SICK_LMS
    scans = simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(2))
    lines = []
    for scan in scans:
        r = np.where(np.isfinite(scan.ranges), scan.ranges, 81.91)
        p, o = scan.pose, scan.odom
        stamp = 1000.0 + scan.stamp
        fields = [f"{v:.3f}" for v in r] + [f"{v:.6f}" for v in (p.x, p.y, p.theta, o.x, o.y, o.theta)]
        lines.append(f"FLASER {r.size} {' '.join(fields)} {stamp:.6f} sim {stamp:.6f}")
    path.write_text("\n".join(lines) + "\n")
    return [1000.0 + s.stamp for s in scans]


def test_replay_wait_and_download(
    live_server: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    url = live_server.url  # type: ignore[attr-defined]
    log = tmp_path / "sim.clf"
    stamps = write_carmen(log, 20)
    out = tmp_path / "out"
    code = main(["replay", str(log), "--url", url, "--rate", "0", "--wait", "--out", str(out), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == summary["processed"] == 20 and summary["errors"] == 0
    tum = (out / "trajectory.tum").read_text().strip().splitlines()
    assert len(tum) == 20
    np.testing.assert_allclose([float(line.split()[0]) for line in tum], stamps, atol=1e-5)
    for name in ("map.ply", "map.pgm", "map.yaml", "map.png"):
        assert (out / name).stat().st_size > 100
    assert (out / "map.pgm").read_bytes().startswith(b"P5")
    # The path it mapped is the simulated one (SE(2)-aligned), up to SLAM error.
    from lidarslam.eval.trajectory import ate
    from lidarslam.geometry import SE2
    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.io.tum import read_tum
    from lidarslam.sim import worlds

    ref = Trajectory.from_se2(np.array(stamps), [SE2(p.x, p.y, p.theta) for p in worlds.office_path(20)])
    assert ate(read_tum(out / "trajectory.tum"), ref, alignment="se2").rmse_m < 0.1
    assert math.isfinite(summary["p95_upload_ms"])


def test_replay_refuses_a_bad_url(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "sim.clf"
    write_carmen(log, 2)
    code = main(["replay", str(log), "--url", "http://127.0.0.1:9", "--rate", "0", "--retries", "1"])
    assert code == 1
    assert "failed after" in capsys.readouterr().err


def test_serve_refuses_a_public_address_without_the_flag(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--host", "0.0.0.0", "--port", "1"]) == 1
    assert "--allow-remote" in capsys.readouterr().err


def test_serve_with_demo(tmp_path: Path) -> None:
    """``lidarslam serve --demo`` (what ``make run`` should start): ready, a worker process, a demo session mapped."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [
        sys.executable,
        "-m",
        "lidarslam.cli.main",
        "serve",
        "--port",
        str(port),
        "--demo",
        "--db",
        f"sqlite:///{tmp_path / 'demo.db'}",
        "--admin-token",
        "adm",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ})
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        done = False
        while time.monotonic() < deadline and not done:
            time.sleep(0.3)
            try:
                listed = httpx.get(f"{base}/api/v1/sessions", headers={"Authorization": "Bearer adm"}).json()
            except httpx.TransportError:
                continue
            done = any(s["next_seq"] >= 5 for s in listed.get("sessions", []))
        assert done, "the demo session was not mapped"
        assert httpx.get(f"{base}/readyz").json()["status"] == "ready"
        assert "lidarslam" in httpx.get(f"{base}/").text
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=20)[0].decode()
    assert "demo session:" in out and "/view/" in out


@pytest.mark.realdata
def test_replay_real_depth_capture(
    live_server: object, shared_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("lidarslam.depth3d.mapper", reason="the 3D mapper is not in this tree yet")
    capture = shared_data / "depth" / "7scenes-50"
    if not capture.exists():
        pytest.skip(f"{capture} is absent")
    url = live_server.url  # type: ignore[attr-defined]
    out = tmp_path / "out"
    args = ["replay", str(capture), "--url", url, "--rate", "0", "--limit", "4", "--wait", "--out", str(out)]
    assert main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["processed"] == 4 and summary["errors"] == 0
    assert len((out / "trajectory.tum").read_text().strip().splitlines()) == 4
    assert (out / "map.ply").read_bytes().startswith(b"ply")
