"""Frame bodies refused from their headers: a frame of a content type its session does not take (``text/plain``,
JSON to a depth session, none at all) was received whole, up to 16 MiB, before its ``415``; an LS2D body longer than
any scan (the header and 100 000 ranges and angles: 800 048 bytes) likewise before its ``413`` / ``422``. Now
:meth:`Access.admit` checks the Content-Type against the session's kind and the Content-Length against the largest
frame of that type before a byte of the body is read; a chunked body is cut as soon as it passes that size.

Against a real server on loopback, with bare sockets that send the head and none (or part) of the body: before, the
server waited for the body (``408`` after 10 s idle), so no answer came within the 5 s asked here.
"""

from __future__ import annotations

import contextlib
import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from reliability_helpers import auth, binary_headers, lidar_session_body, sim_scans, start_server
from test_json_bodies import reply_within
from test_png_ihdr import INTR

from lidarslam.service.codec import ScanUpload

MIB = 2**20
LS2D_MOST = 48 + 8 * 100_000  # header, ranges and angles of max_beams


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    tmp = tmp_path_factory.mktemp("frame-headers")
    srv = start_server(f"sqlite:///{tmp / 'headers.db'}", Path(tmp))
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def sessions(server: Any) -> dict[str, dict[str, str]]:
    sensor, _ = sim_scans(1)
    depth = {"kind": "depth", "width": 256, "height": 192, "intrinsics": INTR}
    with httpx.Client(base_url=server.url, timeout=30) as http:
        return {"lidar2d": http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json(),
                "depth": http.post("/api/v1/sessions", json=depth).json()}  # fmt: skip


def post_head(port: int, session: dict[str, str], content_type: str | None, length_header: str) -> socket.socket:
    """A socket that has sent only the head of a ``POST …/frames``."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    ctype = "" if content_type is None else f"Content-Type: {content_type}\r\n"
    sock.sendall(f"POST /api/v1/sessions/{session['id']}/frames HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer "
                 f"{session['token']}\r\n{ctype}{length_header}\r\n\r\n".encode())  # fmt: skip
    return sock


def answered(reply: bytes) -> tuple[int, dict[str, Any]]:
    """The status and the JSON error body of a raw HTTP reply ((0, {}) when nothing came)."""
    if not reply.startswith(b"HTTP/1.1 "):
        return 0, {}
    head, _, body = reply.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in head.lower(), head
    return int(reply[9:12]), json.loads(body)


@pytest.mark.parametrize(
    ("kind", "content_type", "declared", "status", "field", "message"),
    [
        ("lidar2d", "text/plain", 15 * MIB, 415, "Content-Type", "not 'text/plain'"),
        ("lidar2d", "image/png", 8 * MIB, 415, "Content-Type", "not 'image/png'"),
        ("lidar2d", None, 4 * MIB, 415, "Content-Type", "not 'none'"),
        ("depth", "application/json", 1 * MIB, 415, "Content-Type", "not 'application/json'"),
        ("depth", "text/plain; charset=utf-8", 15 * MIB, 415, "Content-Type", "not 'text/plain'"),
        ("lidar2d", "application/octet-stream", 10 * MIB, 413, "body",
         f"lidar2d frame body as application/octet-stream of {10 * MIB} bytes exceeds the limit of {LS2D_MOST}"),
        ("lidar2d", "application/octet-stream", LS2D_MOST + 1, 413, "body", f"the limit of {LS2D_MOST} bytes"),
    ],
)  # fmt: skip
def test_a_frame_its_session_cannot_take_is_refused_from_its_headers(
    server: Any, sessions: dict[str, dict[str, str]], kind: str, content_type: str | None, declared: int,
    status: int, field: str, message: str,
) -> None:  # fmt: skip
    sock = post_head(server.port, sessions[kind], content_type, f"Content-Length: {declared}")
    try:
        t0 = time.monotonic()
        code, error = answered(reply_within(sock, 5.0))
        took_s = time.monotonic() - t0
    finally:
        sock.close()
    assert code == status, f"no answer within 5 s without the body (the server waited for it): {code} {error}"
    assert error["status"] == status and error["field"] == field and message in error["error"], error
    assert took_s < 5.0


def test_a_chunked_ls2d_body_is_cut_past_the_largest_scan(server: Any, sessions: dict[str, dict[str, str]]) -> None:
    """Without a Content-Length, an LS2D body is refused once it passes 800 048 bytes (before: read up to 16 MiB)."""
    sock = post_head(server.port, sessions["lidar2d"], "application/octet-stream", "Transfer-Encoding: chunked")
    chunk = bytes(256 * 1024)
    try:
        with contextlib.suppress(OSError):  # refused and closed part-way: the rest is not read
            for _ in range(8):  # 2 MiB: past the largest scan, far within the 16 MiB of any body
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
        code, error = answered(reply_within(sock, 5.0))
    finally:
        sock.close()
    assert code == 413 and error["field"] == "body", (code, error)
    assert f"lidar2d frame body as application/octet-stream exceeds the limit of {LS2D_MOST}" in error["error"]


def test_frames_of_the_largest_size_and_every_accepted_type_still_pass(
    server: Any, sessions: dict[str, dict[str, str]]
) -> None:
    """The limits are those of the largest valid frame: 100 000 beams with their angles in LS2D (exactly 800 048
    bytes) is stored; so is a JSON scan with a charset parameter, and a depth frame as LSDP binary."""
    from lidarslam.service.codec import DepthUpload

    n = 100_000
    with httpx.Client(base_url=server.url, timeout=60) as http:
        wide = http.post("/api/v1/sessions", json={"kind": "lidar2d", "range_max": 40.0}).json()
        angles = np.linspace(-np.pi, np.pi, n, endpoint=False, dtype=np.float32)
        body = ScanUpload(0, 0.0, np.full(n, 1.5, np.float32), angles, (0.0, 0.0, 0.0)).encode()
        assert len(body) == LS2D_MOST
        res = http.post(f"/api/v1/sessions/{wide['id']}/frames", content=body, headers=binary_headers(wide["token"]))
        assert res.status_code == 200, res.text[:300]
        lidar = sessions["lidar2d"]
        scan = json.dumps({"seq": 0, "stamp": 0.0, "ranges": [1.0] * len(sim_scans(1)[0].angles)})
        as_json = {**auth(lidar["token"]), "Content-Type": "application/json; charset=utf-8"}
        res = http.post(f"/api/v1/sessions/{lidar['id']}/frames", content=scan, headers=as_json)
        assert res.status_code == 200, res.text[:300]
        depth = sessions["depth"]
        frame = DepthUpload(0, 0.0, np.full((192, 256), 1.5, np.float32), 1.0, None, None, None).encode()
        res = http.post(f"/api/v1/sessions/{depth['id']}/frames", content=frame,
                        headers={**auth(depth["token"]), "Content-Type": "application/x-lidarslam-depth"})  # fmt: skip
        assert res.status_code == 200, res.text[:300]
