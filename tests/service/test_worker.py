"""The worker: processing in sequence order, lease fencing, and kill -9 at any moment then resume to the same
result as an uninterrupted run (a real worker subprocess on a real SQLite file)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from conftest import lidar_session_body, scan_json, sim_scans
from lidarslam.cli.service import SINGLE_THREADED
from lidarslam.service.app import create_app
from lidarslam.service.models import PoseRow
from lidarslam.service.settings import Settings
from lidarslam.service.worker import LeaseLostError, Worker
from lidarslam.service.worker_store import commit_results


def upload_all(client: TestClient, scans: list[Any], sensor: Any) -> tuple[str, str]:
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    for i, scan in enumerate(scans):
        res = client.post(
            f"/api/v1/sessions/{created['id']}/frames",
            json=scan_json(i, scan),
            headers={"Authorization": f"Bearer {created['token']}"},
        )
        assert res.status_code == 200
    return created["id"], created["token"]


def poses_of(client: TestClient, sid: str, token: str) -> list[Any]:
    res = client.get(
        f"/api/v1/sessions/{sid}/poses?limit=10000", headers={"Authorization": f"Bearer {token}"}
    )
    return [(p["seq"], p["pose"], p["error"]) for p in res.json()["poses"]]


def processed(client: TestClient, sid: str) -> int:
    with client.app.state.db.read() as s:
        return int(s.scalar(select(func.count()).select_from(PoseRow).where(PoseRow.session_id == sid)) or 0)


def test_lease_fencing(settings: Settings) -> None:
    settings = replace(settings, lease_s=0.2)
    client = TestClient(create_app(settings))
    sensor, scans = sim_scans(4)
    sid, _ = upload_all(client, scans, sensor)
    a, b = Worker(client.app.state.db, settings), Worker(client.app.state.db, settings)
    assert a.claim() == sid
    assert b.claim() is None  # held by a
    time.sleep(0.3)  # a stalls past its lease
    assert b.claim() == sid
    with pytest.raises(LeaseLostError):
        commit_results(a.db, a.leases, sid, [(0, 0.0, [1.0] * 16, None)], None)
    assert processed(client, sid) == 0
    assert b.process(sid) == len(scans)


def test_kill_and_resume_equals_uninterrupted(tmp_path: Path) -> None:
    sensor, scans = sim_scans(70, seed=3)
    # Uninterrupted reference: the same worker command, never killed.
    ref_url = f"sqlite:///{tmp_path / 'ref.db'}"
    ref = TestClient(create_app(Settings(db_url=ref_url)))
    ref_sid, ref_token = upload_all(ref, scans, sensor)
    ref_cmd = [
        sys.executable,
        "-m",
        "lidarslam.cli.main",
        "worker",
        "--db",
        ref_url,
        "--checkpoint-every",
        "7",
    ]
    ref_proc = subprocess.Popen(
        ref_cmd, env={**os.environ, **SINGLE_THREADED}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    # Killed twice with kill -9, restarted each time, in real worker processes.
    url = f"sqlite:///{tmp_path / 'crash.db'}"
    crash = TestClient(create_app(Settings(db_url=url)))
    sid, token = upload_all(crash, scans, sensor)
    cmd = [
        sys.executable,
        "-m",
        "lidarslam.cli.main",
        "worker",
        "--db",
        url,
        "--checkpoint-every",
        "7",
        "--lease-s",
        "1",
    ]
    env = {**os.environ, **SINGLE_THREADED}  # as the worker would re-exec itself
    kills = []
    for target in (15, 40, None):
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                n = processed(crash, sid)
                if (target is not None and n >= target) or n == len(scans):
                    break
                time.sleep(0.005)
            if target is not None:
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=10)
                kills.append(processed(crash, sid))
            else:
                # Wait for the final checkpoint, then stop the last worker.
                while time.monotonic() < deadline:
                    st = crash.get(
                        f"/api/v1/sessions/{sid}", headers={"Authorization": f"Bearer {token}"}
                    ).json()
                    if st["checkpoint_seq"] == len(scans) - 1:
                        break
                    time.sleep(0.05)
        finally:
            proc.kill()
            proc.wait(timeout=10)
    deadline = time.monotonic() + 60
    while (
        time.monotonic() < deadline
        and ref.get(f"/api/v1/sessions/{ref_sid}", headers={"Authorization": f"Bearer {ref_token}"}).json()[
            "checkpoint_seq"
        ]
        != len(scans) - 1
    ):
        time.sleep(0.05)
    ref_proc.kill()
    ref_proc.wait(timeout=10)
    assert all(0 < k < len(scans) for k in kills), kills  # both kills landed mid-session
    assert poses_of(crash, sid, token) == poses_of(ref, ref_sid, ref_token)
    assert len(poses_of(crash, sid, token)) == len(scans)
    h = {"Authorization": f"Bearer {token}"}
    got = crash.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=h).content
    want = ref.get(
        f"/api/v1/sessions/{ref_sid}/trajectory.tum", headers={"Authorization": f"Bearer {ref_token}"}
    ).content
    assert got == want and len(got.splitlines()) == len(scans)
    got_map = crash.get(f"/api/v1/sessions/{sid}/map.pgm", headers=h).content
    want_map = ref.get(
        f"/api/v1/sessions/{ref_sid}/map.pgm", headers={"Authorization": f"Bearer {ref_token}"}
    ).content
    assert got_map == want_map


def test_unreadable_checkpoint_is_rebuilt_from_the_frames(settings: Settings) -> None:
    """A checkpoint another code version wrote (here: garbage) is not trusted: the worker replays from seq 0."""
    from sqlalchemy import update

    from lidarslam.service.models import CheckpointRow

    client = TestClient(create_app(settings))
    sensor, scans = sim_scans(12)
    ref_sid, ref_tok = upload_all(client, scans, sensor)
    sid, tok = upload_all(client, scans[:6], sensor)
    Worker(client.app.state.db, settings).run(until_idle=True)
    with client.app.state.db.session() as s:
        s.execute(update(CheckpointRow).where(CheckpointRow.session_id == sid).values(state=b"not a pickle"))
    assert_409 = client.get(f"/api/v1/sessions/{sid}/map.ply", headers={"Authorization": f"Bearer {tok}"})
    assert assert_409.status_code == 409 and "another version" in assert_409.json()["error"]
    for i, scan in enumerate(scans[6:], start=6):
        client.post(
            f"/api/v1/sessions/{sid}/frames",
            json=scan_json(i, scan),
            headers={"Authorization": f"Bearer {tok}"},
        )
    worker = Worker(client.app.state.db, settings)  # a fresh worker: no pipeline in memory
    worker.run(until_idle=True)
    assert worker.stats.replayed == 6
    assert poses_of(client, sid, tok) == poses_of(client, ref_sid, ref_tok)
    got = client.get(
        f"/api/v1/sessions/{sid}/trajectory.tum", headers={"Authorization": f"Bearer {tok}"}
    ).content
    want = client.get(
        f"/api/v1/sessions/{ref_sid}/trajectory.tum", headers={"Authorization": f"Bearer {ref_tok}"}
    )
    assert got == want.content


def test_depth_session_killed_between_checkpoints_resumes_exactly(tmp_path: Path) -> None:
    from depth_resume import assert_depth_resume_is_exact

    assert_depth_resume_is_exact(f"sqlite:///{tmp_path / 'ref.db'}", f"sqlite:///{tmp_path / 'crash.db'}")
