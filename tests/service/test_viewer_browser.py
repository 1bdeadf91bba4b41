"""The live viewer in a real headless Chromium: start the server on loopback, replay frames, load the page,
check that the screenshot shows the map (non-background pixels in the map area)."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import lidar_session_body, sim_scans
from lidarslam.service.client import ServiceClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_shows_the_2d_map(live_server: object, tmp_path: Path) -> None:
    url = live_server.url  # type: ignore[attr-defined]
    sensor, scans = sim_scans(25)
    with ServiceClient(url) as client:
        body = lidar_session_body(sensor)
        sid = client.create_session(body.pop("kind"), **body)
        for i, scan in enumerate(scans):
            client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
        client.wait_processed(sid, len(scans), timeout_s=60)
        token = client.token
        # Render once before the browser comes: under --virtual-time-budget a slow first render may miss the shot.
        client.download(sid, "map.yaml")
        client.download(sid, "map.png")
    shot = tmp_path / "view.png"
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'profile'}",
        f"--screenshot={shot}",
        "--window-size=800,600",
        "--virtual-time-budget=8000",
        f"{url}/view/{sid}#token={token}",
    ]
    start = time.monotonic()
    subprocess.run(cmd, check=False, capture_output=True, timeout=60)
    assert shot.exists(), f"chromium wrote no screenshot in {time.monotonic() - start:.1f} s"
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    area = img[80:, :, :]  # below the header: the map canvas
    background = np.array([0x11, 0x11, 0x11])
    differs = np.abs(area - background).sum(axis=2) > 30
    assert differs.mean() > 0.05, f"only {differs.mean():.3%} of the map area is drawn"
    white = (area > 240).all(axis=2).mean()  # free cells of the occupancy grid
    red = ((area[:, :, 0] > 200) & (area[:, :, 1] < 120)).sum()  # the robot's path
    assert white > 0.02 and red > 10
