"""Crashes (quick version; ``benchmarks/soak.py`` runs the long one):

- ``kill -9`` of the worker subprocess at seeded random points of a session, then a restart: every stored
  frame is processed exactly once and the final trajectory equals, to the bit, that of an uninterrupted run;
- ``kill -9`` of the server in the middle of uploads, then a restart: every acknowledged frame is stored, once;
- the database unreachable (PostgreSQL stopped under the running app): 503 with ``Retry-After``, nothing
  acknowledged without a commit, and the same app recovers once the database is back, without a restart.
"""

from __future__ import annotations

import random
import signal
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import (
    ADMIN,
    auth,
    binary_headers,
    crash_cycles,
    lidar_session_body,
    pg_cluster,
    processed_poses,
    run_worker_to_end,
    scan_binary,
    sim_scans,
    start_server,
    store_session,
)

N_FRAMES = 40


@pytest.fixture(scope="module")
def capture() -> tuple[Any, list[Any]]:
    return sim_scans(N_FRAMES, seed=11)


def test_worker_killed_at_random_points_resumes_exactly_once(tmp_path: Path, capture: Any) -> None:
    sensor, scans = capture
    ref_url, crash_url = f"sqlite:///{tmp_path / 'ref.db'}", f"sqlite:///{tmp_path / 'crash.db'}"
    ref_sid = store_session(ref_url, scans, sensor)
    crash_sid = store_session(crash_url, scans, sensor)
    run_worker_to_end(ref_url, ref_sid, N_FRAMES, tmp_path)
    landed = crash_cycles(crash_url, crash_sid, N_FRAMES, tmp_path, kills=3, seed=20261214)
    assert landed >= 2, "the kills came too late to interrupt the session"
    ref, got = processed_poses(ref_url, ref_sid), processed_poses(crash_url, crash_sid)
    assert sorted(got) == list(range(N_FRAMES)), "a frame was lost or processed twice"
    assert all(err is None for _, err in got.values()), [e for _, e in got.values() if e]
    mismatched = [seq for seq in range(N_FRAMES) if got[seq][0] != ref[seq][0]]
    assert not mismatched, f"poses differ from the uninterrupted run at frames {mismatched[:10]}"


def test_server_killed_during_uploads_keeps_every_acknowledged_frame(tmp_path: Path, capture: Any) -> None:
    import sqlite3

    sensor, scans = capture
    db = tmp_path / "uploads.db"
    server = start_server(f"sqlite:///{db}", tmp_path)
    created = httpx.post(f"{server.url}/api/v1/sessions", json=lidar_session_body(sensor)).json()
    sid, token = created["id"], created["token"]
    acked: dict[int, float] = {}
    failures: list[str] = []
    done = threading.Event()

    def client() -> None:
        with httpx.Client(base_url=server.url, timeout=5) as http:
            for i, scan in enumerate(scans):
                for _attempt in range(200):
                    try:
                        res = http.post(f"/api/v1/sessions/{sid}/frames", content=scan_binary(i, scan),
                                        headers=binary_headers(token))  # fmt: skip
                    except httpx.HTTPError:
                        time.sleep(0.05)  # the server is down: retry the same frame
                        continue
                    if res.status_code == 200:
                        acked[i] = time.monotonic()
                        break
                    if res.status_code != 503:
                        failures.append(f"frame {i}: {res.status_code} {res.text[:200]}")
                        break
                    time.sleep(0.05)
                time.sleep(0.01)
        done.set()

    thread = threading.Thread(target=client)
    thread.start()
    rng = random.Random(7)
    kills: list[tuple[float, int]] = []
    try:
        for _ in range(2):
            target = rng.randrange(5, N_FRAMES - 10) if not kills else rng.randrange(kills[-1][1] + 3, N_FRAMES - 3)
            while len(acked) < target and not done.is_set():
                time.sleep(0.01)
            time.sleep(rng.uniform(0, 0.03))
            kills.append((time.monotonic(), len(acked)))
            server.stop(signal.SIGKILL)
            server = start_server(f"sqlite:///{db}", tmp_path, port=server.port)
        thread.join(timeout=120)
    finally:
        server.stop()
    assert not failures, failures
    assert len(kills) == 2 and all(0 < k < N_FRAMES for _, k in kills), kills
    with sqlite3.connect(db) as con:
        stored = [r[0] for r in con.execute("SELECT seq FROM frames WHERE session_id = ?", (sid,))]
    assert len(stored) == len(set(stored)), "a frame was stored twice"
    before_kill = {seq for seq, t in acked.items() if t < kills[-1][0]}
    assert before_kill <= set(stored), f"acknowledged frames lost: {sorted(before_kill - set(stored))}"
    assert sorted(stored) == sorted(acked) == list(range(N_FRAMES))


def test_database_unreachable_gives_503_and_recovers_without_restart(capture: Any) -> None:
    from fastapi.testclient import TestClient

    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings
    from lidarslam.service.worker import Worker

    sensor, scans = capture
    with pg_cluster() as pg:
        if pg is None:
            pytest.skip("PostgreSQL is not installed (initdb/pg_ctl not found)")
        settings = Settings(db_url=pg.fresh_database("outage"), admin_token=ADMIN, checkpoint_every=5)
        client = TestClient(create_app(settings))
        created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        sid, token = created["id"], created["token"]
        url = f"/api/v1/sessions/{sid}/frames"
        for i in range(5):
            assert client.post(url, content=scan_binary(i, scans[i]), headers=binary_headers(token)).status_code == 200
        pg.stop("fast")
        try:
            for i in range(5, 8):
                res = client.post(url, content=scan_binary(i, scans[i]), headers=binary_headers(token))
                assert res.status_code == 503, res.text
                assert (
                    res.headers["content-type"].startswith("application/json") and int(res.headers["retry-after"]) > 0
                )
                assert res.json()["status"] == 503
            ready = client.get("/readyz")
            assert ready.status_code == 503 and "retry-after" in ready.headers
            assert client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).status_code == 503
            worker = Worker(client.app.state.db, settings)  # type: ignore[attr-defined]
            stop = threading.Event()
            thread = threading.Thread(target=worker.run, args=(stop,))
            thread.start()
            time.sleep(0.5)
        finally:
            pg.start()
        assert client.get("/readyz").status_code == 200
        for i in range(5, N_FRAMES):  # the same app, no restart
            res = client.post(url, content=scan_binary(i, scans[i]), headers=binary_headers(token))
            assert res.status_code == 200, res.text
        deadline = time.monotonic() + 120
        while client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()["frames_processed"] < N_FRAMES:
            assert time.monotonic() < deadline, "the worker did not recover from the outage"
            time.sleep(0.1)
        stop.set()
        thread.join(timeout=30)
        assert worker.stats.db_errors >= 1, "the worker never saw the outage"
        st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
        assert st["frames_received"] == N_FRAMES and st["errors"] == 0
        poses = processed_poses(settings.db_url, sid)
        assert sorted(poses) == list(range(N_FRAMES))
        client.app.state.db.dispose()  # type: ignore[attr-defined]


def test_deleting_a_session_while_the_worker_maps_it(tmp_path: Path, capture: Any) -> None:
    """The owner deletes the session mid-processing: the worker drops it without error, nothing of it is left
    in any table, and the worker goes on with another session."""
    import sqlite3

    from fastapi.testclient import TestClient

    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings
    from lidarslam.service.worker import Worker

    sensor, scans = capture
    db = tmp_path / "delete.db"
    settings = Settings(db_url=f"sqlite:///{db}", admin_token=ADMIN, checkpoint_every=3)
    client = TestClient(create_app(settings))
    doomed = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    other = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    for s in (doomed, other):
        for i, scan in enumerate(scans):
            assert client.post(f"/api/v1/sessions/{s['id']}/frames", content=scan_binary(i, scan),
                               headers=binary_headers(s["token"])).status_code == 200  # fmt: skip
    worker = Worker(client.app.state.db, settings)  # type: ignore[attr-defined]
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,))
    thread.start()
    while not processed_poses(settings.db_url, doomed["id"]) and thread.is_alive():
        time.sleep(0.01)
    res = client.delete(f"/api/v1/sessions/{doomed['id']}", headers=auth(doomed["token"]))
    assert res.status_code == 200, res.text
    late = client.post(f"/api/v1/sessions/{doomed['id']}/frames", content=scan_binary(0, scans[0]),
                       headers=binary_headers(doomed["token"]))  # fmt: skip
    assert late.status_code == 403 and late.json()["status"] == 403  # gone: the token opens nothing
    deadline = time.monotonic() + 120
    while len(processed_poses(settings.db_url, other["id"])) < N_FRAMES:
        assert thread.is_alive() and time.monotonic() < deadline, "the worker died or stalled after the delete"
        time.sleep(0.05)
    stop.set()
    thread.join(timeout=30)
    with sqlite3.connect(db) as con:
        for table in ("frames", "poses", "checkpoints", "leases", "sessions"):
            column = "id" if table == "sessions" else "session_id"
            left = con.execute(f"SELECT count(*) FROM {table} WHERE {column} = ?", (doomed["id"],)).fetchone()[0]
            assert left == 0, f"{left} rows of the deleted session remain in {table}"
