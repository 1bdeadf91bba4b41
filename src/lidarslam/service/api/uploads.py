"""Capture archive uploads (the viewer's drop zone): ``POST /api/v1/uploads`` creates one, ``PUT
/api/v1/uploads/{id}?offset=N`` sends its bytes in order, ``GET`` says how many arrived (a reloaded page continues
there) and, once all did, how far the frames are fed into the session; ``DELETE`` forgets it. The work is in
:mod:`lidarslam.service.uploads`."""

from __future__ import annotations

import contextlib
import logging
import re
import shutil
from dataclasses import dataclass
from functools import partial
from typing import Any

from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidarslam.service import store, uploads
from lidarslam.service.api.access import Access
from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.ingest import FrameWriter
from lidarslam.service.security import bearer_token, is_admin
from lidarslam.service.settings import Limits, UploadLimits

UPLOAD_ID = re.compile(r"^[0-9a-f]{32}$")
log = logging.getLogger("lidarslam.service")


class CreateUpload(BaseModel):
    """Body of ``POST /api/v1/uploads``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., min_length=1, max_length=200, description="the file's name (a folder is zipped first)")
    size: int = Field(..., ge=1, description="bytes of the whole file")
    sha256: str | None = Field(None, pattern="^[0-9a-f]{64}$", description="hex digest, checked once all arrived")


def client_host(request: Request) -> str:
    """The address the request came from (the session's client), ``unknown`` when the server does not know it."""
    return request.client.host if request.client else "unknown"


async def authorize_upload(db: Database, access: Access, request: Request, uid: str) -> uploads.UploadInfo:
    """The upload ``uid``, when the request's bearer token is its token or the admin token (else 401, 403, 404)."""
    if not UPLOAD_ID.match(uid):
        raise UploadError("upload id must be 32 lowercase hex digits", 404, "id")
    token = bearer_token(request.headers.get("authorization"))
    if token is None:
        raise StarletteHTTPException(401, "missing Authorization: Bearer TOKEN", {"WWW-Authenticate": "Bearer"})
    info = await run_in_threadpool(uploads.get_upload, db, uid)
    admin = is_admin(token, access.admin_sha)
    if info is None:
        if admin:
            raise UploadError(f"upload {uid} does not exist", 404, "id")
        raise UploadError("this token does not grant access to this upload", 403)
    if not admin and not store.token_matches(token, info.token_sha256):
        raise UploadError("this token does not grant access to this upload", 403)
    return info


@dataclass(frozen=True)
class UploadFinisher:
    """What an upload whose every byte arrived goes through: check, unpack, read, open the session and start
    feeding it (or refuse, 4xx)."""

    db: Database
    writer: FrameWriter
    limits: Limits
    upload_limits: UploadLimits

    def __call__(self, info: uploads.UploadInfo, client: str) -> None:
        db = self.db
        try:
            prepared = uploads.prepare(db, info, self.upload_limits)
        except UploadError as err:
            uploads.fail(db, info.id, str(err))
            raise
        except (OSError, ValueError, KeyError, IndexError, TypeError, RuntimeError) as err:
            # A reader that broke on this input instead of raising ReaderError: still the upload's fault, and
            # refused once (not 500 at every later GET).
            log.exception("upload %s: reading %s failed", info.id, info.name)
            message = f"{info.name}: the capture could not be read ({type(err).__name__}: {err})"
            uploads.fail(db, info.id, message)
            raise UploadError(message, 422, "archive") from err
        try:
            sid = uploads.open_capture_session(db, info, prepared.capture, client, self.limits)
            feeder = uploads.Feeder(db, self.writer, info.id, sid, prepared)
        except BaseException as err:
            shutil.rmtree(prepared.folder, ignore_errors=True)
            if isinstance(err, UploadError):
                uploads.fail(db, info.id, str(err))
            raise
        feeder.thread.start()


def uploads_router(db: Database, access: Access, writer: FrameWriter, limits: Limits,
                   upload_limits: UploadLimits) -> APIRouter:  # fmt: skip
    router = APIRouter(prefix="/api/v1/uploads", tags=["uploads"])
    chunk_bytes = min(upload_limits.chunk_bytes, limits.max_body_bytes)
    finish = UploadFinisher(db, writer, limits, upload_limits)
    authorize = partial(authorize_upload, db, access)

    @router.post("", status_code=201)
    async def create_upload(body: CreateUpload, request: Request) -> dict[str, Any]:
        access.limit_requests(request)
        if body.size > upload_limits.max_archive_bytes:
            raise UploadError(f"{body.name}: {body.size} bytes, more than the limit of "
                              f"{upload_limits.max_archive_bytes} bytes an upload", 413, "size")  # fmt: skip
        client = client_host(request)
        uid, token = await run_in_threadpool(
            uploads.create_upload, db, body.name, body.size, body.sha256, client, upload_limits
        )
        info = await run_in_threadpool(uploads.get_upload, db, uid)
        assert info is not None
        return {**info.body(chunk_bytes), "token": token}

    @router.get("/{uid}")
    async def upload_status(uid: str, request: Request) -> dict[str, Any]:
        access.limit_requests(request)
        info = await authorize(request, uid)
        if info.state == uploads.FEEDING and await run_in_threadpool(
            uploads.resume_if_stale, db, writer, uid, upload_limits
        ):
            info = await authorize(request, uid)
        complete = info.state == uploads.RECEIVING and info.received == info.size
        if complete and await run_in_threadpool(
            partial(uploads.claim, db, uid, stale_s=upload_limits.stale_s, state=uploads.RECEIVING)
        ):  # every byte came but the server stopped before it opened the session: open it now
            client = client_host(request)
            with contextlib.suppress(UploadError):  # a refusal: the body below says 'failed' and why
                await run_in_threadpool(finish, info, client)
            info = await authorize(request, uid)
        return info.body(chunk_bytes)

    @router.put("/{uid}")
    async def put_chunk(
        uid: str, request: Request, offset: int = Query(..., ge=0, description="where the body's bytes go")
    ) -> dict[str, Any]:
        access.limit_requests(request)
        await authorize(request, uid)
        data = await request.body()
        info = await run_in_threadpool(uploads.put_chunk, db, uid, offset, data)
        if info.received == info.size:
            client = client_host(request)
            await run_in_threadpool(finish, info, client)
            info = await authorize(request, uid)
        return info.body(chunk_bytes)

    @router.delete("/{uid}")
    async def delete_upload(uid: str, request: Request) -> dict[str, Any]:
        info = await authorize(request, uid)
        if info.state == uploads.FEEDING:
            raise UploadError(f"upload {uid} is feeding session {info.session_id}; delete the session instead", 409)
        await run_in_threadpool(uploads.delete_upload, db, uid)
        return {"deleted": uid}

    return router
