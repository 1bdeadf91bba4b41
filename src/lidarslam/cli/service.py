"""``lidarslam serve``, ``lidarslam worker``, ``lidarslam replay``, ``lidarslam capture rplidar``."""

from __future__ import annotations

import errno
import ipaddress
import json
import logging
import os
import secrets
import socket
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import typer

from lidarslam.cli.app import PLAIN_HELP, app
from lidarslam.errors import ServiceError

SINGLE_THREADED = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
capture_app = typer.Typer(help="Stream a live sensor to the mapping service.", **PLAIN_HELP)
app.add_typer(capture_app, name="capture")


def _absolute_sqlite(url: str) -> str:
    """sqlite:///relative.db -> sqlite:////abs/relative.db, so the worker process opens the same file."""
    prefix = "sqlite:///"
    if url.startswith(prefix) and not url.startswith(prefix + "/") and ":memory:" not in url:
        return prefix + str(Path(url[len(prefix) :]).resolve())
    return url


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@app.command("serve", short_help="Run the mapping service: HTTP API, live viewer, a worker.")
def serve(
    host: str = typer.Option("127.0.0.1", help="Bind address (loopback unless --allow-remote)."),
    port: int = typer.Option(8000, min=0, max=65535, help="TCP port (0: any free one, printed)."),
    db: str = typer.Option(None, "--db", help="Database URL (default sqlite:///lidarslam.db or $LIDARSLAM_DB)."),
    allow_remote: bool = typer.Option(False, "--allow-remote", help="Allow binding a non-loopback address."),
    no_worker: bool = typer.Option(False, "--no-worker", help="Do not run a worker beside the server."),
    worker_mode: str = typer.Option("process", help="Worker beside the server: 'process' or 'thread'."),
    admin_token: str = typer.Option(None, help="Admin token (default $LIDARSLAM_ADMIN_TOKEN, else a random one)."),
    demo: bool = typer.Option(False, "--demo", help="Feed a demo session with a simulated 2D capture at 10 Hz."),
) -> None:
    """Run the mapping service (HTTP API, viewer and by default a worker)."""
    import uvicorn

    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings
    from lidarslam.service.supervisor import WorkerSupervisor
    from lidarslam.service.worker import run_worker_forever

    if not allow_remote and not _is_loopback(host):
        raise ServiceError(
            f"refusing to bind {host}: not a loopback address; pass --allow-remote to expose the service"
        )
    sock = bind_port(host, port)  # before anything is printed: a busy port is one line, not working-looking URLs
    port = sock.getsockname()[1]  # the one the system chose for --port 0
    admin = admin_token or os.environ.get("LIDARSLAM_ADMIN_TOKEN") or secrets.token_urlsafe(24)
    settings = Settings.from_env(admin_token=admin)
    settings = Settings.from_env(admin_token=admin, db_url=_absolute_sqlite(db or settings.db_url))
    _configure_logging()
    try:
        application = create_app(settings)
    except BaseException:
        sock.close()
        raise
    base = f"http://{host}:{port}" if ":" not in host else f"http://[{host}]:{port}"
    typer.echo(f"lidarslam service on {base}  (database {application.state.db.safe_url()})")
    typer.echo(f"sessions: {base}/#admin={admin}")
    stop = threading.Event()
    supervisor: WorkerSupervisor | None = None
    if not no_worker:
        if worker_mode == "thread":
            threading.Thread(target=run_worker_forever, args=(settings, stop), daemon=True, name="worker").start()
        else:
            cmd = [
                sys.executable,
                "-m",
                "lidarslam.cli.main",
                "worker",
                "--db",
                settings.db_url,
                "--parent",
                str(os.getpid()),
            ]
            supervisor = WorkerSupervisor(cmd, {**os.environ, **SINGLE_THREADED}).start()
    if demo:
        threading.Thread(target=_demo, args=(base, admin, stop), daemon=True, name="demo").start()
    server = uvicorn.Server(uvicorn.Config(application, host=host, port=port, log_level="warning",
                                           h11_max_incomplete_event_size=64 * 1024))  # fmt: skip
    try:
        server.run(sockets=[sock])
    finally:
        stop.set()
        if supervisor is not None:
            supervisor.stop()
    if not server.started:
        raise ServiceError(f"the service on {base} did not start (see the log above)")


def bind_port(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` for uvicorn to serve on; a port in use is a ServiceError naming it."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: a restart need not wait TIME_WAIT
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise ServiceError(f"port {port} on {host} is already in use (another lidarslam serve?); "
                               "choose another with --port") from err  # fmt: skip
        raise ServiceError(f"cannot listen on {host}:{port}: {err.strerror}") from err
    sock.set_inheritable(True)
    return sock


def _demo(base: str, admin: str, stop: threading.Event) -> None:
    """A simulated RPLIDAR driving through the office world, uploaded at 10 Hz."""
    import numpy as np

    from lidarslam.service.client import ServiceClient
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = sensors.RPLIDAR_A2
    path = worlds.office_path(300)
    scans = simulate_sequence(worlds.office(), sensor, path, np.random.default_rng(1))
    with ServiceClient(base, admin_token=admin, retries=20) as client:
        sid = client.create_session(
            "lidar2d",
            name="demo: simulated office",
            angles=np.asarray(sensor.angles).tolist(),
            range_min=sensor.range_min,
            range_max=sensor.range_max,
            rate_hz=sensor.rate_hz,
        )
        typer.echo(f"demo session: {base}/view/{sid}#token={client.token}")
        for i, scan in enumerate(scans):
            if stop.wait(1.0 / sensor.rate_hz):
                return
            odom = tuple(scan.odom.as_vector()) if scan.odom is not None else None
            client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=odom)


@app.command("worker", short_help="Map the frames uploaded to the service.")
def worker(
    db: str = typer.Option(None, "--db", help="Database URL (default sqlite:///lidarslam.db or $LIDARSLAM_DB)."),
    parent: int = typer.Option(0, hidden=True, help="Exit when this process id is gone (serve's own worker)."),
    checkpoint_every: int = typer.Option(
        10, min=1, help="Save each session's mapping state every N frames; a restarted worker resumes from there."),
    lease_s: float = typer.Option(
        30.0, help="Seconds a session stays with a worker that stopped answering before another takes it over."),
) -> None:
    """Process pending frames of every session (several workers may share one database)."""
    if any(os.environ.get(k) != v for k, v in SINGLE_THREADED.items()):
        # Multi-threaded BLAS/OpenMP reductions can differ in the last bits from run to run; a resumed session must
        # reach exactly the result of an uninterrupted one, so the worker runs its numerics on one thread.
        os.environ.update(SINGLE_THREADED)
        os.execv(sys.executable, [sys.executable, "-m", "lidarslam.cli.main", *sys.argv[1:]])
    from lidarslam.service.settings import Settings
    from lidarslam.service.worker import run_worker_forever

    _configure_logging()
    settings = Settings.from_env()
    settings = Settings.from_env(
        db_url=_absolute_sqlite(db or settings.db_url), checkpoint_every=checkpoint_every, lease_s=lease_s
    )
    stop = threading.Event()
    if parent:

        def watch() -> None:
            while not stop.wait(1.0):
                if os.getppid() != parent:
                    stop.set()

        threading.Thread(target=watch, daemon=True).start()
    try:
        run_worker_forever(settings, stop)
    except KeyboardInterrupt:
        stop.set()


def _load_capture(path: Path) -> tuple[str, Sequence[Any], dict[str, Any], Any]:
    """('lidar2d' | 'depth', frames, session parameters, the capture's ImuSamples or None) of any capture the
    readers know."""
    from lidarslam.io.depth_registry import detect_format

    try:
        detect_format(path)
        is_depth = True
    except Exception:
        is_depth = False
    if is_depth:
        from lidarslam.io.depth_registry import read_capture

        cap = read_capture(path)
        frames = cap.frames  # lazy: frames are read from disk as they are sent
        if len(frames) == 0:
            raise ServiceError(f"{path}: the capture has no frames")
        h, w = frames[0].shape
        K = frames[0].K
        intrinsics = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        depth_params = {"name": cap.name, "width": w, "height": h, "intrinsics": intrinsics}
        return "depth", frames, depth_params, cap.imu
    from lidarslam.io.registry import read_scans

    scans = read_scans(path)
    if not scans:
        raise ServiceError(f"{path}: the log has no scans")
    import numpy as np

    params: dict[str, Any] = {
        "name": path.name,
        "range_min": scans[0].range_min,
        "range_max": min(scans[0].range_max, 1000.0),
    }
    first = scans[0].angles
    if all(sc.angles.shape == first.shape and np.array_equal(sc.angles, first) for sc in scans):
        params["angles"] = first.tolist()  # one beam layout: sent once, not with every scan
    T = scans[0].T_base_laser
    if (T.x, T.y, T.theta) != (0.0, 0.0, 0.0):
        params["T_base_laser"] = [T.x, T.y, T.theta]
    return "lidar2d", scans, params, None


@app.command("replay", short_help="Stream a recorded capture to the service like a live sensor.")
def replay(
    capture: Path = typer.Argument(
        ..., metavar="CAPTURE", help="A recorded capture: 2D log (CARMEN, bag, .dat) or depth capture folder."),
    url: str = typer.Option("http://127.0.0.1:8000", help="URL of the mapping service (lidarslam serve)."),
    rate: float = typer.Option(
        None, help="Frames per second to send. Default: the capture's own pace, as long as it was recorded; "
        "0: as fast as the service accepts them."
    ),
    wait: bool = typer.Option(False, "--wait", help="Wait until every frame is processed."),
    out: Path = typer.Option(None, help="With --wait: download trajectory.tum and the map into this folder."),
    limit: int = typer.Option(0, min=0, help="Send only the first N frames (0 = all)."),
    every: int = typer.Option(1, min=1, help="Send every N-th frame (6: a 60 Hz capture at 10 Hz)."),
    no_imu: bool = typer.Option(False, "--no-imu", help="Depth: send depth only, not the capture's IMU samples."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary."),
    retries: int = typer.Option(8, min=0, help="Retries per request (exponential backoff, honouring Retry-After)."),
) -> None:
    """Stream a recorded capture to the service like a live sensor; prints the session id."""
    import numpy as np

    from lidarslam.cli.progress import progress_bar
    from lidarslam.cli.service_url import ReportUnreachable, check_service_url
    from lidarslam.service.client import ImuChunker, ServiceClient, save_downloads

    check_service_url(url)

    kind, all_frames, params, imu = _load_capture(capture)
    picked = range(0, len(all_frames), every)
    frames = [all_frames[i] for i in picked] if every > 1 and kind == "lidar2d" else all_frames
    if every > 1 and kind == "depth":  # lazy: frames are read from disk as they are sent
        from lidarslam.depth3d.frame import LazyFrames

        frames = LazyFrames(len(picked), lambda i: all_frames[picked[i]])
    count = min(len(frames), limit) if limit > 0 else len(frames)
    chunker = None
    if kind == "depth" and imu is not None and not no_imu:  # each frame carries the samples since the last
        params["R_camera_imu"] = np.asarray(imu.R_camera_imu, dtype=np.float64).ravel().tolist()
        if imu.accel_sign is not None:  # the reader knows its device's convention (CoreMotion -1, REP 145 +1)
            params["imu_accel_sign"] = int(imu.accel_sign)
        chunker = ImuChunker(imu)
    imu_sent = 0
    with ServiceClient(url, retries=retries, transport=ReportUnreachable(url, retries=retries)) as client:
        sid = client.create_session(kind, **params)
        if not json_out:
            typer.echo(f"session {sid}  token {client.token}")
        start = time.monotonic()
        latencies: list[float] = []
        with progress_bar("replay", "frames", enabled=not json_out) as progress:
            task = progress.add_task(f"uploading {kind} frames", total=count, rate=0.0)
            stamp0 = float(frames[0].stamp)
            for i in range(count):
                frame = frames[i]
                due = start + (frame.stamp - stamp0 if rate is None else (i / rate if rate > 0 else 0.0))
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t0 = time.perf_counter()
                if kind == "lidar2d":
                    odom = tuple(frame.odom.as_vector()) if frame.odom is not None else None
                    angles = None if "angles" in params else frame.angles
                    client.upload_scan(sid, i, frame.ranges, frame.stamp, angles=angles, odom=odom)
                else:
                    K = frame.K
                    chunk = chunker.next(float(frame.stamp)) if chunker is not None else None
                    imu_sent += len(chunk.stamps) if chunk is not None else 0
                    client.upload_depth(
                        sid,
                        i,
                        frame.depth,
                        frame.stamp,
                        intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                        confidence=frame.confidence,
                        imu=chunk,
                    )
                latencies.append((time.perf_counter() - t0) * 1000.0)
                progress.update(task, completed=i + 1, rate=(i + 1) / max(time.monotonic() - start, 1e-9))
        upload_s = time.monotonic() - start
        summary: dict[str, Any] = {
            "session": sid,
            "token": client.token,
            "frames": count,
            "imu_samples": imu_sent,
            "upload_s": round(upload_s, 3),
            "frames_per_s": round(count / max(upload_s, 1e-9), 1),
            "p95_upload_ms": round(float(np.percentile(latencies, 95)), 2),
            "retries": client.retry_count,
        }
        if wait:
            status = client.wait_processed(sid, count)
            summary.update(
                processed=status["frames_processed"], errors=status["errors"], wall_s=round(time.monotonic() - start, 3)
            )
            if out is not None:
                summary["files"] = [str(p) for p in save_downloads(client, sid, kind, out)]
    typer.echo(json.dumps(summary) if json_out else f"session {sid}: {summary}")


@capture_app.command("rplidar", short_help="Stream a live RPLIDAR to the service.")
def capture_rplidar(
    port: str = typer.Option("/dev/ttyUSB0", help="Serial port of the RPLIDAR."),
    url: str = typer.Option("http://127.0.0.1:8000", help="URL of the mapping service (lidarslam serve)."),
    baudrate: int = typer.Option(115200, help="Serial baud rate (A1/A2: 115200, A3/S1: 256000)."),
    max_scans: int = typer.Option(0, help="Stop after N scans (0 = until interrupted)."),
) -> None:
    """Stream a live RPLIDAR (via the rplidar-roboticia package) to the service; prints the session id."""
    from lidarslam.cli.service_url import ReportUnreachable, check_service_url

    check_service_url(url)
    from lidarslam.service.client import ServiceClient
    from lidarslam.service.rplidar_capture import stream_rplidar

    with ServiceClient(url, transport=ReportUnreachable(url, retries=8)) as client:

        def progress(seq: int, _ack: dict[str, Any]) -> None:
            if seq == 0:
                typer.echo(f"streaming; token {client.token}")
            if seq % 50 == 0:
                typer.echo(f"scan {seq}")

        try:
            sid, sent = stream_rplidar(port, client, baudrate=baudrate, max_scans=max_scans or None, on_scan=progress)
        except KeyboardInterrupt:
            typer.echo("stopped")
            return
    typer.echo(f"session {sid}: {sent} scans sent")


def _configure_logging() -> None:
    """INFO from the service and the worker; the HTTP client's per-request lines and Alembic's set-up stay quiet."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for noisy in ("httpx", "httpcore", "alembic"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
