"""Frame uploads: ``POST /api/v1/sessions/{id}/frames`` stores a frame before acknowledging it (a re-sent sequence
number is acknowledged again, with ``X-Duplicate: 1``, and not stored twice); ``.../skip`` declares one lost."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from lidarslam.service import store
from lidarslam.service.api.access import Access
from lidarslam.service.api.bodies import parse_upload
from lidarslam.service.api.schemas import FRAME_BODY, FrameAck, SkipFrame
from lidarslam.service.codec import DEPTH_ENCODING, SCAN_ENCODING, ScanUpload, UploadError
from lidarslam.service.ingest import Ack, FrameWriter
from lidarslam.service.pipelines import SKIP_ENCODING
from lidarslam.service.security import RateLimiter
from lidarslam.service.settings import Limits


def frames_router(access: Access, writer: FrameWriter, limits: Limits) -> APIRouter:
    router = APIRouter(prefix="/api/v1/sessions/{sid}", tags=["frames"])
    uploads = RateLimiter(limits.upload_rate_per_s, limits.upload_burst)  # per session

    @router.post("/frames", response_model=FrameAck, openapi_extra=FRAME_BODY)
    async def upload_frame(sid: str, request: Request) -> JSONResponse:
        info = await access.authorize(request, sid)
        wait = uploads.allow(sid)
        if wait > 0:
            raise UploadError(f"upload rate limit of session {sid} reached; retry in {wait:.2f} s", 429)
        upload = await parse_upload(request, info, limits)
        encoding = SCAN_ENCODING if isinstance(upload, ScanUpload) else DEPTH_ENCODING
        return acknowledge(await writer.store(sid, upload.seq, upload.stamp, encoding, upload.encode()))

    @router.post("/skip", response_model=FrameAck)
    async def skip_frame(sid: str, body: SkipFrame, request: Request) -> JSONResponse:
        """Declare a sequence number lost for good, so the worker goes on past the gap (recorded as an error)."""
        await access.authorize(request, sid)
        if body.seq > limits.max_seq:
            raise UploadError(f"seq {body.seq} is out of range [0, {limits.max_seq}]", 422, "seq")
        # A skip fills a gap: at most one past the highest frame stored (a skip far ahead is a frame that can never
        # be reached, pending for good).
        top = await run_in_threadpool(store.highest_seq, access.db, sid)
        if body.seq > top + 1:
            raise UploadError(f"seq {body.seq} is beyond the frames received (the highest is {top}): a skip declares"
                              f" a frame before the next one sent lost, so at most {top + 1}", 422, "seq")  # fmt: skip
        return acknowledge(await writer.store(sid, body.seq, 0.0, SKIP_ENCODING, b""))

    return router


def acknowledge(ack: Ack) -> JSONResponse:
    headers = {"X-Duplicate": "1"} if ack.duplicate else None
    return JSONResponse(ack.body(), status_code=200, headers=headers)
