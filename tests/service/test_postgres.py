"""The service on a real PostgreSQL (a throw-away cluster): API, concurrent duplicate uploads, two workers sharing
the work with FOR UPDATE SKIP LOCKED, kill -9 and resume, and the database going away and coming back."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pg_cluster import PgCluster, pg_bin
from sqlalchemy import select, text

from conftest import lidar_session_body, scan_json, sim_scans
from lidarslam.cli.service import SINGLE_THREADED
from lidarslam.service.app import create_app
from lidarslam.service.db import Database
from lidarslam.service.models import FrameRow
from lidarslam.service.settings import Settings

pytestmark = [
    pytest.mark.postgres,
    pytest.mark.skipif(pg_bin() is None, reason="PostgreSQL binaries not installed (apt-get install postgresql)"),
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


# Test-only triggers in the throw-away database: every claim and release of a lease and every pose row inserted, in
# the order PostgreSQL executed them (a sequence: positions are compared, never clocks or durations).
ACTIVITY_LOG_DDL = (
    "CREATE TABLE activity_log (id bigserial PRIMARY KEY, session_id text, worker text, what text)",
    """CREATE FUNCTION log_lease() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN
        INSERT INTO activity_log (session_id, worker, what) VALUES (NEW.session_id, coalesce(NEW.owner, OLD.owner),
            CASE WHEN NEW.owner IS NULL THEN 'release' ELSE 'claim' END);
        RETURN NULL; END $$""",
    "CREATE TRIGGER log_lease AFTER UPDATE ON leases FOR EACH ROW WHEN (OLD.owner IS DISTINCT FROM NEW.owner)"
    " EXECUTE FUNCTION log_lease()",
    """CREATE FUNCTION log_pose() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN
        INSERT INTO activity_log (session_id, worker, what) VALUES (NEW.session_id, NEW.worker, 'pose');
        RETURN NULL; END $$""",
    "CREATE TRIGGER log_pose AFTER INSERT ON poses FOR EACH ROW EXECUTE FUNCTION log_pose()",
)


@dataclass
class Hold:
    """One worker's lease on one session, from its claim to its release (positions in ``activity_log``), and the
    positions of the pose rows it committed meanwhile."""

    worker: str
    session_id: str
    start: int
    end: float = math.inf  # still held when the worker was killed
    poses: list[int] = field(default_factory=list)


def lease_holds(log: list[Any]) -> list[Hold]:
    """The holds in ``activity_log`` rows (id, session_id, worker, what), in order; every pose row must fall inside
    a hold of its own worker on its session (a worker processes a session only while holding its lease)."""
    holds: list[Hold] = []
    held: dict[str, Hold] = {}
    for pos, sid, worker, what in log:
        if what == "claim":
            if sid in held:  # taken over after its lease expired
                held.pop(sid).end = pos
            held[sid] = Hold(worker, sid, pos)
            holds.append(held[sid])
        elif what == "release":
            assert held.get(sid) is not None and held[sid].worker == worker, (pos, sid, worker)
            held.pop(sid).end = pos
        elif what == "pose":
            assert held.get(sid) is not None and held[sid].worker == worker, f"pose {pos} outside its lease"
            held[sid].poses.append(pos)
    return holds


def workers_waiting_for(db: Database, pid: int) -> int:
    """How many test workers (application_name lidarslam-test-worker-K) have a query waiting for a lock of the
    backend ``pid``."""
    sql = text(
        "SELECT count(DISTINCT application_name) FROM pg_stat_activity"
        " WHERE application_name LIKE 'lidarslam-test-worker-%' AND :pid = ANY(pg_blocking_pids(pid))"
    )
    with db.read() as s:  # a new transaction each time: the statistics are per snapshot
        return int(s.execute(sql, {"pid": pid}).scalar() or 0)


def test_two_workers_process_two_sessions_in_parallel(pg_url: str) -> None:
    client = TestClient(create_app(Settings(db_url=pg_url)))
    sensor, scans = sim_scans(40, seed=4)
    sessions = [
        (b["id"], b["token"])
        for b in (client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json() for _ in range(2))
    ]
    db = client.app.state.db
    with db.session() as s:
        for ddl in ACTIVITY_LOG_DDL:
            s.execute(text(ddl))
    # A gate: the test locks the leases table (plain reads pass, claims wait) while the workers start and both
    # sessions' frames are stored, until both workers, warmed up and seeing pending frames, wait in their claims.
    # Then they go for work at the same moment, however long either took to start on a loaded machine.
    gate = db.engine.connect()
    gate.execute(text("LOCK TABLE leases IN EXCLUSIVE MODE"))
    gate_pid = int(gate.execute(text("SELECT pg_backend_pid()")).scalar_one())
    procs = [
        subprocess.Popen(
            worker_cmd(f"{pg_url}?application_name=lidarslam-test-worker-{k}"),
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for k in range(2)
    ]
    try:
        for i, scan in enumerate(scans):
            for sid, tok in sessions:
                res = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=auth(tok))
                assert res.status_code == 200
        deadline = time.monotonic() + 60
        while (waiting := workers_waiting_for(db, gate_pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert waiting == 2, "both workers waiting for the gate in their claims, started and warmed up, in 60 s"
        gate.commit()  # open the gate
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            sts = [client.get(f"/api/v1/sessions/{sid}", headers=auth(tok)).json() for sid, tok in sessions]
            if all(st["frames_processed"] == len(scans) for st in sts):
                break
            time.sleep(0.05)
    finally:
        gate.close()
        for p in procs:
            p.kill()
            p.wait(timeout=10)
    with db.read() as s:
        log = s.execute(text("SELECT id, session_id, worker, what FROM activity_log ORDER BY id")).all()
    holds = [h for h in lease_holds(log) if h.poses]  # the holds that processed frames (not only a checkpoint)
    assert [sum(len(h.poses) for h in holds if h.session_id == sid) for sid, _ in sessions] == [len(scans)] * 2
    assert len({h.worker for h in holds}) == 2, "both workers took part"
    # In parallel, not one after the other: while both workers held a lease, on different sessions, each committed
    # poses of its session. Workers taking turns (one claim, or one session's frames, at a time) never do, however
    # fast or slow the machine: judged by the order PostgreSQL saw claims, commits and releases in, not by how many
    # frames were committed within some time.
    both_working = [
        (a, b)
        for a in holds
        for b in holds
        if a.worker < b.worker
        and a.session_id != b.session_id
        and any(b.start < p < b.end for p in a.poses)
        and any(a.start < p < a.end for p in b.poses)
    ]
    assert both_working, "the two workers never processed their sessions at the same time"
    poses = [client.get(f"/api/v1/sessions/{sid}/poses?limit=100", headers=auth(tok)).json() for sid, tok in sessions]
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
    want_poses = client.get(f"/api/v1/sessions/{ref_sid}/poses?limit=1000", headers=auth(ref_tok)).json()["poses"]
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
        client.get(f"/api/v1/sessions/{created['id']}", headers=auth(created["token"])).json()["frames_received"] == 2
    )


def test_depth_session_killed_between_checkpoints_resumes_exactly_on_postgres(cluster: PgCluster) -> None:
    from depth_resume import assert_depth_resume_is_exact

    assert_depth_resume_is_exact(
        cluster.create_database("r" + uuid.uuid4().hex[:10]), cluster.create_database("c" + uuid.uuid4().hex[:10])
    )
