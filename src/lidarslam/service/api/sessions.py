"""Sessions: create one, its status, a new token, delete it; the admin's list of all and clear everything."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from lidarslam.service import store
from lidarslam.service.api.access import Access
from lidarslam.service.api.schemas import CreateSession, SessionCreated
from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.in_map import take_base_map
from lidarslam.service.pipelines import PipelineUnavailableError, new_pipeline, validate_params
from lidarslam.service.render import ArtefactCache
from lidarslam.service.settings import Limits

log = logging.getLogger("lidarslam.service")


def open_session(
    db: Database, body: CreateSession, client: str, limits: Limits, *, token_sha256: str | None = None
) -> tuple[str, str]:
    """A new session from its creation body, checked as ``POST /api/v1/sessions`` checks it: (id, token). A
    session in a map (``body.map``, whose access the caller checked) takes its copy of the map here."""
    raw = body.model_dump(exclude_none=True, exclude={"kind", "name", "token_ttl_s", "map", "map_mode"})
    params = validate_params(body.kind, raw, max_beams=limits.max_beams, max_pixels=limits.max_image_pixels)
    base = None
    if body.map is not None:
        mode = body.map_mode or "localize"
        map_kind = store.session_kind(db, body.map)
        if map_kind is None:  # deleted since its token was checked
            raise UploadError(f"map session {body.map} does not exist", 404, "map")
        base = take_base_map(body.map, body.kind, mode, store.load_checkpoint(db, body.map), map_kind)
        params.update(map=body.map, map_mode=mode)
    elif body.map_mode is not None:
        raise UploadError("map_mode needs map: the id of the session whose map this one is created in", 422,
                          "map_mode")  # fmt: skip
    try:
        new_pipeline(body.kind, params, base)  # the config must build a pipeline (in the map, when given)
    except PipelineUnavailableError as err:
        log.warning("%s; frames will wait for a worker that has it", err)
    return store.create_session(
        db,
        body.kind,
        params,
        body.name,
        max_sessions=limits.max_sessions,
        token_ttl_s=body.token_ttl_s,
        client=client,
        max_per_client=limits.max_sessions_per_client,
        idle_s=limits.session_idle_s,
        token_sha256=token_sha256,
        base_map=base,
    )


def sessions_router(db: Database, access: Access, artefacts: ArtefactCache, limits: Limits) -> APIRouter:
    router = APIRouter(prefix="/api/v1/sessions", tags=["sessions"])

    @router.post("", status_code=201, response_model=SessionCreated)
    async def create_session(body: CreateSession, request: Request) -> SessionCreated:
        access.limit_requests(request)
        client = request.client.host if request.client else "unknown"
        if body.map is not None:  # reading the map session's map: as for downloading it
            await access.authorize_map(request, body.map)
        sid, token = await run_in_threadpool(open_session, db, body, client, limits)
        return SessionCreated(id=sid, token=token, kind=body.kind)

    @router.get("")
    async def list_sessions(request: Request) -> dict[str, Any]:
        access.limit_requests(request)
        access.require_admin(request)
        return {"sessions": await run_in_threadpool(store.list_sessions, db)}

    @router.delete("")
    async def clear_sessions(request: Request) -> dict[str, Any]:
        access.require_admin(request)
        count = await run_in_threadpool(store.clear_all, db)
        access.forget()
        artefacts.forget()
        return {"deleted": count}

    @router.get("/{sid}")
    async def session_status(sid: str, request: Request) -> dict[str, Any]:
        access.limit_requests(request)
        await access.authorize(request, sid)
        status = await run_in_threadpool(store.session_status, db, sid)
        if status is None:
            raise UploadError(f"session {sid} does not exist", 404, "id")
        return status

    @router.delete("/{sid}")
    async def delete_session(sid: str, request: Request) -> dict[str, Any]:
        await access.authorize(request, sid)
        await run_in_threadpool(store.delete_session, db, sid)
        access.forget(sid)
        artefacts.forget(sid)
        return {"deleted": sid}

    @router.post("/{sid}/token")
    async def rotate_token(sid: str, request: Request) -> dict[str, str]:
        await access.authorize(request, sid)
        token = await run_in_threadpool(store.rotate_token, db, sid)
        access.forget(sid)
        return {"id": sid, "token": token}

    return router
