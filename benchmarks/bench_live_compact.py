"""A viewer joining a long session late: bytes sent and time to its first complete map, without and with the
event stream's compaction (``lidarslam.service.api.events.COMPACT_MIN_UPDATES``).

    nice .venv/bin/python benchmarks/bench_live_compact.py            # N = 100 and 1000, lidar2d and depth
    nice .venv/bin/python benchmarks/bench_live_compact.py --n 100    # shorter

A session of N frames is processed one frame per commit (as a live 10 Hz stream is: N map updates) into SQLite;
the app is served by uvicorn in its own process; the viewer's first request (``after=-1&map_after=-1&follow=false``, as
viewer.js makes it) is read over HTTP with httpx, each ``mapdelta`` decoded (JSON, base64 points) as it arrives.
"Time to map" ends when the update covering the newest frame was decoded; "bytes" is the whole catch-up response
(the ``pose`` events of every frame included: they are the same both ways). Prints a Markdown table; no docs edit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from bench_service import depth_session, free_port, scan_bodies, sim_depth, wait_ready


def build(kind: str, n: int, db_url: str) -> tuple[str, str]:
    """A session of ``n`` frames processed one commit per frame; (id, token)."""
    from fastapi.testclient import TestClient

    from lidarslam.service import worker as worker_module
    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings
    from lidarslam.service.worker import Worker

    worker_module.GROUP_S = 0.0
    settings = Settings(db_url=db_url, admin_token="bench-admin")
    client = TestClient(create_app(settings))
    if kind == "lidar2d":
        bodies, params = scan_bodies(n)
        ctype = "application/octet-stream"
    else:
        bodies, params = depth_session(sim_depth(n))
        ctype = "application/x-lidarslam-depth"
    created = client.post("/api/v1/sessions", json={"kind": kind, **params}).json()
    h = {"Authorization": f"Bearer {created['token']}", "Content-Type": ctype}
    for body in bodies:
        assert client.post(f"/api/v1/sessions/{created['id']}/frames", content=body, headers=h).is_success
    Worker(client.app.state.db, settings).run(until_idle=True)
    return created["id"], created["token"]


def serve(db_url: str, threshold: int) -> tuple[str, subprocess.Popen[bytes]]:
    """The app under uvicorn in its own process, compacting from ``threshold`` updates behind."""
    port = free_port()
    cmd = [sys.executable, __file__, "--serve", db_url, str(port), str(threshold)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    wait_ready(url, proc)
    return url, proc


def _serve_here(db_url: str, port: int, threshold: int) -> None:
    import uvicorn

    from lidarslam.service.api import events
    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings

    events.COMPACT_MIN_UPDATES = threshold
    app = create_app(Settings(db_url=db_url, admin_token="bench-admin"))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="error")


def stored_updates(db_url: str, sid: str) -> int:
    from sqlalchemy import func, select

    from lidarslam.service.db import Database
    from lidarslam.service.models import MapUpdateRow

    with Database(db_url).read() as s:
        return int(s.scalar(select(func.count()).select_from(MapUpdateRow).where(MapUpdateRow.session_id == sid)))


def join(url: str, sid: str, token: str, last_seq: int) -> dict[str, float]:
    """One late viewer's catch-up request: bytes, events, seconds to the complete map."""
    from lidarslam.service.live_map import unb64

    t0 = time.perf_counter()
    nbytes, events, deltas, t_map = 0, 0, 0, float("nan")
    buffer = b""
    query = "after=-1&map_after=-1&follow=false"
    with httpx.stream("GET", f"{url}/api/v1/sessions/{sid}/events?{query}",
                      headers={"Authorization": f"Bearer {token}"}, timeout=120) as res:  # fmt: skip
        for chunk in res.iter_bytes():
            nbytes += len(chunk)
            buffer += chunk
            *blocks, buffer = buffer.split(b"\n\n")
            for block in blocks:
                events += 1
                if b"event: mapdelta" not in block:
                    continue
                msg = json.loads(block.split(b"data: ", 1)[1])
                unb64(msg["points"], 3)
                for scan in msg.get("scans", []):
                    unb64(scan["ends"], 2)
                deltas += 1
                if msg["seq"] == last_seq and t_map != t_map:
                    t_map = time.perf_counter() - t0
    return {"bytes": nbytes, "events": events, "mapdeltas": deltas, "map_s": t_map}


HOOK = """window.__mapMs = null; (function watch() {
  const v = window.lidarslamViewer;
  if (v && v.mapSeq === %d && v.drawn) { window.__mapMs = performance.now(); return; }
  setTimeout(watch, 5);
})();"""


def browser_ms(url: str, sid: str, token: str, last_seq: int, kind: str, repeat: int) -> float:
    """Median ms from navigation start until the viewer page in headless Chromium has drawn the complete map
    (tests/service/test_viewer_browser.py's DevTools driver; the page reloaded ``repeat`` times)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "service"))
    from test_viewer_browser import WEBGL_FLAGS, DevTools

    with tempfile.TemporaryDirectory() as tmp:
        flags = WEBGL_FLAGS if kind == "depth" else ()
        browser = DevTools(f"{url}/view/{sid}#token={token}", Path(tmp), *flags)
        try:
            browser.call("Page.enable")
            browser.call("Page.addScriptToEvaluateOnNewDocument", source=HOOK % last_seq)
            runs = []
            for _ in range(repeat):
                browser.call("Page.reload", ignoreCache=True)
                time.sleep(0.1)
                browser.wait_for("window.__mapMs !== null && window.__mapMs !== undefined", timeout_s=120)
                runs.append(float(browser.evaluate("window.__mapMs")))  # type: ignore[arg-type]
        finally:
            browser.close()
    return statistics.median(runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--kinds", nargs="+", default=["lidar2d", "depth"])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/bench_live_compact"), help="sessions kept for re-runs")
    ap.add_argument("--browser", action="store_true", help="also time the viewer page in headless Chromium")
    ap.add_argument("--serve", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        _serve_here(args.serve[0], int(args.serve[1]), int(args.serve[2]))
        return 0
    from lidarslam.service.api import events as events_module

    args.dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for kind in args.kinds:
        for n in args.n:
            path = args.dir / f"{kind}{n}.db"
            db_url = f"sqlite:///{path}"
            ids = args.dir / f"{kind}{n}.json"
            if not ids.exists():
                path.unlink(missing_ok=True)
                ids.write_text(json.dumps(build(kind, n, db_url)))
            sid, token = json.loads(ids.read_text())
            out = {}
            for label, threshold in (("before", 10**9), ("after", events_module.COMPACT_MIN_UPDATES)):
                url, proc = serve(db_url, threshold)
                try:
                    runs = [join(url, sid, token, n - 1) for _ in range(args.repeat)]
                    if args.browser:
                        page_ms = browser_ms(url, sid, token, n - 1, kind, args.repeat)
                        runs = [{**r, "page_ms": page_ms} for r in runs]
                finally:
                    proc.terminate()
                    proc.wait(timeout=15)
                out[label] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            rows.append((kind, n, stored_updates(db_url, sid), out))
    print("| session | frames | stored updates | bytes before → after | time to complete map before → after |")
    print("|---|---:|---:|---:|---:|")
    for kind, n, stored, out in rows:
        b, a = out["before"], out["after"]
        print(f"| {kind} | {n} | {stored} | {b['bytes'] / 1e6:.2f} → {a['bytes'] / 1e6:.2f} MB "
              f"({b['bytes'] / a['bytes']:.1f}×) "
              f"| {b['map_s'] * 1000:.0f} → {a['map_s'] * 1000:.0f} ms ({b['map_s'] / a['map_s']:.1f}×) |"
              + (f" page {b['page_ms']:.0f} → {a['page_ms']:.0f} ms |" if "page_ms" in b else ""))  # fmt: skip
    print(f"load {os.getloadavg()[0]:.1f}, median of {args.repeat}; np {np.__version__}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
