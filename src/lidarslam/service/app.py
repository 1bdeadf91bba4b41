"""The HTTP API (FastAPI): ``create_app(settings)``; the protocol is documented in docs/PROTOCOL.md.

Versioned under ``/api/v1``; tokens travel as ``Authorization: Bearer TOKEN`` and are stored hashed; every
error is a JSON body ``{"error": message, "status": code}`` (plus ``field`` when one field was wrong); a database
that cannot be reached gives 503 with ``Retry-After``, never an acknowledgement without a commit.

This module only wires the parts of :mod:`lidarslam.service.api` (one router per concern) and the viewer's pages.
"""

from __future__ import annotations

import logging
import threading

from fastapi import FastAPI

from lidarslam.errors import ServiceError
from lidarslam.service.api.access import Access
from lidarslam.service.api.errors import ERRORS, add_error_handlers
from lidarslam.service.api.events import events_router
from lidarslam.service.api.frames import frames_router
from lidarslam.service.api.health import health_router
from lidarslam.service.api.notifier import StreamCapMiddleware
from lidarslam.service.api.results import results_router
from lidarslam.service.api.sessions import sessions_router
from lidarslam.service.api.uploads import uploads_router
from lidarslam.service.db import CorruptDatabaseError, Database
from lidarslam.service.ingest import FrameWriter
from lidarslam.service.render import ArtefactCache
from lidarslam.service.security import BodyLimitMiddleware
from lidarslam.service.settings import Settings, find_node_modules
from lidarslam.service.viewer import mount_viewer

log = logging.getLogger("lidarslam.service")
MIGRATE_RETRY_S = 2


def create_app(settings: Settings | None = None, *, db: Database | None = None) -> FastAPI:
    """The ASGI app. Migrates the schema at start-up unless ``settings.run_migrations`` is False."""
    settings = settings or Settings.from_env()
    db = db or Database(settings.db_url)
    migrated = threading.Event()
    stopping = threading.Event()
    if settings.run_migrations:
        db.check_integrity()  # a damaged file is refused here (CorruptDatabaseError), never served as an outage
        try:
            db.migrate()
            migrated.set()
        except CorruptDatabaseError:
            raise
        except ServiceError as err:
            # The database is down (or not yet created): serve anyway, /readyz says 503 until the schema is there.
            log.warning("%s; serving without it (readyz: not ready), retrying every %d s", err, MIGRATE_RETRY_S)
            threading.Thread(
                target=_migrate_when_up, args=(db, migrated, stopping), daemon=True, name="migrate"
            ).start()
    else:
        migrated.set()
    limits = settings.limits
    access = Access(db, settings.admin_token, limits)
    artefacts = ArtefactCache(db)
    writer = FrameWriter(db)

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

    add_error_handlers(app)
    app.include_router(health_router(db, migrated))
    app.include_router(sessions_router(db, access, artefacts, limits))
    app.include_router(frames_router(access, writer, limits))
    app.include_router(results_router(db, access, artefacts))
    events = events_router(db, access, limits)
    app.include_router(events)
    app.state.notifier = events.notifier  # type: ignore[attr-defined]
    app.include_router(uploads_router(db, access, writer, limits, settings.uploads))
    mount_viewer(app, settings.node_modules or find_node_modules())
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=limits.max_body_bytes,
        body_idle_s=limits.body_idle_s,
        body_timeout_s=limits.body_timeout_s,
        admit=access.admit,
        max_json_bytes=limits.max_json_body_bytes,
        json_why=f"{limits.max_json_values} values of {limits.json_value_bytes} bytes, the most a JSON scan of "
        f"{limits.max_beams} beams holds; send larger frames as application/octet-stream",
    )
    app.add_middleware(StreamCapMiddleware, notifier=app.state.notifier)  # outermost: before the body limits
    return app


def _migrate_when_up(db: Database, migrated: threading.Event, stopping: threading.Event) -> None:
    """Retry the start-up migration until the database answers (or the app stops)."""
    while not stopping.wait(MIGRATE_RETRY_S):
        try:
            db.check_integrity()  # it was down at start: checked now
            db.migrate(retries=1)
        except CorruptDatabaseError as err:
            log.error("%s; not serving it (readyz stays not ready)", err)
            return
        except ServiceError as err:
            log.debug("database still unavailable: %s", err)
            continue
        log.warning("database %s is up and migrated: ready", db.safe_url())
        migrated.set()
        return
