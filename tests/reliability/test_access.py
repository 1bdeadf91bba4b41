"""Access attacks on the service: missing, wrong, foreign, expired and revoked tokens, path traversal in ids and
names, oversized headers, the admin clear, hashed tokens in the database, and the loopback-only default bind.

Every attack must be refused with a 4xx JSON error (an oversized header line is refused by the HTTP layer
before the app sees it) and must leave the victim session intact.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from reliability_helpers import (
    ADMIN,
    auth,
    binary_headers,
    free_port,
    lidar_session_body,
    scan_binary,
    sim_scans,
    start_server,
)

from lidarslam.service.app import create_app
from lidarslam.service.settings import Settings

OCTET = {"Content-Type": "application/octet-stream"}
ATTACKS: dict[str, int] = {}  # attack -> times refused (read by benchmarks/soak.py through the JSON report)


def note(attack: str) -> None:
    ATTACKS[attack] = ATTACKS.get(attack, 0) + 1


def refused(res: Any, *statuses: int) -> dict[str, Any]:
    assert res.status_code in statuses, (res.status_code, res.text[:300])
    assert res.headers["content-type"].startswith("application/json"), res.headers
    body = res.json()
    assert body["status"] == res.status_code and isinstance(body["error"], str) and body["error"]
    return dict(body)


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "access.db"


@pytest.fixture
def client(db_path: Path) -> TestClient:
    return TestClient(create_app(Settings(db_url=f"sqlite:///{db_path}", admin_token=ADMIN)))


@pytest.fixture
def two_sessions(client: TestClient) -> tuple[dict[str, str], dict[str, str], list[Any]]:
    sensor, scans = sim_scans(3)
    a = client.post("/api/v1/sessions", json=lidar_session_body(sensor, "victim")).json()
    b = client.post("/api/v1/sessions", json=lidar_session_body(sensor, "attacker")).json()
    res = client.post(f"/api/v1/sessions/{a['id']}/frames", content=scan_binary(0, scans[0]),
                      headers=binary_headers(a["token"]))  # fmt: skip
    assert res.status_code == 200
    return a, b, scans


def protected_requests(client: TestClient, sid: str, scans: list[Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """Every operation of the OpenAPI schema on one session (``{sid}`` paths): (method, path, request kwargs).

    Taken from the app's own schema, so an endpoint added later is attacked too."""
    spec = client.get("/openapi.json").json()
    samples = {"integer": 1, "number": 0.0, "string": "x", "array": [], "object": {}, "boolean": False}
    out: list[tuple[str, str, dict[str, Any]]] = []
    for path, methods in spec["paths"].items():
        if "{sid}" not in path:
            continue
        url = path.replace("{sid}", sid)
        for method, op in methods.items():
            kwargs: dict[str, Any] = {}
            schema = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
            if "$ref" in schema:  # a pydantic body: a valid one, so only the token can be what is refused
                schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
            if url.endswith("/frames"):
                kwargs = {"content": scan_binary(1, scans[1]), "headers": OCTET}
            elif schema.get("properties"):
                props = schema["properties"]
                body = {k: samples.get(props[k].get("type", "string"), 1) for k in schema.get("required", [])}
                kwargs = {"content": json.dumps(body).encode(), "headers": {"Content-Type": "application/json"}}
            if url.endswith("/events"):
                url += "?max_s=0.1"
            out.append((method.upper(), url, kwargs))
    assert len(out) >= 12, out
    return out


def _send(client: TestClient, method: str, path: str, kwargs: dict[str, Any], headers: dict[str, str]) -> Any:
    merged = {**kwargs.get("headers", {}), **headers}
    return client.request(method, path, content=kwargs.get("content"), headers=merged)


def _victim_intact(client: TestClient, victim: dict[str, str]) -> None:
    st = client.get(f"/api/v1/sessions/{victim['id']}", headers=auth(victim["token"]))
    assert st.status_code == 200 and st.json()["frames_received"] == 1, st.text


def test_no_wrong_or_foreign_token_is_refused_everywhere(client: TestClient, two_sessions: Any) -> None:
    victim, attacker, scans = two_sessions
    cases = {
        "no token": ({}, (401,)),
        "empty bearer": ({"Authorization": "Bearer "}, (401,)),
        "basic scheme": ({"Authorization": f"Basic {victim['token']}"}, (401,)),
        "token in another header": ({"X-Token": victim["token"]}, (401,)),
        "wrong token": (auth("not-the-token"), (403,)),
        "token with a suffix": (auth(victim["token"] + "x"), (403,)),
        "token prefix": (auth(victim["token"][:-1]), (403,)),
        "another session's token": (auth(attacker["token"]), (403,)),
        "the token's hash": (auth(hashlib.sha256(victim["token"].encode()).hexdigest()), (403,)),
        "a 10 kB token": (auth("x" * 10_000), (403,)),
    }
    for label, (headers, statuses) in cases.items():
        for method, path, kwargs in protected_requests(client, victim["id"], scans):
            refused(_send(client, method, path, kwargs, headers), *statuses)
            note(label)
    # Query-string tokens are not accepted either.
    refused(client.get(f"/api/v1/sessions/{victim['id']}?token={victim['token']}"), 401)
    _victim_intact(client, victim)


def test_revoked_and_expired_tokens_are_refused(client: TestClient, two_sessions: Any) -> None:
    victim, attacker, scans = two_sessions
    # Rotation revokes the old token at once.
    new = client.post(f"/api/v1/sessions/{attacker['id']}/token", headers=auth(attacker["token"])).json()["token"]
    for method, path, kwargs in protected_requests(client, attacker["id"], scans):
        refused(_send(client, method, path, kwargs, auth(attacker["token"])), 403)
    # A deleted session's token opens nothing, and cannot be used to resurrect the session by uploading.
    assert client.delete(f"/api/v1/sessions/{attacker['id']}", headers=auth(new)).status_code == 200
    for method, path, kwargs in protected_requests(client, attacker["id"], scans):
        refused(_send(client, method, path, kwargs, auth(new)), 403)  # as any wrong token: existence is not told
    # Nor another session: the deleted token is foreign to the victim.
    refused(client.get(f"/api/v1/sessions/{victim['id']}", headers=auth(new)), 403)
    sensor, _ = sim_scans(1)
    short = client.post("/api/v1/sessions", json={**lidar_session_body(sensor), "token_ttl_s": 1e-6}).json()
    for method, path, kwargs in protected_requests(client, short["id"], scans):
        refused(_send(client, method, path, kwargs, auth(short["token"])), 403)
    _victim_intact(client, victim)


TRAVERSALS = [
    "..", "../..", "..%2F..%2Fetc%2Fpasswd", "%2e%2e%2f%2e%2e%2fetc", "....//....//etc", "%00", "a%00b",
    "00000000000000000000000000000000%2F..", "0" * 31, "0" * 33, "A" * 32, "g" * 32, "%20" + "0" * 32,
    "0" * 32 + "%0a", "0" * 32 + "/../..", "*", "%25", "' OR '1'='1", "1;DROP TABLE sessions",
]  # fmt: skip


def test_path_traversal_and_malformed_ids_are_refused(client: TestClient, two_sessions: Any, db_path: Path) -> None:
    victim, _attacker, _scans = two_sessions
    for bad in TRAVERSALS:
        for suffix in ("", "/frames", "/map.ply", "/trajectory.tum"):
            res = client.get(f"/api/v1/sessions/{bad}{suffix}", headers=auth(victim["token"]))
            refused(res, 403, 404, 405, 422)  # 403: a well-formed id that is not the token's (or anyone's)
            note("path traversal / malformed id")
        refused(client.delete(f"/api/v1/sessions/{bad}", headers=auth(victim["token"])), 403, 404, 405, 422)
    # Hostile names are stored as text, never used as paths, and do not break listing.
    for name in ("../../etc/passwd", "<script>alert(1)</script>", "\x00\x01", "名前", "'; DROP TABLE sessions; --"):
        res = client.post("/api/v1/sessions", json={"kind": "lidar2d", "beam_count": 10, "angle_min": -1.0,
                                                    "angle_increment": 0.1, "name": name})  # fmt: skip
        assert res.status_code == 201, res.text
    listed = client.get("/api/v1/sessions", headers=auth(ADMIN)).json()["sessions"]
    assert "../../etc/passwd" in {s["name"] for s in listed}
    assert not (db_path.parent / "etc").exists()
    _victim_intact(client, victim)


def test_tokens_are_stored_hashed(client: TestClient, two_sessions: Any, db_path: Path) -> None:
    victim, attacker, _ = two_sessions
    with sqlite3.connect(db_path) as con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        dump = "\n".join(con.iterdump())
        rows = dict(con.execute("SELECT id, token_sha256 FROM sessions").fetchall())
    assert "sessions" in tables
    for s in (victim, attacker):
        assert s["token"] not in dump, "a plaintext token is in the database"
        assert rows[s["id"]] == hashlib.sha256(s["token"].encode()).hexdigest()
    assert ADMIN not in dump


def test_admin_endpoints_need_the_admin_token(client: TestClient, two_sessions: Any, db_path: Path) -> None:
    victim, attacker, _ = two_sessions
    for method in ("GET", "DELETE"):
        refused(client.request(method, "/api/v1/sessions"), 401)
        for token in (victim["token"], attacker["token"], ADMIN + "x", ADMIN[:-1], "admin"):
            refused(client.request(method, "/api/v1/sessions", headers=auth(token)), 403)
            note("admin clear/list without the admin token")
    _victim_intact(client, victim)
    # A server without an admin token has no admin endpoints at all.
    bare = TestClient(create_app(Settings(db_url=f"sqlite:///{db_path}", admin_token=None)))
    refused(bare.delete("/api/v1/sessions", headers=auth(ADMIN)), 403)
    refused(bare.delete("/api/v1/sessions", headers=auth("")), 401, 403)
    _victim_intact(client, victim)
    res = client.delete("/api/v1/sessions", headers=auth(ADMIN))
    assert res.status_code == 200 and res.json() == {"deleted": 2}
    refused(client.get(f"/api/v1/sessions/{victim['id']}", headers=auth(victim["token"])), 403)
    refused(client.get(f"/api/v1/sessions/{victim['id']}", headers=auth(ADMIN)), 404)  # the admin is told


def test_oversized_headers_and_loopback_default_bind(tmp_path: Path) -> None:
    import psutil

    server = start_server(f"sqlite:///{tmp_path / 'live.db'}", tmp_path)
    try:
        listening = {c.laddr.ip for c in psutil.Process(server.proc.pid).net_connections("inet")
                     if c.status == psutil.CONN_LISTEN}  # fmt: skip
        assert listening == {"127.0.0.1"}, listening
        sensor, _ = sim_scans(1)
        created = httpx.post(f"{server.url}/api/v1/sessions", json=lidar_session_body(sensor)).json()
        url = f"{server.url}/api/v1/sessions/{created['id']}"
        for size in (100_000, 1_000_000):
            for headers in ({"Authorization": "Bearer " + "x" * size}, {"X-Padding": "y" * size},
                            {f"X-H{i}": "z" * 1000 for i in range(size // 1000)}):  # fmt: skip
                try:
                    res = httpx.get(url, headers=headers, timeout=10)
                    assert 400 <= res.status_code < 500, (res.status_code, res.text[:200])
                except (httpx.RemoteProtocolError, httpx.ReadError):
                    pass  # the server dropped the connection: refused too
                note("oversized headers")
        st = httpx.get(url, headers=auth(created["token"]), timeout=10)
        assert st.status_code == 200, "the server is unusable after the header attacks"
    finally:
        server.stop()


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.10", "example.com", "127.0.0.1.evil.com"])
def test_binding_beyond_loopback_needs_the_explicit_flag(
    tmp_path: Path, host: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from lidarslam.cli.main import main

    db = tmp_path / "x.db"
    code = main(["serve", "--host", host, "--port", str(free_port()), "--no-worker", "--db", f"sqlite:///{db}"])
    assert code == 1
    assert "--allow-remote" in capsys.readouterr().err
    assert not db.exists(), "the refused server touched its database"
    note("non-loopback bind without --allow-remote")


def test_serve_defaults_to_loopback() -> None:
    import typer.main

    from lidarslam.cli.main import app, load_commands

    load_commands()
    command = typer.main.get_command(app)
    serve = command.commands["serve"]  # type: ignore[attr-defined]
    defaults = {p.name: p.default for p in serve.params}
    assert defaults["host"] == "127.0.0.1" and defaults["allow_remote"] is False


def test_allow_remote_flag_does_bind_beyond_loopback(tmp_path: Path) -> None:
    import psutil

    server = start_server(f"sqlite:///{tmp_path / 'r.db'}", tmp_path, extra=("--host", "0.0.0.0", "--allow-remote"))
    try:
        listening = {c.laddr.ip for c in psutil.Process(server.proc.pid).net_connections("inet")
                     if c.status == psutil.CONN_LISTEN}  # fmt: skip
        assert listening == {"0.0.0.0"}
    finally:
        server.stop()


@pytest.fixture(scope="module", autouse=True)
def _write_attack_counts() -> Any:
    yield
    import json
    import os

    out = os.environ.get("LIDARSLAM_ACCESS_STATS")
    if out:
        Path(out).write_text(json.dumps(ATTACKS, indent=1, sort_keys=True))
