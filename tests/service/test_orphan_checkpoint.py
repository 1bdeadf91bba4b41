"""A worker that dies after processing a session's last frames but before their idle checkpoint leaves the
downloads stale: another worker must notice the lagging checkpoint, replay and write it."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from conftest import lidar_session_body, scan_json, sim_scans
from lidarslam.service import worker as worker_module
from lidarslam.service.app import create_app
from lidarslam.service.settings import Settings
from lidarslam.service.worker import Worker


def _session(client: TestClient, n: int) -> tuple[str, dict[str, str]]:
    sensor, scans = sim_scans(n, seed=6)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    auth = {"Authorization": f"Bearer {created['token']}"}
    for i, scan in enumerate(scans):
        assert client.post(f"/api/v1/sessions/{created['id']}/frames", json=scan_json(i, scan), headers=auth).is_success
    return created["id"], auth


def test_lagging_checkpoint_of_a_dead_worker_is_written_by_another(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Every frame its own commit and no checkpoint put off for its cost: the checkpoints fall every 5 frames
    # whatever the machine's speed (grouped by time, a slow run could commit 19-23 as one group and checkpoint
    # frame 23; put off by the ~10 % rule on a loaded machine, one could land on 23).
    monkeypatch.setattr(worker_module, "GROUP_S", 0.0)
    monkeypatch.setattr(worker_module, "CHECKPOINT_COST_FACTOR", 0.0)
    n = 24
    ref_settings = Settings(db_url=f"sqlite:///{tmp_path / 'ref.db'}", checkpoint_every=5)
    ref = TestClient(create_app(ref_settings))
    ref_sid, ref_auth = _session(ref, n)
    Worker(ref.app.state.db, ref_settings).run(until_idle=True)
    want = ref.get(f"/api/v1/sessions/{ref_sid}/trajectory.tum", headers=ref_auth).content
    assert len(want.splitlines()) == n

    # The first worker checkpoints every 5 frames and dies (no flush) with frames 20-23 processed, unsaved.
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'crash.db'}", checkpoint_every=5, checkpoint_interval_s=3600.0, lease_s=0.2
    )
    client = TestClient(create_app(settings))
    sid, auth = _session(client, n)
    first = Worker(client.app.state.db, settings)
    while first.step():
        pass
    status = client.get(f"/api/v1/sessions/{sid}", headers=auth).json()
    assert status["frames_processed"] == n and status["checkpoint_seq"] < n - 1
    assert client.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=auth).content != want
    del first  # dies: its unsaved checkpoint is gone with it

    second = Worker(client.app.state.db, replace(settings, checkpoint_interval_s=1.0))
    assert second.step() == 0  # nothing pending, and the lease is not orphaned yet
    deadline = time.monotonic() + 30.0
    while client.get(f"/api/v1/sessions/{sid}", headers=auth).json()["checkpoint_seq"] != n - 1:
        assert time.monotonic() < deadline, "the lagging checkpoint was never written"
        second.step()
        time.sleep(0.05)
    assert second.stats.replayed > 0
    assert client.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=auth).content == want
