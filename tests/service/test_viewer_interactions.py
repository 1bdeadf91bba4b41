"""The viewer as a person uses it, in headless Chromium driven through the DevTools protocol: wheel zoom at the
cursor, drag to pan, Fit back to the very first picture, Follow, the current-pose arrow, the scale bar and legend,
the status line (received / mapped / finished), a download button for every output, colour by height and the
camera frustum in 3D, the session list newest first with its status, and a layout that fits 390 px.

``LIDARSLAM_VIEWER_SHOTS=DIR`` also saves the screenshots (the README's pictures come from there)."""

from __future__ import annotations

import base64
import io
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from test_viewer_browser import CHROMIUM, WEBGL_FLAGS, DevTools

from conftest import lidar_session_body, sim_scans
from lidarslam.service.client import ServiceClient

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"),
]
OUTPUTS_2D = ["trajectory.tum", "map.png", "map.pgm", "map.yaml", "map.ply"]


def shot(browser: DevTools, name: str) -> np.ndarray:
    data = browser.call("Page.captureScreenshot", format="png")["data"]
    png = base64.b64decode(str(data))
    keep = os.environ.get("LIDARSLAM_VIEWER_SHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / f"{name}.png").write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def rect(browser: DevTools, selector: str) -> dict[str, float]:
    return dict(browser.evaluate(  # type: ignore[arg-type]
        f"(() => {{ const r = document.querySelector('{selector}').getBoundingClientRect();"
        " return {left: r.left, top: r.top, right: r.right, bottom: r.bottom}; })()"))


def click(browser: DevTools, selector: str) -> None:
    """A real mouse click at the element's centre (Input events, as a person's)."""
    r = rect(browser, selector)
    x, y = (r["left"] + r["right"]) / 2, (r["top"] + r["bottom"]) / 2
    for kind in ("mousePressed", "mouseReleased"):
        browser.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)


def drag(browser: DevTools, start: tuple[float, float], end: tuple[float, float], steps: int = 5) -> None:
    browser.call("Input.dispatchMouseEvent", type="mousePressed", x=start[0], y=start[1], button="left", clickCount=1)
    for k in range(1, steps + 1):
        x = start[0] + (end[0] - start[0]) * k / steps
        y = start[1] + (end[1] - start[1]) * k / steps
        browser.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="left", buttons=1)
    browser.call("Input.dispatchMouseEvent", type="mouseReleased", x=end[0], y=end[1], button="left", clickCount=1)


def view(browser: DevTools) -> dict[str, Any]:
    return dict(browser.evaluate("JSON.parse(JSON.stringify(lidarslamViewer.view))"))  # type: ignore[arg-type]


@pytest.fixture
def session_2d(live_server: object) -> Iterator[tuple[str, str, str]]:
    """(url, session id, token) of a 2D session with 25 scans mapped."""
    url = live_server.url  # type: ignore[attr-defined]
    sensor, scans = sim_scans(25)
    with ServiceClient(url) as client:
        body = lidar_session_body(sensor)
        sid = client.create_session(body.pop("kind"), name="office, 25 scans", **body)
        for i, scan in enumerate(scans):
            client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
        client.wait_processed(sid, len(scans), timeout_s=60)
        yield url, sid, str(client.token)


def as_phone(browser: DevTools) -> None:
    """A 390 x 844 phone screen (a headless window is at least 500 px wide), then the page loaded again."""
    browser.call("Emulation.setDeviceMetricsOverride", width=390, height=844, deviceScaleFactor=1, mobile=True)
    browser.call("Page.reload")


def open_view(url: str, sid: str, token: str, tmp_path: Path, *extra: str, phone: bool = False) -> DevTools:
    browser = DevTools(f"{url}/view/{sid}#token={token}", tmp_path, *extra, "--window-size=900,650")
    if phone:
        as_phone(browser)
    browser.call("Page.setDownloadBehavior", behavior="deny")  # the blobs are counted, not saved
    browser.wait_for("window.lidarslamViewer && lidarslamViewer.drawn && lidarslamViewer.api && "
                     "lidarslamViewer.status !== null", timeout_s=60)  # fmt: skip
    browser.evaluate("lidarslamViewer.idleFinishedS = 1e9")  # no 'finished' while the pictures are compared
    return browser


def map_area(img: np.ndarray, browser: DevTools) -> np.ndarray:
    top = math.ceil(rect(browser, "#map")["top"]) + 1
    return img[top:]


def test_2d_zoom_pan_fit_and_follow(session_2d: tuple[str, str, str], tmp_path: Path) -> None:
    url, sid, token = session_2d
    browser = open_view(url, sid, token, tmp_path)
    try:
        first = map_area(shot(browser, "viewer-2d"), browser)
        start = view(browser)
        assert start["auto"] is True and start["follow"] is False
        m = rect(browser, "#map")
        cx, cy = (m["left"] + m["right"]) / 2 + 60, (m["top"] + m["bottom"]) / 2 - 40
        under = browser.evaluate(f"(() => {{ const v = lidarslamViewer.view, r = document.querySelector('#map')"
                                 f".getBoundingClientRect(); const sx = {cx} - r.left, sy = {cy} - r.top;"
                                 " return [v.cx + (sx - r.width / 2) / v.scale, v.cy - (sy - r.height / 2) / v.scale];"
                                 " })()")  # fmt: skip
        browser.call("Input.dispatchMouseEvent", type="mouseWheel", x=cx, y=cy, deltaX=0, deltaY=-400)
        browser.wait_for(f"lidarslamViewer.view.scale > {start['scale']} * 1.5")
        zoomed = view(browser)
        assert zoomed["auto"] is False
        # the point under the cursor stays under it
        after = browser.evaluate(f"lidarslamViewer.toScreen({under[0]}, {under[1]})")  # type: ignore[index]
        assert abs(after[0] + m["left"] - cx) < 1.5 and abs(after[1] + m["top"] - cy) < 1.5  # type: ignore[index]
        drag(browser, (cx, cy), (cx - 100, cy + 50))
        panned = view(browser)
        assert panned["cx"] == pytest.approx(zoomed["cx"] + 100 / zoomed["scale"], abs=1e-6)
        assert panned["cy"] == pytest.approx(zoomed["cy"] + 50 / zoomed["scale"], abs=1e-6)
        moved = map_area(shot(browser, "viewer-2d-zoomed"), browser)
        assert (np.abs(moved - first).sum(axis=2) > 30).mean() > 0.2  # another picture
        click(browser, "#fit")
        browser.wait_for("lidarslamViewer.view.auto === true")
        again = map_area(shot(browser, "viewer-2d-fit"), browser)
        assert np.array_equal(again, first)  # Fit gives back the very first picture
        click(browser, "#follow")
        browser.wait_for("document.querySelector('#follow').getAttribute('aria-pressed') === 'true'")
        pose = browser.evaluate("(() => { const p = lidarslamViewer.poses.at(-1); return [p[3], p[7]]; })()")
        followed = view(browser)
        assert followed["follow"] is True
        assert (followed["cx"], followed["cy"]) == pytest.approx(tuple(pose), abs=1e-6)  # type: ignore[arg-type]
        marker = browser.evaluate("lidarslamViewer.poseMarker")
        assert marker["sx"] == pytest.approx((m["right"] - m["left"]) / 2, abs=1)  # type: ignore[index]
        img = shot(browser, "viewer-2d-follow")
        x, y = int(m["left"] + marker["sx"]), int(m["top"] + marker["sy"])  # type: ignore[index]
        patch = img[y - 10:y + 11, x - 10:x + 11]
        yellow = (patch[:, :, 0] > 220) & (patch[:, :, 1] > 170) & (patch[:, :, 2] < 110)  # the arrow, #ffcc33
        assert yellow.sum() > 20
        heading = math.atan2(*browser.evaluate("(() => { const p = lidarslamViewer.poses.at(-1);"  # type: ignore[misc]
                                                " return [p[4], p[0]]; })()"))  # fmt: skip
        assert marker["heading"] == pytest.approx(heading, abs=1e-9)  # type: ignore[index]
    finally:
        browser.close()


def test_2d_scale_bar_legend_status_and_downloads(session_2d: tuple[str, str, str], tmp_path: Path) -> None:
    url, sid, token = session_2d
    browser = open_view(url, sid, token, tmp_path)
    try:
        bar = browser.evaluate("lidarslamViewer.scaleBar")
        metres, px = bar["metres"], bar["px"]  # type: ignore[index]
        assert 60 <= px <= 160
        mantissa = metres / 10 ** math.floor(math.log10(metres))
        assert round(mantissa, 6) in (1, 2, 5)
        assert px == pytest.approx(metres * view(browser)["scale"])
        assert browser.evaluate("lidarslamViewer.gridStepM") == metres  # grid lines a scale bar apart
        legend = str(browser.evaluate("document.querySelector('#legend').innerText"))
        for word in ("occupied", "free", "not seen", "path", "start", "current pose", "grid"):
            assert word in legend
        browser.wait_for("document.querySelector('#status').textContent.includes('25 frames received · 25 mapped')")
        assert "updates" not in str(browser.evaluate("document.querySelector('#status').textContent"))
        browser.evaluate("lidarslamViewer.idleFinishedS = 0")
        finished = "lidarslamViewer.finished && document.querySelector('#phase').textContent.startsWith('finished')"
        browser.wait_for(finished, timeout_s=15)
        names = browser.evaluate("[...document.querySelectorAll('#downloads button')].map(b => b.dataset.output)")
        assert names == OUTPUTS_2D
        for name in OUTPUTS_2D:
            click(browser, f'#downloads button[data-output="{name}"]')
        browser.wait_for(f"Object.keys(lidarslamViewer.downloads).length === {len(OUTPUTS_2D)}", timeout_s=60)
        got = dict(browser.evaluate("lidarslamViewer.downloads"))  # type: ignore[arg-type]
        assert all(got[name].get("bytes", 0) > 20 for name in OUTPUTS_2D), got
    finally:
        browser.close()


def test_2d_layout_fits_a_phone(session_2d: tuple[str, str, str], tmp_path: Path) -> None:
    url, sid, token = session_2d
    browser = open_view(url, sid, token, tmp_path, phone=True)
    try:
        assert browser.evaluate("document.documentElement.scrollWidth") <= 390  # no sideways scrolling
        rights = browser.evaluate("[...document.querySelectorAll('header button, header a, header h1, #phase')]"
                                  ".map(e => e.getBoundingClientRect().right)")  # fmt: skip
        assert max(rights) <= 390  # type: ignore[arg-type]  # nothing in the header is cut
        m = rect(browser, "#map")
        assert m["right"] - m["left"] == 390 and m["bottom"] - m["top"] > 500
        legend = rect(browser, "#legend")
        assert legend["right"] <= 390 and legend["left"] >= 0
        img = shot(browser, "viewer-2d-phone")
        assert img.shape[1] == 390
    finally:
        browser.close()


def test_3d_colour_by_height_frustum_fit_and_follow(live_server: object, tmp_path: Path) -> None:
    pytest.importorskip("lidarslam.depth3d.mapper", reason="the 3D mapper is not in this tree yet")
    from lidarslam.service.settings import find_node_modules
    from lidarslam.sim.depth_camera import synthetic_frames

    if find_node_modules() is None:
        pytest.skip("node_modules/three is absent: run npm install at the repository root")
    url = live_server.url  # type: ignore[attr-defined]
    frames = synthetic_frames(12, shape=(96, 128), rate_hz=10.0)
    K = frames[0].K
    with ServiceClient(url) as client:
        intrinsics = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        sid = client.create_session("depth", name="synthetic room", width=128, height=96, intrinsics=intrinsics)
        for f in frames:
            client.upload_depth(sid, f.index, np.nan_to_num(f.depth, nan=0.0), f.stamp)
        client.wait_processed(sid, len(frames), timeout_s=120)
        token = str(client.token)
    browser = open_view(url, sid, token, tmp_path, *WEBGL_FLAGS)
    try:
        lo, hi = browser.evaluate("lidarslamViewer.heightRange")  # type: ignore[misc]
        assert hi - lo > 0.3
        assert "height" in str(browser.evaluate("document.querySelector('#legend').innerText"))
        frustum = browser.evaluate("lidarslamViewer.frustum")
        pose = browser.evaluate("(() => { const p = lidarslamViewer.poses.at(-1); return [p[3], p[7], p[11]]; })()")
        assert frustum["visible"] is True  # type: ignore[index]
        assert [frustum["x"], frustum["y"], frustum["z"]] == pytest.approx(pose)  # type: ignore[index]
        img = map_area(shot(browser, "viewer-3d"), browser)
        rgb = img.reshape(-1, 3)
        vivid = rgb[(rgb.max(axis=1) - rgb.min(axis=1)) > 60]  # the coloured points, not the grey page
        assert len(vivid) > 0.03 * len(rgb)
        hsv = np.asarray(Image.fromarray(vivid[None].astype(np.uint8)).convert("HSV"))[0].astype(int)
        hues = set((hsv[:, 0] * 12 // 256).tolist())  # twelve 30° hue sectors
        assert len(hues) >= 3  # a ramp of colours, not one flat one
        click(browser, "#follow")
        browser.wait_for("lidarslamViewer.view.follow === true && lidarslamViewer.view.auto === false")
        assert browser.evaluate("lidarslamViewer.target") == pytest.approx(pose)  # the orbit centre: the camera
        click(browser, "#fit")
        browser.wait_for("lidarslamViewer.view.auto === true && lidarslamViewer.view.follow === false")
        names = browser.evaluate("[...document.querySelectorAll('#downloads button')].map(b => b.dataset.output)")
        assert names == ["trajectory.tum", "map.ply", "mesh.ply"]
    finally:
        browser.close()


def test_session_list_newest_first_with_status(live_server: object, tmp_path: Path) -> None:
    url = live_server.url  # type: ignore[attr-defined]
    sensor, scans = sim_scans(5)
    ids = []
    with ServiceClient(url) as client:
        body = lidar_session_body(sensor)
        kind = body.pop("kind")
        for name in ("first", "second", "empty"):
            sid = client.create_session(kind, name=name, **body)
            ids.append(sid)
            if name != "empty":
                for i, scan in enumerate(scans):
                    client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
                client.wait_processed(sid, len(scans), timeout_s=60)
    browser = DevTools(f"{url}/#admin=admin-secret", tmp_path)
    try:
        as_phone(browser)
        browser.wait_for("window.lidarslamSessions && lidarslamSessions.loaded")
        order = browser.evaluate("[...document.querySelectorAll('#sessions tbody tr')].map(r => r.dataset.id)")
        assert order == ids[::-1]  # newest first
        rows = browser.evaluate("[...document.querySelectorAll('#sessions tbody tr')].map(r => r.innerText)")
        assert "no frames yet" in rows[0] and "live" in rows[1]  # type: ignore[index]
        assert all(":" in str(r).split("\t")[0] for r in rows)  # type: ignore[union-attr]  # the time it started
        browser.evaluate("lidarslamSessions.finishedAfterS = 0; lidarslamSessions.loaded = false;"
                         " lidarslamSessions.refresh()")  # fmt: skip
        browser.wait_for("lidarslamSessions.loaded")
        rows = browser.evaluate("[...document.querySelectorAll('#sessions tbody tr')].map(r => r.innerText)")
        assert "finished" in rows[1] and "finished" in rows[2]  # type: ignore[index]
        badge = rect(browser, "#sessions tbody tr .state")
        assert badge["right"] <= 390  # the status is in view on a phone
        assert browser.evaluate("document.documentElement.scrollWidth") <= 390
        shot(browser, "sessions-phone")
    finally:
        browser.close()
