"""Capture archive uploads on PostgreSQL: the chunk offsets, the feeder and a refusal as on SQLite (the tables of
migration 0004 and their conditional updates on the other dialect)."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pg_cluster import PgCluster, pg_bin
from sqlalchemy import func, select
from test_upload_api import HOSTILE, expected, start, stored, wait_state, zip_folder

from conftest import sim_scans
from lidarslam.io.carmen import write_carmen
from lidarslam.service.app import create_app
from lidarslam.service.models import SessionRow, UploadChunkRow
from lidarslam.service.settings import Settings

pytestmark = [
    pytest.mark.postgres,
    pytest.mark.skipif(pg_bin() is None, reason="PostgreSQL binaries not installed (apt-get install postgresql)"),
]


def test_an_upload_resumes_feeds_and_refuses_on_postgres(cluster: PgCluster, tmp_path: Path) -> None:
    url = cluster.create_database("u" + uuid.uuid4().hex[:10])
    _, scans = sim_scans(20)
    folder = tmp_path / "office"
    folder.mkdir()
    write_carmen(folder / "office.clf", scans)
    data = zip_folder(folder, top="office")
    chunk = max(1, len(data) // 3)
    with TestClient(create_app(Settings(db_url=url))) as http:
        uid, auth = start(http, data, "office.zip")
        assert http.put(f"/api/v1/uploads/{uid}?offset=0", content=data[:chunk], headers=auth).status_code == 200
        again = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data[:chunk], headers=auth)
        assert again.status_code == 409 and again.json()["field"] == "offset"
        for offset in range(chunk, len(data), chunk):
            res = http.put(f"/api/v1/uploads/{uid}?offset={offset}", content=data[offset:offset + chunk], headers=auth)
            assert res.status_code == 200, res.text
        done = wait_state(http, uid, auth, "done")
        assert done["format"] == "carmen" and stored(http.app, done["session"]) == expected(folder / "office.clf")
        evil, status, message = HOSTILE["zip-slip"]
        uid, auth = start(http, evil, "evil.zip")
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=evil, headers=auth)
        assert res.status_code == status and message in res.json()["error"]
        with http.app.state.db.read() as s:
            assert s.scalar(select(func.count()).select_from(SessionRow)) == 1  # the good upload's only
            assert s.scalar(select(func.count()).select_from(UploadChunkRow)) == 0
