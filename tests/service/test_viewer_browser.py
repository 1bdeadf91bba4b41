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
    img = screenshot(f"{url}/view/{sid}#token={token}", tmp_path)
    area = img[100:, :, :]  # below the header (three lines at 800 px): the map canvas
    background = np.array([0x3D, 0x43, 0x4C])  # what no beam has seen
    differs = np.abs(area - background).sum(axis=2) > 30
    assert differs.mean() > 0.05, f"only {differs.mean():.3%} of the map area is drawn"
    white = (area > 240).all(axis=2).mean()  # free cells of the occupancy grid
    red = ((area[:, :, 0] > 200) & (area[:, :, 1] < 120)).sum()  # the robot's path
    assert white > 0.02 and red > 10


def corner_depth(h: int, w: int, fx: float, cx: float, cy: float, shift_m: float) -> np.ndarray:
    """Depth (H, W) metres of a room corner seen by a camera moved ``shift_m`` along x: wall z = 3 m, floor
    y = 1 m below, side wall at x = 1.2 m (camera axes: x right, y down, z forward)."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rx, ry = (u - cx) / fx, (v - cy) / fx
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(ry > 0, 1.0 / ry, np.inf)
        side = np.where(rx > 0, (1.2 - shift_m) / rx, np.inf)
    return np.minimum(np.minimum(np.full_like(rx, 3.0), floor), side).astype(np.float32)


# WebGL (the 3D view) without a GPU: Chromium's software rasteriser.
WEBGL_FLAGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader")


def chromium_command(profile: Path, *extra: str) -> list[str]:
    """Debian's Chromium, headless, with nothing reaching out to the (closed) network."""
    return [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--window-size=800,600",
        *extra,
    ]


def screenshot(url: str, tmp_path: Path, *extra: str) -> np.ndarray:
    shot = tmp_path / "view.png"
    cmd = chromium_command(tmp_path / "profile", *extra, f"--screenshot={shot}", "--virtual-time-budget=8000", url)
    start = time.monotonic()
    subprocess.run(cmd, check=False, capture_output=True, timeout=90)
    assert shot.exists(), f"chromium wrote no screenshot in {time.monotonic() - start:.1f} s"
    return np.asarray(Image.open(shot).convert("RGB")).astype(int)


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_shows_the_3d_point_map(live_server: object, tmp_path: Path) -> None:
    pytest.importorskip("lidarslam.depth3d.mapper", reason="the 3D mapper is not in this tree yet")
    from lidarslam.service.settings import find_node_modules

    if find_node_modules() is None:
        pytest.skip("node_modules/three is absent: run npm install at the repository root")
    url = live_server.url  # type: ignore[attr-defined]
    h, w, f, cx, cy = 96, 128, 100.0, 64.0, 48.0
    with ServiceClient(url) as client:
        sid = client.create_session(
            "depth", width=w, height=h, intrinsics={"fx": f, "fy": f, "cx": cx, "cy": cy}
        )
        for i in range(5):
            client.upload_depth(sid, i, corner_depth(h, w, f, cx, cy, 0.02 * i), i / 10)
        client.wait_processed(sid, 5, timeout_s=120)
        client.download(sid, "map.ply")  # rendered once before the browser comes
        mesh = client.download(sid, "mesh.ply")
        token = client.token
    # A binary PLY whose size matches its header: float32 xyz per vertex, uchar count + 3 int32 per face.
    head, _, data = mesh.partition(b"end_header\n")
    vertices = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    faces = int(head.split(b"element face ")[1].split(b"\n")[0])
    assert head.startswith(b"ply\nformat binary_little_endian") and len(data) == 12 * vertices + 13 * faces
    img = screenshot(f"{url}/view/{sid}#token={token}", tmp_path, *WEBGL_FLAGS)
    area = img[100:, :, :]
    vivid = (area.max(axis=2) - area.min(axis=2)) > 60  # the points are coloured by height on a grey page
    assert vivid.mean() > 0.02, f"only {vivid.mean():.3%} of the view shows map points"


def test_viewer_says_when_three_is_missing(tmp_path: Path) -> None:
    from dataclasses import replace

    from fastapi.testclient import TestClient

    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings

    empty = tmp_path / "node_modules"
    empty.mkdir()
    settings = replace(Settings(db_url=f"sqlite:///{tmp_path / 'v.db'}"), node_modules=empty)
    client = TestClient(create_app(settings))
    page = client.get("/view/0123456789abcdef0123456789abcdef").text
    assert "three.js is not installed" in page and "npm install" in page
    assert client.get("/vendor/three/build/three.module.js").status_code == 404


class DevTools:
    """A headless Chromium driven through the DevTools protocol (websocket), for pages that must update live."""

    def __init__(self, url: str, tmp_path: Path, *extra: str) -> None:
        import json
        import urllib.request

        from websockets.sync.client import connect

        profile = tmp_path / "cdp-profile"
        cmd = chromium_command(profile, *extra, "--remote-debugging-port=0", url)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        # Chromium creates the file before it writes the port into it: wait for its first line too.
        while time.monotonic() < deadline and not (port_file.exists() and port_file.read_text().split()):
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        page = next(t for t in targets if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=50_000_000)
        self.next_id = 0
        self.json = json

    def call(self, method: str, **params: object) -> dict[str, object]:
        self.next_id += 1
        self.ws.send(self.json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = self.json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == self.next_id:
                return dict(msg.get("result", {}))

    def evaluate(self, expression: str) -> object:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")  # type: ignore[union-attr]

    def wait_for(self, expression: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.evaluate(expression):
                return
            time.sleep(0.2)
        raise AssertionError(
            f"page never satisfied {expression!r}: {self.evaluate('JSON.stringify(lidarslamViewer)')}"
        )

    def close(self) -> None:
        self.ws.close()
        self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_updates_live_without_reload(live_server: object, tmp_path: Path) -> None:
    import base64
    import io

    url = live_server.url  # type: ignore[attr-defined]
    sensor, scans = sim_scans(30)
    with ServiceClient(url) as client:
        body = lidar_session_body(sensor)
        sid = client.create_session(body.pop("kind"), **body)
        for i, scan in enumerate(scans[:5]):
            client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
        client.wait_processed(sid, 5, timeout_s=60)
        browser = DevTools(f"{url}/view/{sid}#token={client.token}", tmp_path)
        try:
            browser.wait_for(
                "window.lidarslamViewer && lidarslamViewer.poses.length === 5 && lidarslamViewer.drawn"
            )
            first_points = browser.evaluate("lidarslamViewer.mapPoints")
            first_cells = browser.evaluate("lidarslamViewer.gridCells")
            first_deltas = browser.evaluate("lidarslamViewer.deltas")
            assert first_points > 0 and first_cells > 0
            browser.evaluate("window.loadedOnce = true")  # gone if the page reloads
            for i, scan in enumerate(scans[5:], start=5):
                client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
                if i == 15:  # the map grows while frames arrive, not only at the end
                    browser.wait_for(f"lidarslamViewer.mapSeq >= 10 && lidarslamViewer.mapPoints > {first_points}")
            browser.wait_for(f"lidarslamViewer.poses.length === {len(scans)}")
            browser.wait_for(f"lidarslamViewer.mapSeq === {len(scans) - 1}")
            assert browser.evaluate("lidarslamViewer.deltas") > first_deltas
            assert browser.evaluate("lidarslamViewer.gridCells") > first_cells
            assert browser.evaluate("window.loadedOnce") is True
            # Appended from the event stream: the page never downloads the map files.
            downloads = "performance.getEntriesByType('resource').filter(e => /map\\.(ply|png|yaml)/.test(e.name))"
            assert browser.evaluate(downloads + ".length") == 0
            shot = browser.call("Page.captureScreenshot", format="png")
        finally:
            browser.close()
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(str(shot["data"])))).convert("RGB")).astype(int)
    area = img[100:, :, :]
    blue = ((area[:, :, 2] > 200) & (area[:, :, 0] < 120)).sum()  # map points
    red = ((area[:, :, 0] > 200) & (area[:, :, 1] < 120)).sum()  # the path
    assert blue > 200 and red > 10


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_3d_viewer_grows_live(live_server: object, tmp_path: Path) -> None:
    pytest.importorskip("lidarslam.depth3d.mapper", reason="the 3D mapper is not in this tree yet")
    from lidarslam.service.settings import find_node_modules
    from lidarslam.sim.depth_camera import synthetic_frames

    if find_node_modules() is None:
        pytest.skip("node_modules/three is absent: run npm install at the repository root")
    url = live_server.url  # type: ignore[attr-defined]
    frames = synthetic_frames(10, shape=(48, 64), rate_hz=10.0)
    K = frames[0].K
    with ServiceClient(url) as client:
        sid = client.create_session(
            "depth", width=64, height=48, intrinsics={"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        )
        for f in frames[:3]:
            client.upload_depth(sid, f.index, np.nan_to_num(f.depth, nan=0.0), f.stamp)
        client.wait_processed(sid, 3, timeout_s=60)
        browser = DevTools(f"{url}/view/{sid}#token={client.token}", tmp_path, *WEBGL_FLAGS)
        try:
            browser.wait_for("window.lidarslamViewer && lidarslamViewer.mapSeq === 2 && lidarslamViewer.drawn")
            first = browser.evaluate("lidarslamViewer.mapPoints")
            for f in frames[3:]:
                client.upload_depth(sid, f.index, np.nan_to_num(f.depth, nan=0.0), f.stamp)
            browser.wait_for(f"lidarslamViewer.mapSeq === {len(frames) - 1}", timeout_s=60)
            browser.wait_for(f"lidarslamViewer.mapPoints > {first}")
            assert browser.evaluate("lidarslamViewer.poses.length") == len(frames)
        finally:
            browser.close()
