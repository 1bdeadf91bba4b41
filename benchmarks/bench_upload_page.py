"""A capture dropped on the start page, end to end: ``lidarslam serve`` (its worker process mapping) and a headless
Chromium (drawing the live map, SwiftShader WebGL) on this machine, the zip chosen in the page's file input.

    nice .venv/bin/python benchmarks/bench_upload_page.py                      # stray-office-a, 3 runs
    nice .venv/bin/python benchmarks/bench_upload_page.py --runs 5 --no-map    # stop once every frame is stored

Per run, from the moment the file is set in the input (the clock of this script): the page's upload (its own
``startedAt`` to ``sentAt``, the last PUT included: the server joins, checks and unpacks the archive and opens the
session before answering it), the live view opened, the first pose, every frame stored in the session (its
``frames_received``, polled in the SQLite file every 0.1 s) and, unless ``--no-map``, every frame mapped; then the
session's ``trajectory.tum`` is compared byte for byte with that of ``lidarslam map3d`` on the same folder (run once,
kept in ``--map3d-out``). "End to end" frames/s = frames / (all stored - file chosen). Prints one line per run,
the medians and the load average; no docs edit.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
import zipfile
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "service"))  # the tests' DevTools driver: one Chromium harness

from test_viewer_browser import CHROMIUM, WEBGL_FLAGS, DevTools  # noqa: E402

from bench_service import free_port, wait_ready  # noqa: E402


def zip_capture(folder: Path, out: Path) -> Path:
    """The folder deflated as a phone exports it (entries under the folder's name); kept once made."""
    if not out.exists():
        part = out.with_suffix(".part")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(folder.rglob("*")):
                if path.is_file():
                    zf.write(path, f"{folder.name}/{path.relative_to(folder).as_posix()}")
        part.rename(out)
    return out


def map3d_trajectory(folder: Path, out: Path) -> bytes:
    if not (out / "trajectory.tum").exists():
        cmd = [str(ROOT / ".venv" / "bin" / "lidarslam"), "map3d", str(folder), "--out", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return (out / "trajectory.tum").read_bytes()


def serve(db_path: Path, profile: Path | None = None) -> tuple[str, subprocess.Popen[bytes]]:
    """``lidarslam serve`` (with its worker process) on a free port; under :mod:`cpu_sampler` with ``profile``."""
    port = free_port()
    args = ["serve", "--port", str(port), "--db", f"sqlite:///{db_path}", "--admin-token", "bench-admin"]
    cmd = [str(ROOT / ".venv" / "bin" / "lidarslam"), *args]
    env = dict(os.environ)
    if profile is not None:
        cmd = [sys.executable, str(ROOT / "benchmarks" / "cpu_sampler.py"), *args]
        env["SAMPLE_OUT"] = str(profile)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    url = f"http://127.0.0.1:{port}"
    wait_ready(url, proc)
    return url, proc


def counts(db_path: Path) -> tuple[int, int]:
    """(frames stored, frames mapped) of the one session in the database."""
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
    try:
        row = con.execute("SELECT id, frames_received FROM sessions").fetchone()
        if row is None:
            return 0, 0
        mapped = con.execute("SELECT count(*) FROM poses WHERE session_id = ?", (row[0],)).fetchone()[0]
        return int(row[1]), int(mapped)
    except sqlite3.OperationalError:  # the schema is not there yet, or a writer holds a lock for a moment
        return 0, 0
    finally:
        con.close()


def cpu_s(root: int) -> dict[int, float]:
    """CPU seconds (user + system) of ``root`` and each of its descendants, by pid, from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    parent: dict[int, int] = {}
    used: dict[int, float] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid = int(stat.parent.name)
        parent[pid] = int(fields[1])
        used[pid] = (int(fields[11]) + int(fields[12])) / tick
    out = {}
    for pid in used:
        p = pid
        while p not in (0, 1) and p != root:
            p = parent.get(p, 0)
        if p == root:
            out[pid] = used[pid]
    return out


def one_run(archive: Path, frames: int, reference: bytes | None, work: Path,
            profile: Path | None = None) -> dict[str, float | bool | None]:  # fmt: skip
    db_path = work / "service.db"
    url, server = serve(db_path, profile)
    browser = DevTools(f"{url}/", work, *WEBGL_FLAGS, "--window-size=900,650")
    out: dict[str, float | bool | None] = {}
    try:
        browser.wait_for("document.readyState === 'complete' && window.lidarslamUpload", 30)
        found = browser.call("Runtime.evaluate", expression="document.querySelector('#capture')")
        cpu0 = {"server": cpu_s(server.pid), "chromium": cpu_s(browser.proc.pid)}
        t0 = time.monotonic()
        browser.call("DOM.setFileInputFiles", files=[str(archive)], objectId=found["result"]["objectId"])
        first_pose = stored = mapped = view = None
        deadline = t0 + 900
        while time.monotonic() < deadline:
            now = time.monotonic() - t0
            if view is None and browser.evaluate("location.pathname.startsWith('/view/')"):
                view = now
            n_stored, n_mapped = counts(db_path)
            if first_pose is None and n_mapped > 0:
                first_pose = now
            if stored is None and n_stored >= frames:
                stored = now
                cpu1 = {"server": cpu_s(server.pid), "chromium": cpu_s(browser.proc.pid)}
                if reference is None:
                    break
            if n_mapped >= frames:
                mapped = now
                break
            time.sleep(0.1)
        if stored is None:
            raise RuntimeError(f"not every frame was stored in 900 s: {counts(db_path)}")
        browser.wait_for("location.pathname.startsWith('/view/') && document.readyState === 'complete'", 30)
        up = json.loads(str(browser.evaluate("sessionStorage.getItem('lidarslam.lastUpload')")))
        out.update(upload_s=(up["sentAt"] - up["startedAt"]) / 1000.0, view_s=view, first_pose_s=first_pose,
                   stored_s=stored, e2e_fps=frames / stored, mapped_s=mapped)  # fmt: skip
        # CPU seconds from the file chosen to every frame stored: the API process, its worker, the browser.
        api = cpu1["server"].get(server.pid, 0.0) - cpu0["server"].get(server.pid, 0.0)
        rest = sum(cpu1["server"].values()) - sum(cpu0["server"].values()) - api
        out.update(cpu_api_s=api, cpu_worker_s=rest,
                   cpu_chromium_s=sum(cpu1["chromium"].values()) - sum(cpu0["chromium"].values()))  # fmt: skip
        if reference is not None:
            sid = str(browser.evaluate("location.pathname.split('/').pop()"))
            token = urllib.parse.parse_qs(str(browser.evaluate("location.hash")).lstrip("#"))["token"][0]
            got = httpx.get(f"{url}/api/v1/sessions/{sid}/trajectory.tum", timeout=120,
                            headers={"Authorization": f"Bearer {token}"})  # fmt: skip
            got.raise_for_status()
            out["trajectory_equal"] = got.content == reference
    finally:
        browser.close()
        server.terminate()
        server.wait(timeout=30)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", type=Path, default=ROOT.parent / "shared" / "data" / "depth" / "stray-office-a")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-map", action="store_true", help="stop each run once every frame is stored")
    ap.add_argument("--profile-api", type=Path, help="sample the API process's CPU (cpu_sampler.py) into FILE.N")
    ap.add_argument("--map3d-out", type=Path, default=Path(tempfile.gettempdir()) / "bench-upload-map3d")
    args = ap.parse_args()
    if CHROMIUM is None:
        sys.exit("chromium is not installed (apt-get install chromium)")
    from lidarslam.io import depth_registry

    frames = len(depth_registry.read_capture(args.capture).frames)
    archive = zip_capture(args.capture, Path(tempfile.gettempdir()) / f"bench-upload-{args.capture.name}.zip")
    reference = None if args.no_map else map3d_trajectory(args.capture, args.map3d_out / args.capture.name)
    print(f"{args.capture.name}: {frames} frames, {archive.stat().st_size / 1e6:.1f} MB zipped; "
          f"load {os.getloadavg()[0]:.2f}")  # fmt: skip
    runs = []
    for k in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="bench-upload-") as work:
            profile = None if args.profile_api is None else args.profile_api.with_suffix(f".{k + 1}.txt")
            r = one_run(archive, frames, reference, Path(work), profile)
        runs.append(r)
        fmt = {key: (f"{v:.1f}" if isinstance(v, float) else str(v)) for key, v in r.items()}
        print(f"run {k + 1}: " + ", ".join(f"{key} {v}" for key, v in fmt.items())
              + f"; load {os.getloadavg()[0]:.2f}", flush=True)  # fmt: skip
    keys = ("upload_s", "view_s", "first_pose_s", "stored_s", "e2e_fps", "mapped_s")
    med = {key: statistics.median(float(r[key]) for r in runs if r.get(key) is not None)  # type: ignore[arg-type]
           for key in keys if any(r.get(key) is not None for r in runs)}  # fmt: skip
    print("median: " + ", ".join(f"{key} {v:.1f}" for key, v in med.items())
          + f"; load average now {' '.join(f'{v:.2f}' for v in os.getloadavg())}")  # fmt: skip
    if reference is not None:
        print("trajectory byte-identical to map3d in every run:", all(r.get("trajectory_equal") for r in runs))


if __name__ == "__main__":
    main()
