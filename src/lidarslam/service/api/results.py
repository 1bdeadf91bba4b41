"""Results: the committed poses (``GET .../poses``) and the downloads rendered from the latest checkpoint
(``trajectory.tum``, ``map.ply``, ``map.pgm``/``map.png``/``map.yaml`` for 2D, ``mesh.ply`` for depth)."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.concurrency import run_in_threadpool

from lidarslam.errors import LidarSlamError
from lidarslam.service import store
from lidarslam.service.api.access import Access
from lidarslam.service.api.schemas import clamp_seq
from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.render import MEDIA_TYPES, ArtefactCache

log = logging.getLogger("lidarslam.service")


def results_router(db: Database, access: Access, artefacts: ArtefactCache) -> APIRouter:
    router = APIRouter(prefix="/api/v1/sessions/{sid}", tags=["results"])

    @router.get("/poses")
    async def poses(sid: str, request: Request, after: int = -1, limit: int = 1000) -> dict[str, Any]:
        access.limit_requests(request)
        await access.authorize(request, sid)
        limit = max(1, min(limit, 10_000))
        after = clamp_seq(after)
        return {"poses": await run_in_threadpool(store.poses_after, db, sid, after, limit)}

    for artefact in MEDIA_TYPES:
        add_artefact_route(router, artefact, access, artefacts)
    return router


def add_artefact_route(router: APIRouter, name: str, access: Access, artefacts: ArtefactCache) -> None:
    """``GET .../{name}``: the artefact of the session's latest checkpoint (its seq in ``X-Checkpoint-Seq``)."""

    async def download(sid: str, request: Request) -> Response:
        access.limit_requests(request)
        info = await access.authorize(request, sid)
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

    router.add_api_route(f"/{name}", download, methods=["GET"], name=f"download_{name}")
