"""A PNG with a second IHDR chunk (issue 14, item 2): the size check read the first IHDR, Pillow decodes with the
last, so ``IHDR 256x192`` then ``IHDR 12000x12000`` and ~280 KB of zero IDAT decoded 144 Mpixel (10 s, RSS +0.6 GB)
in the API process. Both the ``depth`` and the ``confidence`` part; against a real server, its RSS polled.
"""

from __future__ import annotations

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
from reliability_helpers import auth, rss_mb, start_server

W, H = 256, 192
BIG = 12_000
INTR = {"fx": 200.0, "fy": 200.0, "cx": 128.0, "cy": 96.0}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _ihdr(width: int, height: int, bit_depth: int) -> bytes:
    return _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0))


def two_ihdr_png(bit_depth: int) -> bytes:
    """IHDR 256x192, then IHDR 12000x12000 and the zero rows of the second: decodable at 12000 x 12000."""
    row = b"\0" * (1 + BIG * bit_depth // 8)
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(BIG)) + comp.flush()
    return (b"\x89PNG\r\n\x1a\n" + _ihdr(W, H, bit_depth) + _ihdr(BIG, BIG, bit_depth) + _chunk(b"IDAT", idat)
            + _chunk(b"IEND", b""))  # fmt: skip


def small_png(bit_depth: int) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((H, W), 1000 if bit_depth == 16 else 2, np.uint16 if bit_depth == 16 else np.uint8)).save(
        buf, "PNG"
    )
    return buf.getvalue()


class RssPeak:
    """The highest RSS of a process while the block runs (polled every 20 ms)."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak, self._stop = pid, rss_mb(pid), threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, rss_mb(self.pid))

    def __enter__(self) -> RssPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    srv = start_server(f"sqlite:///{tmp_path / 'ihdr.db'}", tmp_path)
    try:
        yield srv
    finally:
        srv.stop()


@pytest.mark.parametrize("part", ["depth", "confidence"])
def test_a_second_ihdr_does_not_get_past_the_pixel_limit(server: Any, part: str) -> None:
    bomb = two_ihdr_png(16 if part == "depth" else 8)
    assert len(bomb) < 400_000
    meta = json.dumps({"seq": 0, "stamp": 0.0, "depth_scale": 0.001})
    with httpx.Client(base_url=server.url, timeout=120) as http:
        session = http.post("/api/v1/sessions", json={"kind": "depth", "width": W, "height": H, "intrinsics": INTR})
        sid, token = session.json()["id"], session.json()["token"]
        files: dict[str, Any] = {"meta": (None, meta), "depth": ("d.png", small_png(16), "image/png")}
        if part == "confidence":
            files["confidence"] = ("c.png", bomb, "image/png")
        else:
            files["depth"] = ("d.png", bomb, "image/png")
        base = rss_mb(server.proc.pid)
        with RssPeak(server.proc.pid) as rss:
            t0 = time.monotonic()
            res = http.post(f"/api/v1/sessions/{sid}/frames", headers=auth(token), files=files)
            took_s = time.monotonic() - t0
        assert res.status_code == 413, (res.status_code, res.text[:300])
        body = res.json()
        assert body["field"] == part and "IHDR" in body["error"], body
        assert rss.peak - base < 100, f"server RSS {base:.0f} -> peak {rss.peak:.0f} MB"
        assert took_s < 2.0, took_s
        # the same frame with a sound PNG is still accepted
        files[part] = (f"{part}.png", small_png(16 if part == "depth" else 8), "image/png")
        ok = http.post(f"/api/v1/sessions/{sid}/frames", headers=auth(token), files=files)
        assert ok.status_code == 200, (ok.status_code, ok.text[:300])
