"""The start page's drop zone in a real headless Chromium, with real recordings from ../shared/data: the file input
set through the DevTools protocol, the upload resumed after a reload and after the network dropped, then the live
map checked to appear on the session's page, every frame stored once, and the downloads offered."""

from __future__ import annotations

import json
import math
import time
import zipfile
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from test_viewer_browser import CHROMIUM, WEBGL_FLAGS, DevTools

from lidarslam.service.models import FrameRow, UploadRow

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"),
]


def shared(shared_data: Path, *parts: str) -> Path:
    path = shared_data.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent")
    return path


def choose(browser: DevTools, selector: str, path: Path) -> None:
    """Set a file input as a person picking ``path`` would (its change event fires)."""
    found = browser.call("Runtime.evaluate", expression=f"document.querySelector('{selector}')")
    browser.call("DOM.setFileInputFiles", files=[str(path)], objectId=found["result"]["objectId"])  # type: ignore[index]


def wait_loaded(browser: DevTools, path: str) -> None:
    browser.wait_for(f"location.pathname.startsWith('{path}') && document.readyState === 'complete'", 30)


def last_upload(browser: DevTools) -> dict[str, Any]:
    return dict(json.loads(str(browser.evaluate("sessionStorage.getItem('lidarslam.lastUpload')"))))


def frames_of(app: Any, sid: str) -> list[int]:
    with app.state.db.read() as s:
        return list(s.scalars(select(FrameRow.seq).where(FrameRow.session_id == sid).order_by(FrameRow.seq)))


def zip_capture(folder: Path, out: Path) -> Path:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, f"{folder.name}/{path.relative_to(folder).as_posix()}")
    return out


@pytest.mark.realdata
def test_a_zipped_7scenes_capture_resumes_after_a_reload_and_maps_live(live_server: object, shared_data: Path,
                                                                      tmp_path: Path) -> None:  # fmt: skip
    from lidarslam.service.settings import find_node_modules

    if find_node_modules() is None:
        pytest.skip("node_modules/three is absent: run npm install at the repository root")
    archive = zip_capture(shared(shared_data, "depth", "7scenes-50"), tmp_path / "7scenes-50.zip")
    size, chunk = archive.stat().st_size, 128 * 1024
    url = live_server.url  # type: ignore[attr-defined]
    browser = DevTools(f"{url}/#chunk={chunk}", tmp_path, *WEBGL_FLAGS, "--window-size=900,650")
    try:
        wait_loaded(browser, "/")
        browser.call("Network.enable")
        browser.call("Network.emulateNetworkConditions", offline=False, latency=0, downloadThroughput=-1,
                     uploadThroughput=2_000_000)  # ~2 MB/s: the reload lands mid-upload  # fmt: skip
        choose(browser, "#capture", archive)
        browser.wait_for(f"lidarslamUpload.phase === 'uploading' && lidarslamUpload.sent >= {3 * chunk}", 30)
        browser.call("Page.reload")
        wait_loaded(browser, "/")
        browser.wait_for("document.getElementById('upstatus').textContent.includes('unfinished: 7scenes-50.zip')", 10)
        browser.call("Network.emulateNetworkConditions", offline=False, latency=0, downloadThroughput=-1,
                     uploadThroughput=-1)  # fmt: skip
        choose(browser, "#capture", archive)  # the same file again: it continues
        wait_loaded(browser, "/view/")
        up = last_upload(browser)
        assert up["resumedFrom"] >= 3 * chunk and up["sent"] == size
        # Exactly once: after the reload only the chunks not yet received were sent.
        assert up["puts"] == math.ceil((size - up["resumedFrom"]) / chunk)
        browser.wait_for("lidarslamViewer.upload && lidarslamViewer.upload.state === 'done'", 60)
        browser.wait_for("lidarslamViewer.drawn && lidarslamViewer.mapPoints > 1000", 180)
        sid = str(browser.evaluate("location.pathname.split('/').pop()"))
        assert frames_of(live_server.app, sid) == list(range(50))  # type: ignore[attr-defined]
        assert browser.evaluate("lidarslamViewer.upload.frames_total") == 50
        assert browser.evaluate("lidarslamViewer.upload.format") == "7scenes"
        outputs = browser.evaluate("[...document.querySelectorAll('#downloads button')].map(b => b.dataset.output)")
        assert outputs == ["trajectory.tum", "map.ply", "mesh.ply"]
    finally:
        browser.close()


@pytest.mark.realdata
def test_a_ros1_bag_survives_a_dropped_network_and_its_2d_map_appears(live_server: object, shared_data: Path,
                                                                     tmp_path: Path) -> None:  # fmt: skip
    bag = shared(shared_data, "lidar2d", "hokuyo-rosbag1", "demo.bag")
    size, chunk = bag.stat().st_size, 64 * 1024
    url = live_server.url  # type: ignore[attr-defined]
    browser = DevTools(f"{url}/#chunk={chunk}", tmp_path, "--window-size=900,650")
    try:
        wait_loaded(browser, "/")
        browser.call("Network.enable")
        browser.call("Network.emulateNetworkConditions", offline=False, latency=0, downloadThroughput=-1,
                     uploadThroughput=400_000)  # fmt: skip
        choose(browser, "#capture", bag)
        browser.wait_for(f"lidarslamUpload.sent >= {2 * chunk}", 30)
        browser.call("Network.emulateNetworkConditions", offline=True, latency=0, downloadThroughput=-1,
                     uploadThroughput=-1)  # fmt: skip
        browser.wait_for("lidarslamUpload.retries >= 2", 20)
        stalled = browser.evaluate("lidarslamUpload.sent")
        time.sleep(1.0)
        assert browser.evaluate("lidarslamUpload.sent") == stalled  # nothing goes through while offline
        browser.call("Network.emulateNetworkConditions", offline=False, latency=0, downloadThroughput=-1,
                     uploadThroughput=-1)  # fmt: skip
        wait_loaded(browser, "/view/")
        up = last_upload(browser)
        assert up["sent"] == size and up["retries"] >= 2 and up["resumedFrom"] is None
        browser.wait_for("lidarslamViewer.drawn && lidarslamViewer.gridCells > 0 && lidarslamViewer.poses.length > 50",
                         120)  # fmt: skip
        sid = str(browser.evaluate("location.pathname.split('/').pop()"))
        app = live_server.app  # type: ignore[attr-defined]
        browser.wait_for("lidarslamViewer.upload && lidarslamViewer.upload.state === 'done'", 60)
        total = int(browser.evaluate("lidarslamViewer.upload.frames_total"))  # type: ignore[arg-type]
        assert total > 300 and frames_of(app, sid) == list(range(total))
        with app.state.db.read() as s:
            assert s.scalar(select(func.count()).select_from(UploadRow)) == 1  # one upload, not one per retry
        outputs = browser.evaluate("[...document.querySelectorAll('#downloads button')].map(b => b.dataset.output)")
        assert outputs == ["trajectory.tum", "map.png", "map.pgm", "map.yaml", "map.ply"]
    finally:
        browser.close()


@pytest.mark.realdata
def test_a_folder_is_zipped_in_the_page_and_mapped(live_server: object, shared_data: Path, tmp_path: Path) -> None:
    from lidarslam.service.settings import find_node_modules

    if find_node_modules() is None:
        pytest.skip("node_modules/three is absent (the page zips folders with its fflate)")
    folder = shared(shared_data, "depth", "arkit-raw-object")
    browser = DevTools(f"{live_server.url}/", tmp_path, *WEBGL_FLAGS)  # type: ignore[attr-defined]
    try:
        wait_loaded(browser, "/")
        choose(browser, "#capturedir", folder)
        wait_loaded(browser, "/view/")
        up = last_upload(browser)
        assert up["name"] == "arkit-raw-object.zip" and up["sent"] == up["size"]
        browser.wait_for("lidarslamViewer.upload && lidarslamViewer.upload.state === 'done'", 60)
        assert browser.evaluate("lidarslamViewer.upload.format") == "arkit-raw"
        total = int(browser.evaluate("lidarslamViewer.upload.frames_total"))  # type: ignore[arg-type]
        sid = str(browser.evaluate("location.pathname.split('/').pop()"))
        assert total == 4 and frames_of(live_server.app, sid) == list(range(total))  # type: ignore[attr-defined]
        browser.wait_for("lidarslamViewer.drawn && lidarslamViewer.mapPoints > 1000", 120)
    finally:
        browser.close()


def test_a_hostile_archive_is_refused_on_the_page(live_server: object, tmp_path: Path) -> None:
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as zf:
        zf.writestr("capture/../../escape.txt", "x")
    browser = DevTools(f"{live_server.url}/", tmp_path)  # type: ignore[attr-defined]
    try:
        wait_loaded(browser, "/")
        choose(browser, "#capture", evil)
        browser.wait_for("lidarslamUpload.phase === 'failed'", 30)
        message = str(browser.evaluate("document.getElementById('upstatus').textContent"))
        assert "'capture/../../escape.txt' points outside the archive" in message
        assert browser.evaluate("location.pathname") == "/"
    finally:
        browser.close()
