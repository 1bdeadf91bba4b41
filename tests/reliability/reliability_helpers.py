"""Helpers of the reliability tests and the soak: simulated scans, a server subprocess on loopback, a
throw-away PostgreSQL cluster, memory of a process."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
ADMIN = "reliability-admin-token"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def sim_scans(n: int, seed: int = 0) -> tuple[Any, list[Any]]:
    """(sensor, scans): a simulated RPLIDAR A2 driving through the office world, with odometry."""
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = sensors.RPLIDAR_A2
    return sensor, simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(seed))


def lidar_session_body(sensor: Any, name: str = "") -> dict[str, Any]:
    return {
        "kind": "lidar2d",
        "name": name,
        "angles": np.asarray(sensor.angles).tolist(),
        "range_min": sensor.range_min,
        "range_max": sensor.range_max,
        "rate_hz": sensor.rate_hz,
    }


def scan_binary(seq: int, scan: Any) -> bytes:
    """The LS2D binary body of one scan (with odometry)."""
    from lidarslam.service.codec import ScanUpload

    odom = tuple(scan.odom.as_vector()) if scan.odom is not None else None
    return ScanUpload(seq, float(scan.stamp), scan.ranges.astype(np.float32), None, odom).encode()  # type: ignore[arg-type]


def binary_headers(token: str) -> dict[str, str]:
    return {**auth(token), "Content-Type": "application/octet-stream"}


def rss_mb(pid: int | None = None) -> float:
    import psutil

    return float(psutil.Process(pid or os.getpid()).memory_info().rss) / 2**20


# ---------------------------------------------------------------- a server subprocess


@dataclass
class ServerProcess:
    proc: subprocess.Popen[bytes]
    url: str
    port: int
    log: Path

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def start_server(db_url: str, workdir: Path, *, port: int | None = None, worker: bool = False,
                 extra: tuple[str, ...] = (), env: dict[str, str] | None = None) -> ServerProcess:  # fmt: skip
    """``lidarslam serve`` on a loopback port (no worker unless asked), waiting until /healthz answers."""
    import httpx

    port = port or free_port()
    log = workdir / f"server-{port}-{time.monotonic_ns()}.log"
    cmd = [PYTHON, "-m", "lidarslam.cli.main", "serve", "--port", str(port), "--db", db_url,
           "--admin-token", ADMIN, *(() if worker else ("--no-worker",)), *extra]  # fmt: skip
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=workdir, env={**os.environ, **(env or {})}
        )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return ServerProcess(proc, url, port, log)
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"server did not start: {log.read_text()[-2000:]}")


def start_worker(db_url: str, workdir: Path, *, checkpoint_every: int = 5) -> subprocess.Popen[bytes]:
    log = (workdir / f"worker-{time.monotonic_ns()}.log").open("wb")
    cmd = [PYTHON, "-m", "lidarslam.cli.main", "worker", "--db", db_url, "--checkpoint-every", str(checkpoint_every)]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=workdir)


# ---------------------------------------------------------------- PostgreSQL


def find_pg_bin() -> Path | None:
    """The folder with initdb and pg_ctl (PATH, then Debian's /usr/lib/postgresql/N/bin)."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(found).parent
    for candidate in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (candidate / "initdb").is_file():
            return candidate
    return None


def _as_pg_user() -> list[str]:
    """PostgreSQL refuses to run as root: run its tools as the ``postgres`` user then."""
    return ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []


@dataclass
class PgCluster:
    bin: Path
    data: Path
    port: int

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def pg_ctl(self, *args: str) -> None:
        subprocess.run([*_as_pg_user(), str(self.bin / "pg_ctl"), "-D", str(self.data), "-w", "-t", "60", *args],
                       check=True, capture_output=True)  # fmt: skip

    def start(self) -> None:
        self.pg_ctl("-o", f"-p {self.port} -k {self.data} -c listen_addresses=127.0.0.1 -c fsync=on",
                    "-l", str(self.data / "log"), "start")  # fmt: skip

    def stop(self, mode: str = "fast") -> None:
        self.pg_ctl("-m", mode, "stop")

    def fresh_database(self, name: str) -> str:
        """A new empty database on the cluster; returns its URL."""
        import psycopg

        with psycopg.connect(f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres", autocommit=True) as c:
            c.execute(f'DROP DATABASE IF EXISTS "{name}"')
            c.execute(f'CREATE DATABASE "{name}"')
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{name}"


@contextlib.contextmanager
def pg_cluster() -> Iterator[PgCluster | None]:
    """A throw-away PostgreSQL cluster on a loopback port (trust auth), or None when PostgreSQL is absent."""
    pg_bin = find_pg_bin()
    if pg_bin is None:
        yield None
        return
    data = Path(tempfile.mkdtemp(prefix="lidarslam-pg-"))
    if os.geteuid() == 0:
        shutil.chown(data, "postgres", "postgres")
    subprocess.run([*_as_pg_user(), str(pg_bin / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres",
                    "--no-sync"], check=True, capture_output=True)  # fmt: skip
    cluster = PgCluster(pg_bin, data, free_port())
    cluster.start()
    try:
        yield cluster
    finally:
        with contextlib.suppress(Exception):
            cluster.stop("immediate")
        shutil.rmtree(data, ignore_errors=True)


# ---------------------------------------------------------------- crash cycles

SINGLE_THREADED = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def spawn_worker(
    db_url: str, workdir: Path, *, checkpoint_every: int = 5, lease_s: float = 1.0
) -> subprocess.Popen[bytes]:
    """``lidarslam worker`` as a subprocess (single-threaded numerics, as the command enforces)."""
    log = (workdir / f"worker-{time.monotonic_ns()}.log").open("wb")
    cmd = [PYTHON, "-m", "lidarslam.cli.main", "worker", "--db", db_url, "--checkpoint-every", str(checkpoint_every),
           "--lease-s", str(lease_s)]  # fmt: skip
    return subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, cwd=workdir, env={**os.environ, **SINGLE_THREADED}
    )


def store_session(db_url: str, scans: list[Any], sensor: Any) -> str:
    """A lidar2d session holding every scan as an acknowledged frame (through the store, as the API does)."""
    from lidarslam.service import store
    from lidarslam.service.codec import SCAN_ENCODING
    from lidarslam.service.db import Database

    db = Database(db_url)
    db.migrate()
    params = {k: v for k, v in lidar_session_body(sensor).items() if k not in ("kind", "name")}
    sid, _token = store.create_session(db, "lidar2d", params, "crash", max_sessions=10**6, token_ttl_s=None)
    for i, scan in enumerate(scans):
        store.store_frame(db, sid, i, float(scan.stamp), SCAN_ENCODING, scan_binary(i, scan))
    db.dispose()
    return sid


def processed_poses(db_url: str, sid: str) -> dict[int, tuple[Any, Any]]:
    """seq -> (pose JSON, error) of every processed frame."""
    from sqlalchemy import select

    from lidarslam.service.db import Database
    from lidarslam.service.models import PoseRow

    db = Database(db_url)
    try:
        with db.read() as s:
            rows = s.execute(
                select(PoseRow.seq, PoseRow.pose_json, PoseRow.error).where(PoseRow.session_id == sid)
            ).all()
    finally:
        db.dispose()
    out: dict[int, tuple[Any, Any]] = {}
    for r in rows:
        assert r.seq not in out, f"frame {r.seq} processed twice"
        out[r.seq] = (r.pose_json, r.error)
    return out


def count_processed(db_url: str, sid: str) -> int:
    import sqlite3

    if db_url.startswith("sqlite:///"):
        with contextlib.closing(sqlite3.connect(db_url[len("sqlite:///") :], timeout=30)) as con:
            return int(con.execute("SELECT count(*) FROM poses WHERE session_id = ?", (sid,)).fetchone()[0])
    return len(processed_poses(db_url, sid))


def run_worker_to_end(db_url: str, sid: str, n: int, workdir: Path, timeout_s: float = 300) -> None:
    worker = spawn_worker(db_url, workdir)
    try:
        deadline = time.monotonic() + timeout_s
        while count_processed(db_url, sid) < n:
            if time.monotonic() > deadline or worker.poll() is not None:
                raise RuntimeError(f"worker stalled at {count_processed(db_url, sid)}/{n} frames")
            time.sleep(0.05)
    finally:
        worker.kill()
        worker.wait()


def crash_cycles(db_url: str, sid: str, n: int, workdir: Path, kills: int, seed: int) -> int:
    """Process the session with ``kills`` SIGKILLs of the worker at seeded random moments (each when a seeded
    number of frames is done, plus a random delay to land mid-frame, mid-commit or mid-checkpoint), restarting
    it after each; returns how many kills landed before the session was done."""
    import random

    rng = random.Random(seed)
    targets = sorted(rng.randrange(1, n) for _ in range(kills))
    landed = 0
    for target in targets:
        worker = spawn_worker(db_url, workdir)
        deadline = time.monotonic() + 120
        while count_processed(db_url, sid) < target and worker.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.05))
        if count_processed(db_url, sid) < n:
            landed += 1
        worker.send_signal(signal.SIGKILL)
        worker.wait()
    run_worker_to_end(db_url, sid, n, workdir)
    return landed
