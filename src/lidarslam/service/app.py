"""The HTTP API (FastAPI): ``create_app(settings)``; the protocol is documented in docs/PROTOCOL.md.

Versioned under ``/api/v1``; tokens travel as ``Authorization: Bearer TOKEN`` and are stored hashed; every
error is a JSON body ``{"error": message, "status": code}`` (plus ``field`` when one field was wrong); a database
that cannot be reached gives 503 with ``Retry-After``, never an acknowledgement without a commit.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import threading
import time
from collections.abc import AsyncIterator
from typing import Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidarslam.errors import LidarSlamError, ServiceError
from lidarslam.service import store
from lidarslam.service.codec import (
    DEPTH_ENCODING,
    SCAN_ENCODING,
    DepthUpload,
    ScanUpload,
    UploadError,
    parse_depth_binary,
    parse_depth_parts,
    parse_scan_binary,
    parse_scan_json,
)
from lidarslam.service.db import Database
from lidarslam.service.ingest import FrameWriter
from lidarslam.service.pipelines import SKIP_ENCODING, PipelineUnavailableError, new_pipeline, validate_params
from lidarslam.service.render import MEDIA_TYPES, ArtefactCache
from lidarslam.service.security import BodyLimitMiddleware, RateLimiter, bearer_token, is_admin
from lidarslam.service.settings import Settings, find_node_modules
from lidarslam.service.viewer import mount_viewer

log = logging.getLogger("lidarslam.service")
SESSION_ID = re.compile(r"^[0-9a-f]{32}$")
RETRY_AFTER_S = 2
SESSION_CACHE_S = 1.0
MIGRATE_RETRY_S = 2
EVENT_POLL_S = 0.02  # an idle event stream looks for new results this often (part of the live map's age)


class TTLCache:
    """A small thread-safe map whose entries expire after ``ttl_s`` seconds."""

    def __init__(self, ttl_s: float, size: int = 4096) -> None:
        self.ttl_s = ttl_s
        self.size = size
        self._items: dict[str, tuple[float, store.SessionInfo]] = {}
        self._lock = threading.Lock()

    def get(self, key: str) -> store.SessionInfo | None:
        with self._lock:
            hit = self._items.get(key)
            if hit is None or time.monotonic() - hit[0] > self.ttl_s:
                return None
            return hit[1]

    def put(self, key: str, value: store.SessionInfo) -> None:
        with self._lock:
            if len(self._items) >= self.size:
                self._items.clear()
            self._items[key] = (time.monotonic(), value)

    def forget(self, key: str) -> None:
        with self._lock:
            self._items.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class CreateSession(BaseModel):
    """Body of ``POST /api/v1/sessions``: the kind and the sensor's parameters."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["lidar2d", "depth"]
    name: str = Field("", max_length=200)
    angles: list[float] | None = Field(None, description="lidar2d: beam angles, radians", max_length=100_000)
    angle_min: float | None = Field(None, description="lidar2d: first beam angle, radians")
    angle_increment: float | None = Field(None, description="lidar2d: angle step, radians")
    beam_count: int | None = Field(None, description="lidar2d: number of beams", ge=1, le=100_000)
    range_min: float | None = Field(None, ge=0, le=1000)
    range_max: float | None = Field(None, gt=0, le=1000)
    T_base_laser: list[float] | None = Field(None, min_length=3, max_length=3)
    width: int | None = Field(None, description="depth: image width, pixels", ge=2, le=100_000)
    height: int | None = Field(None, description="depth: image height, pixels", ge=2, le=100_000)
    intrinsics: dict[str, float] | None = Field(
        None, description="depth: fx, fy, cx, cy at the depth resolution"
    )
    rate_hz: float | None = Field(None, gt=0, le=1000)
    config: dict[str, Any] | None = Field(None, description="pipeline config overrides (sections and fields)")
    token_ttl_s: float | None = Field(None, gt=0, le=10 * 365 * 86400, description="token lifetime, seconds")


class SkipFrame(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seq: int = Field(..., ge=0)


class SessionCreated(BaseModel):
    id: str
    token: str
    kind: str


class FrameAck(BaseModel):
    id: str
    seq: int
    sha256: str
    stored: bool


class ErrorBody(BaseModel):
    error: str
    status: int
    field: str | None = None


ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody} for code in (400, 401, 403, 404, 409, 413, 415, 422, 429, 503)
}

FRAME_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["seq", "stamp", "ranges"],
                    "properties": {
                        "seq": {"type": "integer", "minimum": 0, "maximum": 2**31 - 1},
                        "stamp": {"type": "number"},
                        "ranges": {"type": "array", "items": {"type": ["number", "null"]}},
                        "angles": {"type": "array", "items": {"type": "number"}},
                        "odom": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "application/x-lidarslam-depth": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["meta", "depth"],
                    "properties": {
                        "meta": {
                            "type": "string",
                            "description": "JSON: seq, stamp, intrinsics, pose, depth_scale",
                        },
                        "depth": {"type": "string", "format": "binary"},
                        "confidence": {"type": "string", "format": "binary"},
                    },
                }
            },
        },
    }
}


def error_response(
    status: int, message: str, field: str | None = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {"error": message, "status": status}
    if field is not None:
        body["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


def create_app(settings: Settings | None = None, *, db: Database | None = None) -> FastAPI:
    """The ASGI app. Migrates the schema at start-up unless ``settings.run_migrations`` is False."""
    settings = settings or Settings.from_env()
    db = db or Database(settings.db_url)
    migrated = threading.Event()
    stopping = threading.Event()
    if settings.run_migrations:
        try:
            db.migrate()
            migrated.set()
        except ServiceError as err:
            # The database is down (or not yet created): serve anyway, /readyz says 503 until the schema is there.
            log.warning("%s; serving without it (readyz: not ready), retrying every %d s", err, MIGRATE_RETRY_S)
            threading.Thread(
                target=_migrate_when_up, args=(db, migrated, stopping), daemon=True, name="migrate"
            ).start()
    else:
        migrated.set()
    limits = settings.limits
    admin_sha = hashlib.sha256(settings.admin_token.encode()).hexdigest() if settings.admin_token else None
    uploads = RateLimiter(limits.upload_rate_per_s, limits.upload_burst)
    requests = RateLimiter(limits.request_rate_per_s, limits.request_burst)
    artefacts = ArtefactCache(db)
    writer = FrameWriter(db)
    # Uploads arrive ~10 times a second per session: remember its token hash and parameters for a second instead of
    # reading them for every frame. Deleting or rotating through this process forgets them at once; another API
    # process sharing the database sees a revocation within SESSION_CACHE_S.
    sessions_cache = TTLCache(SESSION_CACHE_S)

    app = FastAPI(
        title="lidarslam mapping service",
        version="1.0",
        description="Upload 2D lidar scans or depth frames; a worker maps them; download trajectories and maps.",
        responses=ERRORS,
    )
    app.state.db = db
    app.state.migrated = migrated
    app.router.on_shutdown.append(stopping.set)
    app.state.settings = settings
    app.state.artefacts = artefacts
    app.state.writer = writer

    # ---------------------------------------------------------------- errors
    @app.exception_handler(UploadError)
    async def _upload_error(_req: Request, err: UploadError) -> JSONResponse:
        headers = {"Retry-After": "1"} if err.status == 429 else None
        return error_response(err.status, str(err), err.field, headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_req: Request, err: StarletteHTTPException) -> JSONResponse:
        return error_response(err.status_code, str(err.detail), headers=getattr(err, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_req: Request, err: RequestValidationError) -> JSONResponse:
        problems = [
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in err.errors()[:10]
        ]
        return error_response(422, "invalid request: " + "; ".join(problems))

    @app.exception_handler(IntegrityError)
    async def _integrity_error(_req: Request, err: IntegrityError) -> JSONResponse:
        log.warning("conflict: %s", err)
        return error_response(409, "conflicting write (the session was deleted or changed concurrently)")

    @app.exception_handler(OperationalError)
    @app.exception_handler(DBAPIError)
    @app.exception_handler(PoolTimeoutError)
    async def _db_error(_req: Request, err: Exception) -> JSONResponse:
        log.warning("database unavailable: %s", err)
        return error_response(
            503,
            "database unavailable; nothing was stored, retry later",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )

    @app.exception_handler(LidarSlamError)
    async def _slam_error(_req: Request, err: LidarSlamError) -> JSONResponse:
        return error_response(409, f"cannot produce this yet: {err}")

    # ---------------------------------------------------------------- auth helpers
    def limit_requests(request: Request) -> None:
        host = request.client.host if request.client else "unknown"
        wait = requests.allow(host)
        if wait > 0:
            raise UploadError(f"too many requests from {host}; retry in {wait:.2f} s", 429)

    def require_admin(request: Request) -> None:
        token = bearer_token(request.headers.get("authorization"))
        if admin_sha is None:
            raise UploadError("admin endpoints are disabled: start the server with --admin-token", 403)
        if token is None:
            raise StarletteHTTPException(
                401, "missing Authorization: Bearer ADMIN_TOKEN", {"WWW-Authenticate": "Bearer"}
            )
        if not is_admin(token, admin_sha):
            raise UploadError("the admin token is wrong", 403)

    async def authorize(request: Request, sid: str) -> store.SessionInfo:
        """The session, if the bearer token is its own (or the admin's); 401/403/404 otherwise."""
        if not SESSION_ID.match(sid):
            raise UploadError("session id must be 32 lowercase hex digits", 404, "id")
        token = bearer_token(request.headers.get("authorization"))
        if token is None:
            raise StarletteHTTPException(
                401, "missing Authorization: Bearer TOKEN", {"WWW-Authenticate": "Bearer"}
            )
        info = sessions_cache.get(sid)
        if info is None:
            info = await run_in_threadpool(store.get_session, db, sid)
            if info is not None:
                sessions_cache.put(sid, info)
        if info is None:
            raise UploadError(f"session {sid} does not exist", 404, "id")
        if is_admin(token, admin_sha):
            return info
        if info.revoked or not store.token_matches(token, info.token_sha256):
            raise UploadError("this token does not grant access to this session", 403)
        if info.token_expires_at is not None and time.time() > info.token_expires_at:
            raise UploadError("this session's token has expired", 403)
        return info

    # ---------------------------------------------------------------- health
    @app.get("/healthz", tags=["health"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    async def readyz() -> JSONResponse:
        ok = migrated.is_set() and await run_in_threadpool(db.schema_ready)
        if not ok:
            return error_response(
                503, "database not reachable or not migrated", headers={"Retry-After": str(RETRY_AFTER_S)}
            )
        return JSONResponse({"status": "ready", "database": db.dialect})

    # ---------------------------------------------------------------- sessions
    @app.post("/api/v1/sessions", status_code=201, response_model=SessionCreated, tags=["sessions"])
    async def create_session(body: CreateSession, request: Request) -> SessionCreated:
        limit_requests(request)
        raw = body.model_dump(exclude_none=True, exclude={"kind", "name", "token_ttl_s"})
        params = validate_params(
            body.kind, raw, max_beams=limits.max_beams, max_pixels=limits.max_image_pixels
        )
        try:
            await run_in_threadpool(new_pipeline, body.kind, params)  # the config must build a pipeline
        except PipelineUnavailableError as err:
            log.warning("%s; frames will wait for a worker that has it", err)
        sid, token = await run_in_threadpool(
            store.create_session,
            db,
            body.kind,
            params,
            body.name,
            max_sessions=limits.max_sessions,
            token_ttl_s=body.token_ttl_s,
        )
        return SessionCreated(id=sid, token=token, kind=body.kind)

    @app.get("/api/v1/sessions", tags=["sessions"])
    async def list_sessions(request: Request) -> dict[str, Any]:
        limit_requests(request)
        require_admin(request)
        return {"sessions": await run_in_threadpool(store.list_sessions, db)}

    @app.delete("/api/v1/sessions", tags=["sessions"])
    async def clear_sessions(request: Request) -> dict[str, Any]:
        require_admin(request)
        count = await run_in_threadpool(store.clear_all, db)
        sessions_cache.clear()
        artefacts.forget()
        return {"deleted": count}

    @app.get("/api/v1/sessions/{sid}", tags=["sessions"])
    async def session_status(sid: str, request: Request) -> dict[str, Any]:
        limit_requests(request)
        await authorize(request, sid)
        status = await run_in_threadpool(store.session_status, db, sid)
        if status is None:
            raise UploadError(f"session {sid} does not exist", 404, "id")
        return status

    @app.delete("/api/v1/sessions/{sid}", tags=["sessions"])
    async def delete_session(sid: str, request: Request) -> dict[str, Any]:
        await authorize(request, sid)
        await run_in_threadpool(store.delete_session, db, sid)
        sessions_cache.forget(sid)
        artefacts.forget(sid)
        return {"deleted": sid}

    @app.post("/api/v1/sessions/{sid}/token", tags=["sessions"])
    async def rotate_token(sid: str, request: Request) -> dict[str, str]:
        await authorize(request, sid)
        token = await run_in_threadpool(store.rotate_token, db, sid)
        sessions_cache.forget(sid)
        return {"id": sid, "token": token}

    # ---------------------------------------------------------------- frames
    @app.post(
        "/api/v1/sessions/{sid}/frames", response_model=FrameAck, tags=["frames"], openapi_extra=FRAME_BODY
    )
    async def upload_frame(sid: str, request: Request) -> JSONResponse:
        info = await authorize(request, sid)
        wait = uploads.allow(sid)
        if wait > 0:
            raise UploadError(f"upload rate limit of session {sid} reached; retry in {wait:.2f} s", 429)
        upload = await parse_upload(request, info)
        encoding = SCAN_ENCODING if isinstance(upload, ScanUpload) else DEPTH_ENCODING
        ack = await writer.store(sid, upload.seq, upload.stamp, encoding, upload.encode())
        headers = {"X-Duplicate": "1"} if ack.duplicate else None
        return JSONResponse(ack.body(), status_code=200, headers=headers)

    @app.post("/api/v1/sessions/{sid}/skip", response_model=FrameAck, tags=["frames"])
    async def skip_frame(sid: str, body: SkipFrame, request: Request) -> JSONResponse:
        """Declare a sequence number lost for good, so the worker goes on past the gap (recorded as an error)."""
        await authorize(request, sid)
        if body.seq > limits.max_seq:
            raise UploadError(f"seq {body.seq} is out of range [0, {limits.max_seq}]", 422, "seq")
        ack = await writer.store(sid, body.seq, 0.0, SKIP_ENCODING, b"")
        headers = {"X-Duplicate": "1"} if ack.duplicate else None
        return JSONResponse(ack.body(), status_code=200, headers=headers)

    async def parse_upload(request: Request, info: store.SessionInfo) -> ScanUpload | DepthUpload:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if info.kind == "lidar2d":
            body = await request.body()
            if ctype == "application/json":
                try:
                    obj = json.loads(body)
                except (ValueError, UnicodeDecodeError, RecursionError) as err:  # RecursionError: [[[[...]]]]
                    raise UploadError(f"body is not valid JSON: {err}", 400) from err
                scan = parse_scan_json(obj, max_seq=limits.max_seq, max_beams=limits.max_beams)
            elif ctype == "application/octet-stream":
                scan = parse_scan_binary(body, max_seq=limits.max_seq, max_beams=limits.max_beams)
            else:
                raise UploadError(
                    f"lidar2d frames are application/json or application/octet-stream, not {ctype or 'none'!r}",
                    415,
                )
            check_scan_against_session(scan, info.params)
            return scan
        if ctype in ("application/x-lidarslam-depth", "application/octet-stream"):
            frame = parse_depth_binary(
                await request.body(), max_seq=limits.max_seq, max_pixels=limits.max_image_pixels
            )
        elif ctype == "multipart/form-data":
            frame = await parse_depth_multipart(request)
        else:
            raise UploadError(
                f"depth frames are multipart/form-data or application/x-lidarslam-depth, not {ctype or 'none'!r}",
                415,
            )
        check_depth_against_session(frame, info.params)
        return frame

    async def parse_depth_multipart(request: Request) -> DepthUpload:
        try:
            form = await request.form(max_files=3, max_fields=3, max_part_size=limits.max_body_bytes)
        except Exception as err:  # malformed multipart bodies raise parser-specific errors
            raise UploadError(f"multipart body cannot be parsed: {err}", 400) from err
        try:
            meta, depth, conf = form.get("meta"), form.get("depth"), form.get("confidence")
            if meta is None or depth is None:
                raise UploadError("multipart depth frames need the parts 'meta' and 'depth'", 422)
            meta_raw = meta if isinstance(meta, str) else await meta.read()
            if isinstance(depth, str):
                raise UploadError("the 'depth' part must be a file (16-bit PNG or raw float32)", 422, "depth")
            depth_data = await depth.read()
            depth_type = (depth.content_type or "application/octet-stream").split(";")[0].strip().lower()
            conf_data = (
                None if conf is None else (conf.encode() if isinstance(conf, str) else await conf.read())
            )
            return await run_in_threadpool(
                parse_depth_parts,
                meta_raw,
                depth_data,
                depth_type,
                conf_data,
                max_seq=limits.max_seq,
                max_pixels=limits.max_image_pixels,
            )
        finally:
            await form.close()

    def check_scan_against_session(scan: ScanUpload, params: dict[str, Any]) -> None:
        if scan.angles is not None:
            return
        n = len(params["angles"]) if "angles" in params else params.get("beam_count")
        if n is None:
            raise UploadError("this session has no beam angles: send 'angles' with every scan", 422, "angles")
        if scan.ranges.size != n:
            raise UploadError(
                f"scan has {scan.ranges.size} ranges but the session's sensor has {n} beams", 422, "ranges"
            )

    def check_depth_against_session(frame: DepthUpload, params: dict[str, Any]) -> None:
        h, w = frame.depth.shape
        if frame.intrinsics is None:
            if "intrinsics" not in params:
                raise UploadError(
                    "no intrinsics: send them with the frame or when creating the session", 422, "intrinsics"
                )
            if "width" in params and (params["width"], params["height"]) != (w, h):
                raise UploadError(
                    f"frame is {w}x{h} but the session's intrinsics are for {params['width']}x{params['height']}",
                    422,
                    "depth",
                )

    # ---------------------------------------------------------------- results
    @app.get("/api/v1/sessions/{sid}/poses", tags=["results"])
    async def poses(sid: str, request: Request, after: int = -1, limit: int = 1000) -> dict[str, Any]:
        limit_requests(request)
        await authorize(request, sid)
        limit = max(1, min(limit, 10_000))
        after = max(-1, min(after, 2**31 - 1))  # beyond the database's INTEGER: nothing after it anyway
        return {"poses": await run_in_threadpool(store.poses_after, db, sid, after, limit)}

    for artefact in MEDIA_TYPES:
        add_artefact_route(app, artefact, authorize, limit_requests, artefacts)

    @app.get("/api/v1/sessions/{sid}/events", tags=["results"])
    async def events(
        sid: str,
        request: Request,
        after: int = -1,
        max_s: float = 0.0,
        map_after: int | None = None,
        follow: bool = True,
    ) -> StreamingResponse:
        """Server-sent events: ``status``, ``pose`` (seq, stamp, pose or error), ``mapdelta`` (the live map's
        change), ``map`` (a new checkpoint), ``deleted``."""
        await authorize(request, sid)
        last_event = request.headers.get("last-event-id")
        if last_event is not None and last_event.isdigit():
            after = int(last_event)
        after = max(-1, min(after, 2**31 - 1))
        map_after = after if map_after is None else max(-1, min(map_after, 2**31 - 1))
        stream = event_stream(db, sid, request, after, max_s, map_after=map_after, follow=follow)
        return StreamingResponse(
            stream,
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    mount_viewer(app, settings.node_modules or find_node_modules())
    app.add_middleware(BodyLimitMiddleware, max_bytes=limits.max_body_bytes)
    return app


def _migrate_when_up(db: Database, migrated: threading.Event, stopping: threading.Event) -> None:
    """Retry the start-up migration until the database answers (or the app stops)."""
    while not stopping.wait(MIGRATE_RETRY_S):
        try:
            db.migrate(retries=1)
        except ServiceError as err:
            log.debug("database still unavailable: %s", err)
            continue
        log.warning("database %s is up and migrated: ready", db.safe_url())
        migrated.set()
        return


def add_artefact_route(
    app: FastAPI, name: str, authorize: Any, limit_requests: Any, artefacts: ArtefactCache
) -> None:
    async def download(sid: str, request: Request) -> Response:
        limit_requests(request)
        info = await authorize(request, sid)
        if name == "mesh.ply" and info.kind != "depth":
            raise UploadError("mesh.ply exists for depth sessions only", 404)
        if name in ("map.pgm", "map.png", "map.yaml") and info.kind != "lidar2d":
            raise UploadError(f"{name} exists for lidar2d sessions only (use map.ply)", 404)
        try:
            seq, data = await run_in_threadpool(artefacts.get, sid, name)
        except (UploadError, LidarSlamError, OperationalError, DBAPIError, PoolTimeoutError):
            raise
        except Exception as err:  # a pipeline state that cannot be rendered (e.g. a nonsensical config value)
            log.exception("rendering %s of session %s failed", name, sid)
            raise UploadError(
                f"{name} cannot be rendered from this session's state: {type(err).__name__}: {err}", 409
            ) from err
        return Response(data, media_type=MEDIA_TYPES[name], headers={"X-Checkpoint-Seq": str(seq)})

    app.add_api_route(
        f"/api/v1/sessions/{{sid}}/{name}",
        download,
        methods=["GET"],
        tags=["results"],
        name=f"download_{name}",
    )


async def event_stream(
    db: Database,
    sid: str,
    request: Request,
    after: int,
    max_s: float,
    *,
    map_after: int,
    follow: bool = True,
) -> AsyncIterator[bytes]:
    """``status`` once, then as they are committed: ``pose`` per frame after ``after``, ``mapdelta`` per commit
    group after ``map_after`` (the live map's change, see :mod:`lidarslam.service.live_map`), ``map`` per new
    checkpoint (downloads changed). ``follow=False`` ends the stream once everything committed so far was sent
    (a client's catch-up request)."""
    start = time.monotonic()
    last_ckpt: int | None = None
    last_beat = last_check = start
    status = await run_in_threadpool(store.session_status, db, sid)
    yield sse("status", json.dumps(status))
    while True:
        if await request.is_disconnected():
            return
        if max_s > 0 and time.monotonic() - start > max_s:
            return
        try:
            rows, deltas, ckpt = await run_in_threadpool(_poll_events, db, sid, after, map_after)
        except (OperationalError, DBAPIError):
            yield b": database unavailable, retrying\n\n"
            await asyncio.sleep(1.0)
            continue
        for row in rows:
            after = row["seq"]
            yield sse("pose", json.dumps(row), event_id=row["seq"])
        for seq, body in deltas:
            map_after = seq
            yield b"event: mapdelta\ndata: " + body + b"\n\n"
        if ckpt is not None and ckpt != last_ckpt:
            last_ckpt = ckpt
            yield sse("map", json.dumps({"checkpoint_seq": ckpt}))
        if time.monotonic() - last_beat > 10:
            last_beat = time.monotonic()
            yield b": keep-alive\n\n"
        if not rows and not deltas:
            if not follow:
                return
            if time.monotonic() - last_check > 2.0:
                last_check = time.monotonic()
                if await run_in_threadpool(store.get_session, db, sid) is None:
                    yield sse("deleted", json.dumps({"id": sid}))
                    return
            await asyncio.sleep(EVENT_POLL_S)


def _poll_events(
    db: Database, sid: str, after: int, map_after: int
) -> tuple[list[dict[str, Any]], list[tuple[int, bytes]], int | None]:
    """One poll of the event stream (one thread hop): poses, live map deltas, the checkpoint seq."""
    return (
        store.poses_after(db, sid, after, 500),
        store.map_updates_after(db, sid, map_after, 50),
        store.checkpoint_seq(db, sid),
    )


def sse(event: str, data: str, event_id: int | None = None) -> bytes:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {event}\ndata: {data}\n\n".encode()
