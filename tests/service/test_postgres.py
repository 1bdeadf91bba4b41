"""The service on a real PostgreSQL (a throw-away cluster): API, concurrent duplicate uploads, two workers sharing
the work with FOR UPDATE SKIP LOCKED, kill -9 and resume, and the database going away and coming back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pg_cluster import PgCluster, pg_bin
from sqlalchemy import select, text

from conftest import lidar_session_body, scan_json, sim_scans
from lidarslam.cli.service import SINGLE_THREADED
from lidarslam.service.app import create_app
from lidarslam.service.models import FrameRow, PoseRow
from lidarslam.service.settings import Settings

pytestmark = [
    pytest.mark.postgres,
    pytest.mark.skipif(
        pg_bin() is None, reason="PostgreSQL binaries not installed (apt-get install postgresql)"
    ),
]


@pytest.fixture
def pg_url(cluster: PgCluster) -> str:
    return cluster.create_database("t" + uuid.uuid4().hex[:10])


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def new_session(client: TestClient, scans: list[Any], sensor: Any) -> tuple[str, str]:
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    for i, scan in enumerate(scans):
        res = client.post(
            f"/api/v1/sessions/{created['id']}/frames",
            json=scan_json(i, scan),
            headers=auth(created["token"]),
        )
        assert res.status_code == 200, res.text
    return created["id"], created["token"]


ENV = {**os.environ, **SINGLE_THREADED}  # what the worker would re-exec itself with


def worker_cmd(url: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "lidarslam.cli.main", "worker", "--db", url, *extra]


def test_concurrent_duplicates_stored_once(pg_url: str) -> None:
    client = TestClient(create_app(Settings(db_url=pg_url)))
    sensor, scans = sim_scans(3)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    results: list[Any] = []

    def send() -> None:
        res = client.post(
            f"/api/v1/sessions/{created['id']}/frames",
            json=scan_json(0, scans[0]),
            headers=auth(created["token"]),
        )
        results.append((res.status_code, res.json()))

    threads = [threading.Thread(target=send) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert {code for code, _ in results} == {200} and len({r["sha256"] for _, r in results}) == 1
    with client.app.state.db.read() as s:
        assert len(s.scalars(select(FrameRow.id).where(FrameRow.session_id == created["id"])).all()) == 1
    st = client.get(f"/api/v1/sessions/{created['id']}", headers=auth(created["token"])).json()
    assert st["frames_received"] == 1


def test_two_workers_process_two_sessions_in_parallel(pg_url: str) -> None:
    client = TestClient(create_app(Settings(db_url=pg_url)))
    sensor, scans = sim_scans(40, seed=4)
    sessions = [
        (b["id"], b["token"])
        for b in (client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json() for _ in range(2))
    ]
    app_name = "lidarslam-test-worker"
    procs = [
        subprocess.Popen(
            worker_cmd(f"{pg_url}?application_name={app_name}"),
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(2)
    ]
    # Wait until both workers are connected, then feed both sessions at once, frame by frame.
    deadline = time.monotonic() + 60
    sql = text("SELECT count(DISTINCT pid) FROM pg_stat_activity WHERE application_name = :a")
    while time.monotonic() < deadline:
        with client.app.state.db.read() as s:  # a new transaction each time: the statistics are per snapshot
            if (s.execute(sql, {"a": app_name}).scalar() or 0) >= 2:
                break
        time.sleep(0.1)
    for i, scan in enumerate(scans):
        for sid, tok in sessions:
            res = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=auth(tok))
            assert res.status_code == 200
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            sts = [client.get(f"/api/v1/sessions/{sid}", headers=auth(tok)).json() for sid, tok in sessions]
            if all(
                st["frames_processed"] == len(scans) and st["checkpoint_seq"] == len(scans) - 1 for st in sts
            ):
                break
            time.sleep(0.1)
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)
    spans = {}
    by_worker: dict[str, list[float]] = {}
    with client.app.state.db.read() as s:
        for sid, _ in sessions:
            rows = s.execute(
                select(PoseRow.worker, PoseRow.processed_at).where(PoseRow.session_id == sid)
            ).all()
            assert len(rows) == len(scans)
            spans[sid] = (
                min(r.processed_at for r in rows),
                max(r.processed_at for r in rows),
                {r.worker for r in rows},
            )
            for r in rows:
                by_worker.setdefault(r.worker, []).append(r.processed_at)
    (a0, a1, wa), (b0, b1, wb) = spans.values()
    assert len(wa | wb) == 2 and len(by_worker) == 2, "both workers took part"
    assert min(a1, b1) > max(a0, b0), "the two sessions were processed at the same time"
    # One worker alternating between the sessions would also interleave them; two in parallel commit at the same
    # time: while both were active, each committed frames (its own commits interleaved with the other's).
    (t1, t2) = (sorted(v) for v in by_worker.values())
    lo, hi = max(t1[0], t2[0]), min(t1[-1], t2[-1])
    assert hi > lo, "the two workers were never active at the same time"
    both = [sum(lo <= t <= hi for t in ts) for ts in (t1, t2)]
    assert min(both) >= 10, f"commits while both workers were active: {both}"
    poses = [
        client.get(f"/api/v1/sessions/{sid}/poses?limit=100", headers=auth(tok)).json()
        for sid, tok in sessions
    ]
    assert poses[0] == poses[1]  # same frames, same deterministic result on either worker


def test_kill_and_resume_on_postgres(pg_url: str) -> None:
    client = TestClient(create_app(Settings(db_url=pg_url)))
    sensor, scans = sim_scans(60, seed=6)
    # The reference session: processed uninterrupted by its own worker process, before the other one exists.
    ref_sid, ref_tok = new_session(client, scans, sensor)
    ref_proc = subprocess.Popen(worker_cmd(pg_url), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while client.get(f"/api/v1/sessions/{ref_sid}", headers=auth(ref_tok)).json()["checkpoint_seq"] != 59:
            assert time.monotonic() < deadline, "the reference session was not processed in time"
            time.sleep(0.05)
    finally:
        ref_proc.terminate()
        ref_proc.wait(timeout=30)
    # The other session is fed live at ~100 Hz (as a fast sensor would) while a worker process maps it; the worker
    # is killed with SIGKILL once 12 frames are processed, mid-stream, and a new one resumes.
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    sid, tok = created["id"], created["token"]

    def feed() -> None:
        for i, scan in enumerate(scans):
            res = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=auth(tok))
            assert res.status_code == 200, res.text
            time.sleep(0.01)

    feeder = threading.Thread(target=feed)
    proc = subprocess.Popen(
        worker_cmd(pg_url, "--lease-s", "1"), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    feeder.start()
    killed_at = None
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            n = client.get(f"/api/v1/sessions/{sid}", headers=auth(tok)).json()["frames_processed"]
            if killed_at is None and n >= 12:
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=10)
                killed_at = n
                proc = subprocess.Popen(
                    worker_cmd(pg_url, "--lease-s", "1"),
                    env=ENV,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            st = client.get(f"/api/v1/sessions/{sid}", headers=auth(tok)).json()
            if st["checkpoint_seq"] == len(scans) - 1:
                break
            time.sleep(0.01)
    finally:
        feeder.join(timeout=60)
        proc.kill()
        proc.wait(timeout=10)
    assert killed_at is not None and killed_at < len(scans)
    got = client.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=auth(tok)).content
    want = client.get(f"/api/v1/sessions/{ref_sid}/trajectory.tum", headers=auth(ref_tok)).content
    got_poses = client.get(f"/api/v1/sessions/{sid}/poses?limit=1000", headers=auth(tok)).json()["poses"]
    want_poses = client.get(f"/api/v1/sessions/{ref_sid}/poses?limit=1000", headers=auth(ref_tok)).json()[
        "poses"
    ]
    first = next((i for i, (a, b) in enumerate(zip(got_poses, want_poses, strict=True)) if a != b), None)
    assert first is None, f"killed at {killed_at}: poses differ from seq {first}"
    assert got == want and len(got.splitlines()) == len(scans)


def test_database_down_then_back(cluster: PgCluster, pg_url: str) -> None:
    client = TestClient(create_app(Settings(db_url=pg_url)))
    sensor, scans = sim_scans(3)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    url = f"/api/v1/sessions/{created['id']}/frames"
    assert client.post(url, json=scan_json(0, scans[0]), headers=auth(created["token"])).status_code == 200
    cluster.stop()
    try:
        res = client.post(url, json=scan_json(1, scans[1]), headers=auth(created["token"]))
        assert res.status_code == 503 and res.headers["retry-after"] and "database" in res.json()["error"]
        assert client.get("/readyz").status_code == 503
    finally:
        cluster.start()
    # Recovery without restarting the app: the pool reconnects.
    res = client.post(url, json=scan_json(1, scans[1]), headers=auth(created["token"]))
    assert res.status_code == 200, res.text
    assert (
        client.get(f"/api/v1/sessions/{created['id']}", headers=auth(created["token"])).json()[
            "frames_received"
        ]
        == 2
    )


def test_depth_session_killed_between_checkpoints_resumes_exactly_on_postgres(cluster: PgCluster) -> None:
    from depth_resume import assert_depth_resume_is_exact

    assert_depth_resume_is_exact(
        cluster.create_database("r" + uuid.uuid4().hex[:10]), cluster.create_database("c" + uuid.uuid4().hex[:10])
    )
