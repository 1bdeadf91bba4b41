"""Every error as a JSON body ``{"error": message, "status": code}`` (plus ``field`` when one field was wrong).

:func:`add_error_handlers` maps, in one place, what the routes raise to 4xx (or 503 for a database that cannot be
reached, with ``Retry-After``: never an acknowledgement without a commit).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidarslam.errors import LidarSlamError
from lidarslam.service.codec import UploadError
from lidarslam.service.db import is_corruption

log = logging.getLogger("lidarslam.service")
RETRY_AFTER_S = 2


class ErrorBody(BaseModel):
    error: str
    status: int
    field: str | None = None


# The error responses every route may give, for the OpenAPI schema.
ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody} for code in (400, 401, 403, 404, 408, 409, 413, 415, 422, 429, 500, 503)
}


def error_response(
    status: int, message: str, field: str | None = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {"error": message, "status": status}
    if field is not None:
        body["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


def database_unavailable(message: str) -> JSONResponse:
    """503 with ``Retry-After``: the client should send the same request again later."""
    return error_response(503, message, headers={"Retry-After": str(RETRY_AFTER_S)})


def add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(UploadError)
    async def _upload_error(_req: Request, err: UploadError) -> JSONResponse:
        # A rate limit clears in a second; a quota (QuotaError) does not: no Retry-After, clients do not retry it.
        headers = {"Retry-After": "1"} if err.status == 429 and getattr(err, "retry", True) else None
        extra = getattr(err, "headers", None)  # a 401 naming its field still says how to authenticate
        if extra:
            headers = {**(headers or {}), **extra}
        return error_response(err.status, str(err), err.field, headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_req: Request, err: StarletteHTTPException) -> JSONResponse:
        return error_response(err.status_code, str(err.detail), headers=getattr(err, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_req: Request, err: RequestValidationError) -> JSONResponse:
        problems = [f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in err.errors()[:10]]
        return error_response(422, "invalid request: " + "; ".join(problems))

    @app.exception_handler(IntegrityError)
    async def _integrity_error(_req: Request, err: IntegrityError) -> JSONResponse:
        log.warning("conflict: %s", err)
        return error_response(409, "conflicting write (the session was deleted or changed concurrently)")

    @app.exception_handler(OperationalError)
    @app.exception_handler(DBAPIError)
    @app.exception_handler(PoolTimeoutError)
    async def _db_error(req: Request, err: Exception) -> JSONResponse:
        if is_corruption(err):  # not an outage: retrying does not help, and /readyz says not ready from now on
            req.app.state.corrupt = f"database is corrupt: {req.app.state.db.location()}"
            log.error("%s: %s", req.app.state.corrupt, err)
            return error_response(500, f"{req.app.state.corrupt}; nothing was stored")
        log.warning("database unavailable: %s", err)
        return database_unavailable("database unavailable; nothing was stored, retry later")

    @app.exception_handler(LidarSlamError)
    async def _slam_error(_req: Request, err: LidarSlamError) -> JSONResponse:
        return error_response(409, f"cannot produce this yet: {err}")
