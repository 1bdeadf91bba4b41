"""``GET /healthz`` (the process answers) and ``GET /readyz`` (the database answers and is migrated)."""

from __future__ import annotations

import threading

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from lidarslam.service.api.errors import database_unavailable, error_response
from lidarslam.service.db import Database


def health_router(db: Database, migrated: threading.Event) -> APIRouter:
    """``migrated`` is set once the start-up migration succeeded (it may be retried in the background)."""
    router = APIRouter(tags=["health"])

    @router.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @router.get("/readyz")
    async def readyz(request: Request) -> JSONResponse:
        corrupt = getattr(request.app.state, "corrupt", None)
        if corrupt:
            return error_response(503, corrupt)  # no Retry-After: it does not clear by itself
        ok = migrated.is_set() and await run_in_threadpool(db.schema_ready)
        if not ok:
            return database_unavailable("database not reachable or not migrated")
        return JSONResponse({"status": "ready", "database": db.dialect})

    return router
