"""Service test helpers: a simulated 2D capture, apps on temporary SQLite files, a live uvicorn server."""

from __future__ import annotations

import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lidarslam.service.settings import Limits, Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def sim_scans(n: int = 30, seed: int = 0) -> tuple[Any, list[Any]]:
    """(sensor, scans) of a simulated RPLIDAR A2 driving through the office world, with odometry."""
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = sensors.RPLIDAR_A2
    return sensor, simulate_sequence(
        worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(seed)
    )


def lidar_session_body(sensor: Any) -> dict[str, Any]:
    return {
        "kind": "lidar2d",
        "angles": np.asarray(sensor.angles).tolist(),
        "range_min": sensor.range_min,
        "range_max": sensor.range_max,
        "rate_hz": sensor.rate_hz,
    }


def scan_json(seq: int, scan: Any) -> dict[str, Any]:
    return {
        "seq": seq,
        "stamp": scan.stamp,
        "ranges": [float(v) if np.isfinite(v) else None for v in scan.ranges],
        "odom": list(scan.odom.as_vector()) if scan.odom is not None else None,
    }


DEPTH_CONTENT_TYPE = "application/x-lidarslam-depth"


def depth_session_body(frame: Any) -> dict[str, Any]:
    """A depth session's creation body for frames like ``frame`` (its size and intrinsics)."""
    K = frame.K
    h, w = frame.shape
    return {"kind": "depth", "width": w, "height": h,
            "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}}  # fmt: skip


def depth_upload(seq: int, frame: Any, *, confidence: bool = True, imu: Any = None) -> Any:
    """The frame as a binary depth upload: millimetres (NaN -> 0), its confidence unless ``confidence=False``,
    and an IMU chunk when given."""
    from lidarslam.service.codec import DepthUpload

    mm = np.round(np.nan_to_num(frame.depth, nan=0.0) * 1000).astype(np.uint16)
    return DepthUpload(seq, frame.stamp, mm, 0.001, frame.confidence if confidence else None, None, None, imu)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(
        db_url=f"sqlite:///{tmp_path / 'service.db'}", admin_token="admin-secret", checkpoint_every=5
    )


@dataclass
class LiveServer:
    url: str
    settings: Settings
    app: Any


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    """uvicorn on a free loopback port with a worker thread beside it (``serve --worker-mode thread``)."""
    import uvicorn

    from lidarslam.service.app import create_app
    from lidarslam.service.worker import run_worker_forever

    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'live.db'}",
        admin_token="admin-secret",
        checkpoint_every=5,
        checkpoint_interval_s=0.3,
        limits=Limits(),
    )
    app = create_app(settings)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    stop = threading.Event()
    worker = threading.Thread(target=run_worker_forever, args=(settings, stop), daemon=True)
    worker.start()
    deadline = time.monotonic() + 10
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield LiveServer(f"http://127.0.0.1:{port}", settings, app)
    stop.set()
    server.should_exit = True
    thread.join(timeout=5)
    worker.join(timeout=5)


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A throw-away PostgreSQL cluster for the module (tests/service/pg_cluster.py); skipped when none starts."""
    from pg_cluster import PgCluster

    try:
        pg = PgCluster()
    except (RuntimeError, subprocess.SubprocessError) as err:
        pytest.skip(f"cannot start a PostgreSQL cluster: {err}")
    yield pg
    pg.destroy()
