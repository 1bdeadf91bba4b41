"""Hostile uploads: wrong shapes, NaN/inf, negative and absurd ranges, a real 10 000 x 10 000 PNG, decompression
bombs, bodies beyond the limit (declared and streamed), wrong content types, sequence numbers out of range.

Each is refused with a 4xx JSON error, nothing is stored for it, the server's memory stays bounded (RSS of the
server process, measured with psutil), and a second session uploading at the same time is not affected.
"""

from __future__ import annotations

import io
import json
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from reliability_helpers import (
    ADMIN,
    auth,
    binary_headers,
    lidar_session_body,
    rss_mb,
    scan_binary,
    sim_scans,
    start_server,
)

from lidarslam.service.app import create_app
from lidarslam.service.codec import DEPTH_HEADER, SCAN_HEADER, DepthUpload, ScanUpload
from lidarslam.service.settings import Settings
from lidarslam.service.worker import Worker

INTR = {"fx": 200.0, "fy": 200.0, "cx": 128.0, "cy": 96.0}
W, H = 256, 192
REFUSED: dict[str, int] = {}


def refused(res: Any, label: str, *statuses: int) -> None:
    assert 400 <= res.status_code < 500, (label, res.status_code, res.text[:300])
    if statuses:
        assert res.status_code in statuses, (label, res.status_code, res.text[:300])
    assert res.headers["content-type"].startswith("application/json"), (label, res.headers)
    body = res.json()
    assert body["status"] == res.status_code and body["error"], (label, body)
    REFUSED[label] = REFUSED.get(label, 0) + 1


def png_bytes(array: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array, mode=mode).save(buf, format="PNG") if mode else Image.fromarray(array).save(buf, "PNG")
    return buf.getvalue()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def huge_png(width: int, height: int, bit_depth: int = 16) -> bytes:
    """A genuine, fully decodable greyscale PNG of zeros (compressed row by row: small on the wire)."""
    row = b"\0" * (1 + width * bit_depth // 8)
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def lying_png(width: int, height: int) -> bytes:
    """A bomb: IHDR claims width x height, the data is a few bytes."""
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(b"\0" * 100))
        + _chunk(b"IEND", b"")
    )


def raw_post(port: int, path: str, token: str, declared: int, body: bytes) -> tuple[int, bytes]:
    """A POST over a bare socket that declares ``declared`` bytes and sends ``body``: (status, response)."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {token}\r\n"
                f"Content-Type: application/x-lidarslam-depth\r\nContent-Length: {declared}\r\n\r\n")  # fmt: skip
        sock.sendall(head.encode() + body)
        reply = b""
        while b"\r\n\r\n" not in reply or len(reply) < reply.index(b"\r\n\r\n") + 10:
            data = sock.recv(65536)
            if not data:
                break
            reply += data
    return int(reply.split(b" ", 2)[1]), reply


@pytest.fixture
def client(tmp_path: Path) -> TestClient:
    return TestClient(create_app(Settings(db_url=f"sqlite:///{tmp_path / 'h.db'}", admin_token=ADMIN)))


def _status(client: Any, sid: str, token: str) -> dict[str, Any]:
    res = client.get(f"/api/v1/sessions/{sid}", headers=auth(token))
    assert res.status_code == 200
    return dict(res.json())


def scan_cases(good: dict[str, Any], n: int) -> Iterator[tuple[str, dict[str, Any]]]:
    """(label, request kwargs) of hostile 2D uploads."""
    j = "application/json"

    def raw(text: str) -> dict[str, Any]:
        return {"content": text.encode(), "headers": {"Content-Type": j}}

    ranges = json.dumps(good["ranges"])
    yield "too few ranges", {"json": {**good, "ranges": good["ranges"][:-1]}}
    yield "too many ranges", {"json": {**good, "ranges": good["ranges"] + [1.0]}}
    yield "empty ranges", {"json": {**good, "ranges": []}}
    yield "ranges as a 2D list", {"json": {**good, "ranges": [[1.0, 2.0]] * n}}
    yield "ranges as an object", {"json": {**good, "ranges": {"a": 1}}}
    yield "ranges as a string", {"json": {**good, "ranges": "1,2,3"}}
    yield "angles of another length", {"json": {**good, "angles": [0.0] * (n - 1)}}
    yield "angles beyond 4 pi", {"json": {**good, "angles": [100.0] * n}}
    yield "NaN angles", raw(f'{{"seq": 0, "stamp": 0, "ranges": {ranges}, "angles": [{",".join(["NaN"] * n)}]}}')
    yield "NaN stamp", raw(f'{{"seq": 0, "stamp": NaN, "ranges": {ranges}}}')
    yield "infinite stamp", raw(f'{{"seq": 0, "stamp": Infinity, "ranges": {ranges}}}')
    yield "stamp 1e400", raw(f'{{"seq": 0, "stamp": 1e400, "ranges": {ranges}}}')
    yield "-inf ranges", raw(f'{{"seq": 0, "stamp": 0, "ranges": [{",".join(["-Infinity"] * n)}]}}')
    yield "negative ranges", {"json": {**good, "ranges": [-0.5] * n}}
    yield "absurd ranges", {"json": {**good, "ranges": [1e12] * n}}
    yield "huge integer ranges", raw(f'{{"seq": 0, "stamp": 0, "ranges": [{",".join(["-1" + "0" * 400] * n)}]}}')
    yield "NaN odometry", raw(f'{{"seq": 0, "stamp": 0, "ranges": {ranges}, "odom": [NaN, 0, 0]}}')
    yield "odometry of 2 values", {"json": {**good, "odom": [0, 0]}}
    yield "boolean ranges", {"json": {**good, "ranges": [True] * n}}
    for seq in (-1, 2**31, 2**63, 10**30, 1.5, "1", True, None, [0]):
        yield f"seq {seq!r}", {"json": {**good, "seq": seq}}
    yield "seq with 5000 digits", raw(f'{{"seq": {"9" * 5000}, "stamp": 0, "ranges": {ranges}}}')
    yield "no seq", {"json": {k: v for k, v in good.items() if k != "seq"}}
    yield "unknown field", {"json": {**good, "__proto__": 1}}
    yield "deeply nested JSON", raw("[" * 100_000 + "]" * 100_000)
    yield "deeply nested ranges", raw(f'{{"seq": 0, "stamp": 0, "ranges": {"[" * 50_000}{"]" * 50_000}}}')
    yield "not JSON", raw("{seq: 0")
    yield "invalid UTF-8", {"content": b'{"seq": "\xff\xfe"}', "headers": {"Content-Type": j}}
    yield "a JSON string", raw('"hello"')
    yield "text/plain", {"content": b"seq=0", "headers": {"Content-Type": "text/plain"}}
    yield "no content type", {"content": json.dumps(good).encode(), "headers": {"Content-Type": ""}}
    yield "image/png to a lidar session", {"content": png_bytes(np.zeros((4, 4), np.uint16)),
                                           "headers": {"Content-Type": "image/png"}}  # fmt: skip
    yield "multipart to a lidar session", {"files": {"meta": (None, "{}"), "depth": ("d", b"x")}}
    yield "form-encoded", {"data": {"seq": "0"}}
    head = SCAN_HEADER.pack(b"LS2D", 1, 0, 0, n, 0.0, 0.0, 0.0, 0.0)
    body = np.ones(n, "<f4").tobytes()
    octet = {"Content-Type": "application/octet-stream"}
    yield "binary: truncated", {"content": (head + body)[:-3], "headers": octet}
    yield "binary: trailing bytes", {"content": head + body + b"\0" * 4, "headers": octet}
    yield "binary: wrong magic", {"content": b"LS3D" + (head + body)[4:], "headers": octet}
    yield "binary: version 2", {"content": SCAN_HEADER.pack(b"LS2D", 2, 0, 0, n, 0.0, 0, 0, 0) + body, "headers": octet}
    yield (
        "binary: unknown flags",
        {"content": SCAN_HEADER.pack(b"LS2D", 1, 8, 0, n, 0.0, 0, 0, 0) + body, "headers": octet},
    )
    yield "binary: n = 0", {"content": SCAN_HEADER.pack(b"LS2D", 1, 0, 0, 0, 0.0, 0, 0, 0), "headers": octet}
    yield "binary: n = 2**32-1", {"content": SCAN_HEADER.pack(b"LS2D", 1, 0, 0, 2**32 - 1, 0.0, 0, 0, 0) + body,
                                  "headers": octet}  # fmt: skip
    yield "binary: seq 2**32-1", {"content": SCAN_HEADER.pack(b"LS2D", 1, 0, 2**32 - 1, n, 0.0, 0, 0, 0) + body,
                                  "headers": octet}  # fmt: skip
    yield (
        "binary: NaN stamp",
        {"content": SCAN_HEADER.pack(b"LS2D", 1, 0, 0, n, np.nan, 0, 0, 0) + body, "headers": octet},
    )
    yield "binary: inf odometry", {"content": SCAN_HEADER.pack(b"LS2D", 1, 1, 0, n, 0.0, np.inf, 0, 0) + body,
                                   "headers": octet}  # fmt: skip
    yield "binary: negative ranges", {"content": head + np.full(n, -3.0, "<f4").tobytes(), "headers": octet}
    yield "binary: -inf ranges", {"content": head + np.full(n, -np.inf, "<f4").tobytes(), "headers": octet}
    yield "binary: NaN angles", {"content": SCAN_HEADER.pack(b"LS2D", 1, 2, 0, n, 0.0, 0, 0, 0) + body
                                 + np.full(n, np.nan, "<f4").tobytes(), "headers": octet}  # fmt: skip
    yield "binary: empty body", {"content": b"", "headers": octet}


def test_hostile_scans_are_refused_and_nothing_is_stored(client: TestClient) -> None:
    sensor, scans = sim_scans(2)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    sid, token = created["id"], created["token"]
    n = sensor.beam_count if hasattr(sensor, "beam_count") else len(sensor.angles)
    good = {"seq": 0, "stamp": 0.0, "ranges": [float(v) if np.isfinite(v) else None for v in scans[0].ranges]}
    count = 0
    for label, kwargs in scan_cases(good, n):
        headers = {**auth(token), **kwargs.pop("headers", {})}
        if headers.get("Content-Type") == "":
            del headers["Content-Type"]
        refused(client.post(f"/api/v1/sessions/{sid}/frames", headers=headers, **kwargs), label)
        count += 1
    assert count > 50
    st = _status(client, sid, token)
    assert st["frames_received"] == 0, "a refused upload was stored"
    ok = client.post(f"/api/v1/sessions/{sid}/frames", content=scan_binary(0, scans[0]), headers=binary_headers(token))
    assert ok.status_code == 200, ok.text


def depth_cases(depth_mm: np.ndarray) -> Iterator[tuple[str, dict[str, Any]]]:
    meta = {"seq": 0, "stamp": 0.0, "depth_scale": 0.001}
    png = png_bytes(depth_mm)

    def multipart(
        m: dict[str, Any] | str, depth: bytes, ctype: str = "image/png", conf: bytes | None = None
    ) -> dict[str, Any]:
        files: dict[str, Any] = {
            "meta": (None, m if isinstance(m, str) else json.dumps(m)),
            "depth": ("d", depth, ctype),
        }
        if conf is not None:
            files["confidence"] = ("c", conf, "application/octet-stream")
        return {"files": files}

    yield "PNG of another size", multipart(meta, png_bytes(depth_mm[:100, :100]))
    yield "8-bit PNG", multipart(meta, png_bytes((depth_mm // 256).astype(np.uint8)))
    yield "RGB PNG", multipart(meta, png_bytes(np.zeros((H, W, 3), np.uint8)))
    yield "PNG with a broken header CRC", multipart(meta, png[:29] + b"\0\0\0\0" + png[33:])
    yield "truncated PNG", multipart(meta, png[: len(png) // 2])
    yield "PNG with corrupt data", multipart(meta, png[:40] + bytes(200) + png[240:])
    yield "bomb PNG 50000x50000", multipart(meta, lying_png(50_000, 50_000))
    yield "bomb PNG 1x4e9", multipart(meta, lying_png(1, 4_000_000_000))
    yield "depth_scale 0", multipart({**meta, "depth_scale": 0}, png)
    yield "depth_scale -1", multipart({**meta, "depth_scale": -1}, png)
    yield "depth_scale 1e9", multipart({**meta, "depth_scale": 1e9}, png)
    yield "NaN pose", multipart('{"seq": 0, "stamp": 0, "pose": [NaN' + ", 0" * 15 + "]}", png)
    yield "pose of 15 numbers", multipart({**meta, "pose": [0.0] * 15}, png)
    yield "intrinsics outside the image", multipart({**meta, "intrinsics": {**INTR, "cx": 1e6}}, png)
    yield "negative focal length", multipart({**meta, "intrinsics": {**INTR, "fx": -1}}, png)
    yield "confidence of another size", multipart(meta, png, conf=b"\2" * 10)
    yield "meta not JSON", multipart("{seq", png)
    yield "meta nested 100000 deep", multipart("[" * 100_000 + "]" * 100_000, png)
    yield "meta with unknown fields", multipart({**meta, "evil": 1}, png)
    yield "seq -1", multipart({**meta, "seq": -1}, png)
    yield "seq 2**31", multipart({**meta, "seq": 2**31}, png)
    yield "raw float32 without size", multipart(meta, np.ones(W * H, "<f4").tobytes(), "application/octet-stream")
    yield (
        "raw float32 of the wrong length",
        multipart({**meta, "width": W, "height": H}, b"\0" * 100, "application/octet-stream"),
    )
    neg = np.full(W * H, -1.0, "<f4").tobytes()
    yield "negative float depth", multipart({**meta, "width": W, "height": H}, neg, "application/octet-stream")
    yield "text depth part", multipart(meta, b"hello", "text/plain")
    yield "only meta", {"files": {"meta": (None, json.dumps(meta))}}
    yield "four parts", {"files": {k: (k, b"x") for k in ("meta", "depth", "confidence", "extra")}}
    yield (
        "broken multipart",
        {"content": b"--xx\r\nnonsense", "headers": {"Content-Type": "multipart/form-data; boundary=xx"}},
    )
    yield "JSON to a depth session", {"json": {"seq": 0, "stamp": 0, "ranges": [1.0]}}
    lsdp = {"Content-Type": "application/x-lidarslam-depth"}
    head = DEPTH_HEADER.pack(b"LSDP", 1, 0, 0, W, H, 0.0, 1.0, 0, 0, 0, 0, *[0.0] * 16)
    yield "binary depth truncated", {"content": head + b"\0" * 100, "headers": lsdp}
    huge = DEPTH_HEADER.pack(b"LSDP", 1, 0, 0, 100_000, 100_000, 0.0, 1.0, 0, 0, 0, 0, *[0.0] * 16)
    yield "binary depth 100000x100000", {"content": huge, "headers": lsdp}
    yield "binary depth -inf", {"content": head + np.full(W * H, -np.inf, "<f4").tobytes(), "headers": lsdp}
    yield "binary depth 1e9 m", {"content": head + np.full(W * H, 1e9, "<f4").tobytes(), "headers": lsdp}
    yield "binary depth unknown flags", {"content": DEPTH_HEADER.pack(b"LSDP", 1, 64, 0, W, H, 0.0, 1.0, 0, 0, 0, 0,
                                                                      *[0.0] * 16) + np.ones(W * H, "<f4").tobytes(),
                                         "headers": lsdp}  # fmt: skip


def test_hostile_depth_frames_are_refused_and_other_sessions_unaffected(client: TestClient, tmp_path: Path) -> None:
    depth_mm = np.full((H, W), 1500, np.uint16)
    victim = client.post("/api/v1/sessions", json={"kind": "depth", "width": W, "height": H, "intrinsics": INTR}).json()
    sensor, scans = sim_scans(12)
    bystander = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    errors: list[str] = []

    def upload_good_scans() -> None:  # another client, uploading while the attack runs
        for i, scan in enumerate(scans):
            res = client.post(f"/api/v1/sessions/{bystander['id']}/frames", content=scan_binary(i, scan),
                              headers=binary_headers(bystander["token"]))  # fmt: skip
            if res.status_code != 200:
                errors.append(res.text)

    thread = threading.Thread(target=upload_good_scans)
    thread.start()
    for label, kwargs in depth_cases(depth_mm):
        headers = {**auth(victim["token"]), **kwargs.pop("headers", {})}
        refused(client.post(f"/api/v1/sessions/{victim['id']}/frames", headers=headers, **kwargs), label)
    thread.join()
    assert not errors
    assert _status(client, victim["id"], victim["token"])["frames_received"] == 0
    frame = DepthUpload(0, 0.0, np.full((H, W), 1.5, np.float32), 1.0, None, None, None).encode()
    res = client.post(f"/api/v1/sessions/{victim['id']}/frames", content=frame,
                      headers={**auth(victim["token"]), "Content-Type": "application/x-lidarslam-depth"})  # fmt: skip
    assert res.status_code == 200, res.text
    settings = client.app.state.settings  # type: ignore[attr-defined]
    Worker(client.app.state.db, settings).run(until_idle=True)  # type: ignore[attr-defined]
    st = _status(client, bystander["id"], bystander["token"])
    assert st["frames_processed"] == len(scans) and st["errors"] == 0, st


def test_huge_bodies_and_images_keep_the_server_memory_bounded(tmp_path: Path) -> None:
    """Against a real server process: its RSS is measured while bodies beyond the limit, a genuine
    10 000 x 10 000 16-bit PNG (200 MB decoded, ~0.3 MB sent) and lying PNGs arrive."""
    server = start_server(f"sqlite:///{tmp_path / 'mem.db'}", tmp_path)
    try:
        with httpx.Client(base_url=server.url, timeout=60) as http:
            victim = http.post("/api/v1/sessions", json={"kind": "depth", "width": W, "height": H,
                                                         "intrinsics": INTR}).json()  # fmt: skip
            sensor, scans = sim_scans(4)
            other = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
            url = f"/api/v1/sessions/{victim['id']}/frames"
            hdr = auth(victim["token"])
            meta = json.dumps({"seq": 0, "stamp": 0.0})
            warm = http.post(url, headers=hdr, files={"meta": (None, meta), "depth": ("d", b"x", "image/png")})
            assert warm.status_code >= 400
            base = rss_mb(server.proc.pid)
            big_png = huge_png(10_000, 10_000)
            peak = base
            for _ in range(3):
                res = http.post(
                    url, headers=hdr, files={"meta": (None, meta), "depth": ("d.png", big_png, "image/png")}
                )
                refused(res, "10000x10000 PNG", 413)
                bomb = {"meta": (None, meta), "depth": ("d.png", lying_png(60_000, 60_000), "image/png")}
                res = http.post(url, headers=hdr, files=bomb)
                refused(res, "bomb PNG 60000x60000", 413)
                status, reply = raw_post(server.port, url, victim["token"], 10**12, b"x" * 1000)
                assert status == 413 and b'"status":413' in reply.replace(b" ", b""), reply[:300]
                REFUSED["Content-Length of 1 TB"] = REFUSED.get("Content-Length of 1 TB", 0) + 1

                def stream(total: int = 64 * 2**20, chunk: int = 2**20) -> Iterator[bytes]:
                    for _ in range(total // chunk):
                        yield b"\0" * chunk

                try:
                    res = http.post(
                        url, headers={**hdr, "Content-Type": "application/x-lidarslam-depth"}, content=stream()
                    )
                    refused(res, "streamed 64 MB body", 413)
                except (httpx.RemoteProtocolError, httpx.WriteError, httpx.ReadError):
                    REFUSED["streamed 64 MB body"] = REFUSED.get("streamed 64 MB body", 0) + 1  # cut off mid-body
                peak = max(peak, rss_mb(server.proc.pid))
            grown = peak - base
            REFUSED["_server_rss_growth_mb"] = round(grown)
            assert grown < 120, f"server RSS grew by {grown:.0f} MB under oversized uploads"
            grown = concurrent_near_limit_bodies(server, victim, clients=16) - base
            REFUSED["_server_rss_growth_concurrent_mb"] = round(grown)
            assert grown < 160, f"server RSS grew by {grown:.0f} MB under 16 concurrent 15 MB uploads"
            # The other session still works, and nothing was stored for the victim.
            res = http.post(f"/api/v1/sessions/{other['id']}/frames", content=scan_binary(0, scans[0]),
                            headers=binary_headers(other["token"]))  # fmt: skip
            assert res.status_code == 200
            assert http.get(f"/api/v1/sessions/{victim['id']}", headers=hdr).json()["frames_received"] == 0
    finally:
        server.stop()


def concurrent_near_limit_bodies(server: Any, session: dict[str, str], clients: int) -> float:
    """``clients`` uploads of 15 MB (just under the 16 MB limit) streamed at once, slowly, so that the server
    holds them together; returns the server's peak RSS (MB). Each must be refused (garbage) or deferred (503)."""
    chunk = b"\0" * 2**20
    statuses: list[int] = []

    def body() -> Iterator[bytes]:
        for k in range(15):
            time.sleep(0.15 if k < 14 else 1.5)
            yield chunk

    def upload() -> None:
        headers = {**auth(session["token"]), "Content-Type": "application/x-lidarslam-depth"}
        try:
            res = httpx.post(f"{server.url}/api/v1/sessions/{session['id']}/frames", content=body(), headers=headers,
                             timeout=60)  # fmt: skip
            statuses.append(res.status_code)
            assert res.headers["content-type"].startswith("application/json")
        except (httpx.RemoteProtocolError, httpx.WriteError, httpx.ReadError):
            statuses.append(499)  # cut off mid-body by the server

    threads = [threading.Thread(target=upload) for _ in range(clients)]
    for t in threads:
        t.start()
    peak = 0.0
    while any(t.is_alive() for t in threads):
        peak = max(peak, rss_mb(server.proc.pid))
        time.sleep(0.05)
    assert len(statuses) == clients and all(s in (400, 413, 415, 422, 499, 503) for s in statuses), statuses
    REFUSED["16 concurrent 15 MB bodies"] = REFUSED.get("16 concurrent 15 MB bodies", 0) + clients
    return peak


@pytest.fixture(scope="module", autouse=True)
def _write_counts() -> Iterator[None]:
    yield
    import os

    out = os.environ.get("LIDARSLAM_UPLOAD_STATS")
    if out:
        Path(out).write_text(json.dumps(REFUSED, indent=1, sort_keys=True))


def test_scan_upload_roundtrip_still_exact() -> None:
    """The hostile cases above are refused by validation, not by a codec that rejects everything."""
    from lidarslam.service.codec import parse_scan_binary

    ranges = np.array([0.5, np.nan, np.inf, 0.0, 999.0], np.float32)
    up = ScanUpload(7, 1.25, ranges, None, (1.0, 2.0, 0.5))
    back = parse_scan_binary(up.encode(), max_seq=2**31 - 1, max_beams=10)
    assert back.seq == 7 and back.stamp == 1.25 and back.odom == (1.0, 2.0, 0.5)
    np.testing.assert_array_equal(back.ranges, ranges)


def test_a_flooding_session_is_throttled_alone(tmp_path: Path) -> None:
    from lidarslam.service.settings import Limits

    limits = Limits(upload_rate_per_s=5.0, upload_burst=5, max_sessions=3)
    client = TestClient(create_app(Settings(db_url=f"sqlite:///{tmp_path / 'f.db'}", admin_token=ADMIN, limits=limits)))
    sensor, scans = sim_scans(12)
    flood = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    calm = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    statuses = []
    start = time.monotonic()
    for i, scan in enumerate(scans):
        res = client.post(f"/api/v1/sessions/{flood['id']}/frames", content=scan_binary(i, scan),
                          headers=binary_headers(flood["token"]))  # fmt: skip
        statuses.append(res.status_code)
        if res.status_code == 429:
            refused(res, "upload flood beyond the session's rate", 429)
            assert float(res.headers["retry-after"]) > 0
    # The bucket holds 5 and refills 5/s: on a loaded machine the 12 uploads take long enough to earn a few more.
    allowed = 5 + int(5.0 * (time.monotonic() - start)) + 1
    assert statuses.count(200) <= allowed and statuses.count(429) >= len(scans) - allowed, (statuses, allowed)
    assert statuses.count(429) > 0, statuses
    ok = client.post(f"/api/v1/sessions/{calm['id']}/frames", content=scan_binary(0, scans[0]),
                     headers=binary_headers(calm["token"]))  # fmt: skip
    assert ok.status_code == 200, "another session was throttled by the flood"
    client.post("/api/v1/sessions", json=lidar_session_body(sensor))
    refused(client.post("/api/v1/sessions", json=lidar_session_body(sensor)), "sessions beyond max_sessions", 429)
