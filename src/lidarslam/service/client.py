"""HTTP client of the mapping service: sessions, binary frame uploads with retries, waiting, downloads.

Used by ``lidarslam replay`` and ``lidarslam capture rplidar``; a phone app implements the same protocol
(docs/PROTOCOL.md).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

from lidarslam.errors import ServiceError
from lidarslam.service.codec import DepthUpload, ImuChunk, ScanUpload
from lidarslam.service.upload_checks import IMU_MAX_AGE_S, IMU_MAX_LEAD_S, MAX_IMU_SAMPLES

if TYPE_CHECKING:
    from lidarslam.types.depth import ImuSamples

RETRY_STATUS = {429, 500, 502, 503, 504}


@dataclass(frozen=True)
class UploadStats:
    frames: int
    retries: int
    duplicates: int
    seconds: float
    latencies_ms: tuple[float, ...]


class ServiceClient:
    """One server; ``token`` is the session's (set by :meth:`create_session`), ``admin_token`` for admin calls."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        admin_token: str | None = None,
        timeout_s: float = 30.0,
        retries: int = 8,
        backoff_s: float = 0.2,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.admin_token = admin_token
        self.retries = retries
        self.backoff_s = backoff_s
        self.retry_count = 0
        self.http = httpx.Client(base_url=self.url, timeout=timeout_s, transport=transport)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- plumbing
    def _headers(self, admin: bool = False) -> dict[str, str]:
        token = self.admin_token if admin else self.token
        return {"Authorization": f"Bearer {token}"} if token else {}

    def request(self, method: str, path: str, *, admin: bool = False, **kw: Any) -> httpx.Response:
        """A request retried with exponential backoff on connection errors, 429 and 5xx (honouring Retry-After)."""
        headers = {**self._headers(admin), **kw.pop("headers", {})}
        delay = self.backoff_s
        last: str = ""
        for attempt in range(self.retries + 1):
            try:
                res = self.http.request(method, path, headers=headers, **kw)
            except httpx.TransportError as err:
                last = f"{type(err).__name__}: {err}"
            else:
                after = res.headers.get("retry-after")
                if res.status_code not in RETRY_STATUS or (res.status_code == 429 and after is None):
                    return res  # a 429 without Retry-After is a quota: retrying does not clear it
                last = f"HTTP {res.status_code}: {res.text[:200]}"
                if after is not None:
                    with contextlib.suppress(ValueError):
                        delay = max(delay, min(float(after), 30.0))
            if attempt == self.retries:
                break
            self.retry_count += 1
            time.sleep(delay)
            delay = min(delay * 2, 10.0)
        raise ServiceError(f"{method} {self.url}{path} failed after {self.retries + 1} attempts: {last}")

    def _json(self, res: httpx.Response, what: str) -> Any:
        try:
            body = res.json()
        except ValueError:
            body = {"error": res.text[:200]}
        if res.status_code >= 400:
            raise ServiceError(f"{what}: HTTP {res.status_code}: {body.get('error', body)}")
        return body

    # ---------------------------------------------------------------- API
    def create_session(self, kind: str, **params: Any) -> str:
        """Create a session; stores its token in the client and returns its id."""
        res = self.request("POST", "/api/v1/sessions", json={"kind": kind, **params})
        body = self._json(res, "create session")
        self.token = body["token"]
        return str(body["id"])

    def upload(self, sid: str, body: bytes, content_type: str) -> dict[str, Any]:
        res = self.request(
            "POST", f"/api/v1/sessions/{sid}/frames", content=body, headers={"Content-Type": content_type}
        )
        out: dict[str, Any] = self._json(res, "upload frame")
        out["duplicate"] = res.headers.get("x-duplicate") == "1"
        return out

    def send(self, sid: str, frame: ScanUpload | DepthUpload) -> dict[str, Any]:
        """An upload built by :func:`lidarslam.service.captures.frame_upload`."""
        if isinstance(frame, ScanUpload):
            return self.upload(sid, frame.encode(), "application/octet-stream")
        return self.upload(sid, frame.encode(), "application/x-lidarslam-depth")

    def upload_scan(
        self,
        sid: str,
        seq: int,
        ranges: np.ndarray,
        stamp: float,
        *,
        angles: np.ndarray | None = None,
        odom: tuple[float, float, float] | None = None,
    ) -> dict[str, Any]:
        scan = ScanUpload(
            seq,
            float(stamp),
            np.asarray(ranges, np.float32),
            None if angles is None else np.asarray(angles, np.float32),
            odom,
        )
        return self.upload(sid, scan.encode(), "application/octet-stream")

    def upload_depth(
        self,
        sid: str,
        seq: int,
        depth_m: np.ndarray,
        stamp: float,
        *,
        intrinsics: tuple[float, float, float, float] | None = None,
        confidence: np.ndarray | None = None,
        pose: np.ndarray | None = None,
        imu: ImuChunk | None = None,
    ) -> dict[str, Any]:
        """One depth frame as a binary upload; ``imu``: its inertial samples (see :func:`imu_chunks`)."""
        from lidarslam.service.captures import depth_frame_upload

        frame = depth_frame_upload(seq, depth_m, stamp, intrinsics=intrinsics, confidence=confidence, pose=pose,
                                   imu=imu)  # fmt: skip
        return self.upload(sid, frame.encode(), "application/x-lidarslam-depth")

    def status(self, sid: str) -> dict[str, Any]:
        return dict(self._json(self.request("GET", f"/api/v1/sessions/{sid}"), "session status"))

    def list_sessions(self) -> list[dict[str, Any]]:
        return list(self._json(self.request("GET", "/api/v1/sessions", admin=True), "list sessions")["sessions"])

    def delete(self, sid: str) -> None:
        self._json(self.request("DELETE", f"/api/v1/sessions/{sid}"), "delete session")

    def download(self, sid: str, name: str) -> bytes:
        res = self.request("GET", f"/api/v1/sessions/{sid}/{name}")
        if res.status_code >= 400:
            self._json(res, f"download {name}")
        return res.content

    def wait_processed(
        self, sid: str, frames: int, *, timeout_s: float = 600.0, poll_s: float = 0.2
    ) -> dict[str, Any]:
        """Wait until ``frames`` frames are processed and the checkpoint caught up with them."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status(sid)
            if st["frames_processed"] >= frames and st["checkpoint_seq"] == st["next_seq"] - 1:
                return st
            if time.monotonic() > deadline:
                raise ServiceError(
                    f"session {sid}: {st['frames_processed']}/{frames} frames processed after {timeout_s:.0f} s"
                )
            time.sleep(poll_s)


class ImuChunker:
    """The inertial samples to send with each frame, as a phone would: frame k carries the samples after frame
    k-1's up to and including the first one after its own stamp (the mapper's prior integrates to the frame's
    stamp, so it needs that one; it is sent only when it comes within IMU_MAX_LEAD_S), the first frame also the
    last ``history_s`` seconds before it. A chunk keeps its newest MAX_IMU_SAMPLES samples, none older than
    IMU_MAX_AGE_S before its frame. ``next(stamp)`` for each frame in order (stamps in s, increasing)."""

    def __init__(self, imu: ImuSamples, *, history_s: float = 1.0) -> None:
        self.imu = imu
        self.history_s = history_s
        self.cut: float | None = None  # samples up to this stamp were sent

    def next(self, stamp: float) -> ImuChunk:
        imu, n = self.imu, len(self.imu.stamps)
        cut = stamp - self.history_s if self.cut is None else self.cut
        after = int(np.searchsorted(imu.stamps, stamp, side="right"))  # the first sample after the frame
        until = float(imu.stamps[after]) if after < n and imu.stamps[after] <= stamp + IMU_MAX_LEAD_S else stamp
        chunk = imu.chunk(max(cut, stamp - IMU_MAX_AGE_S), until)
        keep = slice(max(0, len(chunk.stamps) - MAX_IMU_SAMPLES), None)
        self.cut = max(cut, until)
        return ImuChunk(chunk.stamps[keep].astype(np.float64), chunk.accel[keep].astype(np.float64),
                        chunk.gyro[keep].astype(np.float64))


def imu_chunks(imu: ImuSamples, stamps: list[float], *, history_s: float = 1.0) -> list[ImuChunk]:
    """:class:`ImuChunker`'s chunk for each of the frame stamps ``stamps`` (s, increasing)."""
    chunker = ImuChunker(imu, history_s=history_s)
    return [chunker.next(s) for s in stamps]


def paced(
    items: list[Any], stamps: list[float], rate_hz: float | None, send: Callable[[int, Any], None]
) -> UploadStats:
    """Send items in order: at their own stamps (rate None), at ``rate_hz``, or as fast as accepted (0)."""
    start = time.monotonic()
    latencies = []
    for i, item in enumerate(items):
        if rate_hz is None:
            due = start + (stamps[i] - stamps[0])
        elif rate_hz > 0:
            due = start + i / rate_hz
        else:
            due = 0.0
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        t0 = time.perf_counter()
        send(i, item)
        latencies.append((time.perf_counter() - t0) * 1000.0)
    return UploadStats(len(items), 0, 0, time.monotonic() - start, tuple(latencies))


def save_downloads(client: ServiceClient, sid: str, kind: str, out: Path) -> list[Path]:
    """trajectory.tum and the map (map.ply; map.pgm/yaml/png for 2D; mesh.ply for depth when it renders)."""
    out.mkdir(parents=True, exist_ok=True)
    names = ["trajectory.tum", "map.ply"] + (["map.pgm", "map.yaml", "map.png"] if kind == "lidar2d" else [])
    written = []
    for name in names:
        path = out / name
        path.write_bytes(client.download(sid, name))
        written.append(path)
    if kind == "depth":
        try:
            (out / "mesh.ply").write_bytes(client.download(sid, "mesh.ply"))
            written.append(out / "mesh.ply")
        except ServiceError:
            pass  # a mapper without a mesh yet: the points are still there
    return written
