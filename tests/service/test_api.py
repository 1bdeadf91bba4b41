"""The HTTP API through Starlette's TestClient on a temporary SQLite database: sessions, uploads, exactly-once,
out-of-order processing, authentication, 4xx JSON errors and limits."""

from __future__ import annotations

import io
import json
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from conftest import lidar_session_body, scan_json, sim_scans
from lidarslam.service.app import create_app
from lidarslam.service.codec import DEPTH_HEADER, DepthUpload, ScanUpload
from lidarslam.service.settings import Limits, Settings
from lidarslam.service.worker import Worker


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def assert_json_error(res: Any, status: int, text: str = "") -> dict[str, Any]:
    assert res.status_code == status, res.text
    assert res.headers["content-type"].startswith("application/json")
    body = res.json()
    assert body["status"] == status and isinstance(body["error"], str) and body["error"]
    assert text.lower() in body["error"].lower(), body["error"]
    return dict(body)


@pytest.fixture
def client(settings: Settings) -> TestClient:
    return TestClient(create_app(settings))


@pytest.fixture
def session(client: TestClient) -> tuple[str, str, Any, list[Any]]:
    sensor, scans = sim_scans(12)
    res = client.post("/api/v1/sessions", json=lidar_session_body(sensor))
    assert res.status_code == 201
    body = res.json()
    assert set(body) == {"id", "token", "kind"}
    return body["id"], body["token"], sensor, scans


def test_health_and_openapi(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["status"] == "ready"
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/api/v1/sessions",
        "/api/v1/sessions/{sid}/frames",
        "/api/v1/sessions/{sid}/map.ply",
        "/api/v1/sessions/{sid}/events",
        "/api/v1/sessions/{sid}/trajectory.tum",
    ):
        assert path in paths


def test_upload_process_and_download(
    client: TestClient, session: tuple[str, str, Any, list[Any]], settings: Settings
) -> None:
    sid, token, _sensor, scans = session
    for i, scan in enumerate(scans[:6]):  # JSON uploads
        res = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=auth(token))
        assert res.status_code == 200 and res.json()["seq"] == i
    for i, scan in enumerate(scans[6:], start=6):  # binary uploads
        odom = tuple(scan.odom.as_vector())
        body = ScanUpload(i, scan.stamp, scan.ranges.astype(np.float32), None, odom).encode()
        res = client.post(
            f"/api/v1/sessions/{sid}/frames",
            content=body,
            headers={**auth(token), "Content-Type": "application/octet-stream"},
        )
        assert res.status_code == 200, res.text
    Worker(client.app.state.db, settings).run(until_idle=True)
    st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert st["frames_received"] == st["frames_processed"] == len(scans)
    assert (
        st["errors"] == 0 and st["checkpoint_seq"] == len(scans) - 1 and st["pose"]["seq"] == len(scans) - 1
    )
    tum = client.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=auth(token)).text.strip().splitlines()
    assert len(tum) == len(scans)
    ply = client.get(f"/api/v1/sessions/{sid}/map.ply", headers=auth(token)).content
    assert ply.startswith(b"ply\n") and b"element vertex" in ply
    pgm = client.get(f"/api/v1/sessions/{sid}/map.pgm", headers=auth(token)).content
    assert pgm.startswith(b"P5")
    png = client.get(f"/api/v1/sessions/{sid}/map.png", headers=auth(token)).content
    img = np.asarray(Image.open(io.BytesIO(png)))
    assert (img == 0).sum() > 50 and (img == 254).sum() > 500  # walls and free space
    yaml = client.get(f"/api/v1/sessions/{sid}/map.yaml", headers=auth(token)).text
    assert "resolution:" in yaml and "origin:" in yaml
    assert_json_error(client.get(f"/api/v1/sessions/{sid}/mesh.ply", headers=auth(token)), 404, "depth")
    poses = client.get(f"/api/v1/sessions/{sid}/poses?after=5", headers=auth(token)).json()["poses"]
    assert [p["seq"] for p in poses] == list(range(6, len(scans)))


def test_exactly_once_and_out_of_order(
    client: TestClient, session: tuple[str, str, Any, list[Any]], settings: Settings
) -> None:
    sid, token, _sensor, scans = session
    order = [2, 0, 3, 1, 0, 2]  # out of order, with re-sends
    acks: dict[int, Any] = {}
    for seq in order:
        res = client.post(
            f"/api/v1/sessions/{sid}/frames", json=scan_json(seq, scans[seq]), headers=auth(token)
        )
        assert res.status_code == 200
        if seq in acks:
            assert res.json() == acks[seq] and res.headers["x-duplicate"] == "1"
        acks[seq] = res.json()
    other = scan_json(1, scans[5])
    assert_json_error(
        client.post(f"/api/v1/sessions/{sid}/frames", json=other, headers=auth(token)), 409, "seq 1"
    )
    # Seq 4 missing: the worker processes 0..3 and waits for it.
    client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(5, scans[5]), headers=auth(token))
    worker = Worker(client.app.state.db, settings)
    worker.run(until_idle=True)
    st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert st["frames_received"] == 5 and st["frames_processed"] == 4 and st["waiting_for_seq"] == 4
    client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(4, scans[4]), headers=auth(token))
    worker.run(until_idle=True)
    st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert st["frames_processed"] == 6 and st["waiting_for_seq"] is None
    poses = client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"]
    assert [p["seq"] for p in poses] == list(range(6))
    # A frame lost for good: the client declares it skipped and the worker goes on past the gap.
    client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(7, scans[7]), headers=auth(token))
    worker.run(until_idle=True)
    assert client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()["waiting_for_seq"] == 6
    assert (
        client.post(f"/api/v1/sessions/{sid}/skip", json={"seq": 6}, headers=auth(token)).status_code == 200
    )
    worker.run(until_idle=True)
    st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert st["frames_processed"] == 8 and st["errors"] == 1 and "skipped" in st["last_error"]
    late = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(6, scans[6]), headers=auth(token))
    assert_json_error(late, 409, "seq 6")


def test_auth(client: TestClient, session: tuple[str, str, Any, list[Any]]) -> None:
    sid, token, sensor, scans = session
    other = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    url = f"/api/v1/sessions/{sid}"
    assert_json_error(client.get(url), 401, "authorization")
    assert_json_error(client.get(url, headers=auth("wrong")), 403)
    assert_json_error(client.get(url, headers=auth(other["token"])), 403)
    assert_json_error(client.get(url, headers={"Authorization": f"Basic {token}"}), 401)
    assert_json_error(
        client.post(f"{url}/frames", json=scan_json(0, scans[0]), headers=auth(other["token"])), 403
    )
    assert_json_error(client.delete(url, headers=auth(other["token"])), 403)
    assert_json_error(client.get(f"{url}/map.ply", headers=auth(other["token"])), 403)
    assert_json_error(client.get("/api/v1/sessions/..%2F..%2Fetc", headers=auth(token)), 404)
    # Admin: listing and clearing need the admin token; the session token is not enough.
    assert_json_error(client.get("/api/v1/sessions", headers=auth(token)), 403)
    assert_json_error(client.delete("/api/v1/sessions", headers=auth(token)), 403)
    listed = client.get("/api/v1/sessions", headers=auth("admin-secret")).json()["sessions"]
    assert {s["id"] for s in listed} == {sid, other["id"]}
    # Token rotation revokes the old token; tokens are stored hashed.
    new = client.post(f"{url}/token", headers=auth(token)).json()["token"]
    assert_json_error(client.get(url, headers=auth(token)), 403)
    assert client.get(url, headers=auth(new)).status_code == 200
    from lidarslam.service.models import SessionRow

    with client.app.state.db.read() as s:
        stored = [r.token_sha256 for r in s.query(SessionRow).all()]
    assert new not in stored and all(len(h) == 64 for h in stored)
    assert client.delete(url, headers=auth(new)).json() == {"deleted": sid}
    assert_json_error(client.get(url, headers=auth(new)), 403)  # as a wrong token: existence is not told
    assert_json_error(client.get(url, headers=auth("admin-secret")), 404)
    assert client.delete("/api/v1/sessions", headers=auth("admin-secret")).json() == {"deleted": 1}


def test_expired_token(client: TestClient) -> None:
    body = {
        "kind": "lidar2d",
        "angle_min": -1.0,
        "angle_increment": 0.01,
        "beam_count": 200,
        "token_ttl_s": 1e-6,
    }
    created = client.post("/api/v1/sessions", json=body).json()
    assert_json_error(
        client.get(f"/api/v1/sessions/{created['id']}", headers=auth(created["token"])), 403, "expired"
    )


def test_bad_requests_are_4xx_json(client: TestClient, session: tuple[str, str, Any, list[Any]]) -> None:
    sid, token, _sensor, scans = session
    url = f"/api/v1/sessions/{sid}/frames"
    good = scan_json(0, scans[0])
    cases: list[tuple[dict[str, Any], int, str]] = [
        ({"content": b"{not json", "headers": {"Content-Type": "application/json"}}, 400, "json"),
        ({"json": {**good, "seq": -1}}, 422, "seq"),
        ({"json": {**good, "seq": 2**40}}, 422, "seq"),
        ({"json": {**good, "seq": "7"}}, 422, "seq"),
        ({"json": {**good, "stamp": "now"}}, 422, "stamp"),
        ({"json": {**good, "ranges": good["ranges"][:-1]}}, 422, "beams"),
        ({"json": {**good, "ranges": [-1.0] * len(good["ranges"])}}, 422, "negative"),
        ({"json": {**good, "ranges": [1e9] * len(good["ranges"])}}, 422, "beyond"),
        ({"json": {**good, "ranges": ["x"] * len(good["ranges"])}}, 422, "ranges"),
        ({"json": {**good, "odom": [1, 2]}}, 422, "odom"),
        ({"json": {**good, "extra": 1}}, 422, "unknown"),
        ({"json": [1, 2, 3]}, 422, "object"),
        (
            {"content": b"LS2D" + b"\0" * 10, "headers": {"Content-Type": "application/octet-stream"}},
            400,
            "header",
        ),
        ({"content": b"x" * 100, "headers": {"Content-Type": "application/octet-stream"}}, 400, "LS2D"),
        ({"content": b"hello", "headers": {"Content-Type": "text/plain"}}, 415, "application/json"),
        ({"content": b"[" * 100_000, "headers": {"Content-Type": "application/json"}}, 400, "json"),
        ({"json": good, "headers": {"X-Big": "a" * 20_000}}, 431, "headers"),
    ]
    for kwargs, status, text in cases:
        assert_json_error(
            client.post(url, headers={**auth(token), **kwargs.pop("headers", {})}, **kwargs), status, text
        )
    bad_sessions = [
        {"kind": "lidar3d"},
        {"kind": "lidar2d", "angle_min": 0.0, "angle_increment": 0.01, "beam_count": 0},
        {"kind": "lidar2d", "range_min": 5.0, "range_max": 1.0},
        {"kind": "depth", "width": 10, "height": 10, "intrinsics": {"fx": 5, "fy": 5, "cx": 50, "cy": 5}},
        {"kind": "lidar2d", "config": {"no_such_section": {}}},
    ]
    for body in bad_sessions:
        res = client.post("/api/v1/sessions", json=body)
        assert_json_error(res, 422)
    assert_json_error(client.get("/api/v1/nothing"), 404)


def png16(depth_mm: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(depth_mm.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def test_depth_uploads_and_image_limits(settings: Settings) -> None:
    client = TestClient(
        create_app(replace(settings, limits=Limits(max_image_pixels=100_000, max_body_bytes=2_000_000)))
    )
    intr = {"fx": 200.0, "fy": 200.0, "cx": 128.0, "cy": 96.0}
    created = client.post(
        "/api/v1/sessions", json={"kind": "depth", "width": 256, "height": 192, "intrinsics": intr}
    ).json()
    sid, token = created["id"], created["token"]
    url = f"/api/v1/sessions/{sid}/frames"
    depth = np.full((192, 256), 1500, dtype=np.uint16)
    meta = json.dumps({"seq": 0, "stamp": 0.0, "depth_scale": 0.001})
    res = client.post(
        url,
        headers=auth(token),
        files={
            "meta": (None, meta),
            "depth": ("d.png", png16(depth), "image/png"),
            "confidence": ("c.png", png16(depth)[:0], "image/png"),
        },
    )
    assert res.status_code == 200, res.text
    again = client.post(
        url, headers=auth(token), files={"meta": (None, meta), "depth": ("d.png", png16(depth), "image/png")}
    )
    assert again.json() == res.json()
    frame = DepthUpload(1, 0.1, np.full((192, 256), 1.5, np.float32), 1.0, None, None, None).encode()
    res = client.post(
        url, content=frame, headers={**auth(token), "Content-Type": "application/x-lidarslam-depth"}
    )
    assert res.status_code == 200, res.text
    # A PNG whose header claims 10 000 x 10 000 pixels is refused before decoding (no decompression bomb).
    bomb = bytearray(png16(depth))
    bomb[16:24] = struct.pack(">II", 10_000, 10_000)
    import zlib

    bomb[29:33] = struct.pack(">I", zlib.crc32(bytes(bomb[12:29])) & 0xFFFFFFFF)
    res = client.post(
        url,
        headers=auth(token),
        files={
            "meta": (None, meta.replace('"seq": 0', '"seq": 2')),
            "depth": ("d.png", bytes(bomb), "image/png"),
        },
    )
    assert_json_error(res, 413, "10000x10000")
    big = DEPTH_HEADER.pack(b"LSDP", 1, 0, 3, 1000, 1000, 0.0, 1.0, 0, 0, 0, 0, *[0.0] * 16)
    assert_json_error(
        client.post(
            url, content=big, headers={**auth(token), "Content-Type": "application/x-lidarslam-depth"}
        ),
        413,
        "pixels",
    )
    wrong_size = DepthUpload(4, 0.2, np.ones((100, 100), np.float32), 1.0, None, None, None).encode()
    assert_json_error(
        client.post(
            url, content=wrong_size, headers={**auth(token), "Content-Type": "application/x-lidarslam-depth"}
        ),
        422,
        "256x192",
    )
    nan_pose = DepthUpload(
        5, 0.2, np.ones((192, 256), np.float32), 1.0, None, None, np.full((4, 4), np.nan)
    ).encode()
    assert_json_error(
        client.post(
            url, content=nan_pose, headers={**auth(token), "Content-Type": "application/x-lidarslam-depth"}
        ),
        422,
        "pose",
    )
    rgb = io.BytesIO()
    Image.new("RGB", (256, 192)).save(rgb, format="PNG")
    res = client.post(
        url,
        headers=auth(token),
        files={
            "meta": (None, meta.replace('"seq": 0', '"seq": 6')),
            "depth": ("d.png", rgb.getvalue(), "image/png"),
        },
    )
    assert_json_error(res, 415, "16-bit")
    assert_json_error(
        client.post(
            url,
            content=b"x" * 2_000_001,
            headers={**auth(token), "Content-Type": "application/x-lidarslam-depth"},
        ),
        413,
        "limit",
    )
    st = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert st["frames_received"] == 2


def test_rate_limit(settings: Settings) -> None:
    client = TestClient(create_app(replace(settings, limits=Limits(upload_rate_per_s=1.0, upload_burst=3))))
    sensor, scans = sim_scans(5)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    codes = [
        client.post(
            f"/api/v1/sessions/{created['id']}/frames", json=scan_json(i, s), headers=auth(created["token"])
        ).status_code
        for i, s in enumerate(scans)
    ]
    assert codes[:3] == [200, 200, 200] and 429 in codes[3:]
    res = client.post(
        f"/api/v1/sessions/{created['id']}/frames",
        json=scan_json(4, scans[4]),
        headers=auth(created["token"]),
    )
    assert_json_error(res, 429, "rate")
    assert "retry-after" in res.headers


def test_database_unreachable_gives_503(settings: Settings) -> None:
    client = TestClient(create_app(settings))
    sensor, scans = sim_scans(2)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    client.app.state.db.engine.dispose()
    client.app.state.db.read_engine.dispose()
    # Point the engines at a database that cannot be opened: nothing may be acknowledged.
    from sqlalchemy import create_engine

    bad = create_engine("sqlite:////nonexistent-dir/x.db")
    client.app.state.db.sessions.configure(bind=bad)
    client.app.state.db.read_sessions.configure(bind=bad)
    client.app.state.db.engine = bad
    res = client.post(
        f"/api/v1/sessions/{created['id']}/frames",
        json=scan_json(0, scans[0]),
        headers=auth(created["token"]),
    )
    assert_json_error(res, 503, "database")
    assert res.headers["retry-after"]
    assert_json_error(client.get("/readyz"), 503)


def test_event_stream(
    client: TestClient, session: tuple[str, str, Any, list[Any]], settings: Settings
) -> None:
    sid, token, _sensor, scans = session
    for i, scan in enumerate(scans[:4]):
        client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=auth(token))
    Worker(client.app.state.db, settings).run(until_idle=True)
    events: list[tuple[str, Any]] = []
    with client.stream("GET", f"/api/v1/sessions/{sid}/events?after=0&max_s=0.5", headers=auth(token)) as res:
        assert res.status_code == 200 and res.headers["content-type"].startswith("text/event-stream")
        kind = None
        for line in res.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                events.append((kind, json.loads(line[6:])))
    assert events[0][0] == "status" and events[0][1]["frames_processed"] == 4
    assert [e[1]["seq"] for e in events if e[0] == "pose"] == [1, 2, 3]  # after=0
    assert all(len(e[1]["pose"]) == 16 for e in events if e[0] == "pose")
    assert ("map", {"checkpoint_seq": 3}) in events
    assert_json_error(client.get(f"/api/v1/sessions/{sid}/events"), 401)


def test_unrenderable_map_config_is_refused_at_creation(client: TestClient) -> None:
    """A config that could not be rendered (grid cells of 0 m) is refused when the session is created, naming the
    field (issue 14: the config bounds), instead of a 409 at the first download."""
    sensor, _ = sim_scans(1)
    body = {**lidar_session_body(sensor), "config": {"grid": {"resolution_m": 0}}}
    res = client.post("/api/v1/sessions", json=body)
    assert assert_json_error(res, 422, "config.grid.resolution_m")["field"] == "config.grid.resolution_m"
