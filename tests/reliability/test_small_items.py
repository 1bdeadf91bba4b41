"""The smaller findings of issue 14: JSON ``NaN`` in ``ranges`` was refused as "ranges[0] = -inf" (it is a no-return,
as ``null``); ``skip {"seq": 2147483647}`` left a pending frame that could never be processed. Against a real server.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from reliability_helpers import auth, lidar_session_body, sim_scans, start_server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    tmp = tmp_path_factory.mktemp("small")
    srv = start_server(f"sqlite:///{tmp / 'small.db'}", tmp)
    try:
        yield srv
    finally:
        srv.stop()


def test_json_nan_in_ranges_is_no_return(server: Any) -> None:
    sensor, scans = sim_scans(1)
    ranges = [float(r) if np.isfinite(r) else None for r in scans[0].ranges]
    text = json.dumps({"seq": 0, "stamp": 0.0, "ranges": ranges}).replace("null", "NaN").replace(
        "[" + str(ranges[0]), "[NaN", 1)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        s = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        res = http.post(f"/api/v1/sessions/{s['id']}/frames", content=text,
                        headers={**auth(s["token"]), "Content-Type": "application/json"})  # fmt: skip
    assert res.status_code == 200, res.text[:300]


def test_a_skip_far_ahead_is_refused(server: Any) -> None:
    sensor, _ = sim_scans(1)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        s = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        url, hdr = f"/api/v1/sessions/{s['id']}/skip", auth(s["token"])
        far = http.post(url, json={"seq": 2147483647}, headers=hdr)
        assert far.status_code == 422 and far.json()["field"] == "seq", far.text[:300]
        status = http.get(f"/api/v1/sessions/{s['id']}", headers=hdr).json()
        assert status["frames_pending"] == 0, status
        assert http.post(url, json={"seq": 0}, headers=hdr).status_code == 200  # the next one: a gap to fill


def test_an_unknown_session_answers_as_a_wrong_token(server: Any) -> None:
    """Without the admin token, an unknown id and a wrong token get the same answer (was 404 against 403: whether a
    session exists was told before the token was checked); the admin is told 404."""
    from reliability_helpers import ADMIN

    with httpx.Client(base_url=server.url, timeout=30) as http:
        s = http.post("/api/v1/sessions", json={"kind": "depth"}).json()
        wrong = http.get(f"/api/v1/sessions/{s['id']}", headers=auth("not-its-token"))
        unknown = http.get(f"/api/v1/sessions/{'ab' * 16}", headers=auth("not-its-token"))
        upload = http.post(f"/api/v1/sessions/{'ab' * 16}/frames", content=b"x", headers=auth("not-its-token"))
        admin = http.get(f"/api/v1/sessions/{'ab' * 16}", headers=auth(ADMIN))
    assert wrong.status_code == unknown.status_code == upload.status_code == 403, (
        wrong.text, unknown.text, upload.text)
    assert wrong.json() == unknown.json() == upload.json()
    assert admin.status_code == 404, admin.text
