"""``lidarslam serve``, ``lidarslam worker``, ``lidarslam capture rplidar`` (``replay`` lives in
:mod:`lidarslam.cli.replay`)."""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import secrets
import socket
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from lidarslam.cli.app import PLAIN_HELP, app
from lidarslam.errors import ServiceError

if TYPE_CHECKING:
    from lidarslam.service.foxglove_live import FoxgloveLive
    from lidarslam.service.settings import Settings
    from lidarslam.service.supervisor import WorkerSupervisor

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
    foxglove_port: int = typer.Option(None, "--foxglove-port", min=0, max=65535, help="Also stream every live "
        "session to Foxglove over its WebSocket protocol on this port (0: any free one, printed)."),
    foxglove_host: str = typer.Option("127.0.0.1", "--foxglove-host", help="Bind address of the Foxglove stream; it "
        "has no token (every session's map to whoever connects), so loopback unless --allow-remote, whatever --host."),
) -> None:
    """Run the mapping service (HTTP API, viewer and by default a worker)."""
    import uvicorn

    from lidarslam.service.app import create_app

    if not allow_remote and not _is_loopback(host):
        raise ServiceError(
            f"refusing to bind {host}: not a loopback address; pass --allow-remote to expose the service"
        )
    if foxglove_port is not None and not allow_remote and not _is_loopback(foxglove_host):
        raise ServiceError(f"refusing to bind the Foxglove stream to {foxglove_host}: it has no token and shows every "
                           "session; pass --allow-remote to expose it")
    sock = bind_port(host, port)  # before anything is printed: a busy port is one line, not working-looking URLs
    port = sock.getsockname()[1]  # the one the system chose for --port 0
    settings, admin, supplied = _serve_settings(db, admin_token)
    _configure_logging()
    try:
        application = create_app(settings)
        # before anything is printed, as the HTTP port
        bridge = _start_foxglove(application, foxglove_host, foxglove_port) if foxglove_port is not None else None
    except BaseException:
        sock.close()
        raise
    base = f"http://{host}:{port}" if ":" not in host else f"http://[{host}]:{port}"
    _print_addresses(base, application, admin, supplied, bridge)
    stop = threading.Event()
    supervisor = None if no_worker else _start_worker(settings, worker_mode, stop)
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
        if bridge is not None:
            bridge.stop()
    if not server.started:
        raise ServiceError(f"the service on {base} did not start (see the log above)")


def _serve_settings(db: str | None, admin_token: str | None) -> tuple[Settings, str, str | None]:
    """(settings, the admin token, the token the operator supplied or None): ``--admin-token``, else
    $LIDARSLAM_ADMIN_TOKEN (or its _FILE), else a random one; the database URL of ``--db`` or the environment."""
    from lidarslam.service.settings import Settings

    supplied = admin_token or Settings.from_env().admin_token  # also $LIDARSLAM_ADMIN_TOKEN_FILE
    admin = supplied or secrets.token_urlsafe(24)
    settings = Settings.from_env(admin_token=admin)
    settings = Settings.from_env(admin_token=admin, db_url=_absolute_sqlite(db or settings.db_url))
    return settings, admin, supplied


def _start_foxglove(application: Any, host: str, foxglove_port: int) -> FoxgloveLive:
    """The Foxglove WebSocket bridge of every live session, started."""
    from lidarslam.service.foxglove_live import FoxgloveLive

    return FoxgloveLive(application.state.db, host=host, port=foxglove_port).start()


def _print_addresses(base: str, application: Any, admin: str, supplied: str | None, bridge: Any) -> None:
    typer.echo(f"lidarslam service on {base}  (database {application.state.db.safe_url()})")
    # A token the operator supplied is never printed (logs and terminals keep it); a generated one must be.
    typer.echo(f"sessions: {base}/#admin={admin}" if supplied is None else f"sessions: {base}/ (with your admin token)")
    if bridge is not None:
        host = f"[{bridge.host}]" if ":" in bridge.host else bridge.host
        typer.echo(f"foxglove: ws://{host}:{bridge.port}  (in Foxglove: Open connection, Foxglove WebSocket)")


def _start_worker(settings: Settings, worker_mode: str, stop: threading.Event) -> WorkerSupervisor | None:
    """The worker beside the server: a thread (``worker_mode`` 'thread'), else a supervised process (returned)."""
    from lidarslam.cli.kernels import SLAM2D_MODULES, uncached_kernels
    from lidarslam.service.supervisor import WorkerSupervisor
    from lidarslam.service.worker import run_worker_forever

    if uncached_kernels(SLAM2D_MODULES):  # the worker compiles them before its first frame
        typer.echo("the worker is compiling its kernels (first run only, about a minute); the first frames "
                   "wait for it", err=True)  # fmt: skip
    if worker_mode == "thread":
        threading.Thread(target=run_worker_forever, args=(settings, stop), daemon=True, name="worker").start()
        return None
    cmd = [
        sys.executable,
        "-m",
        "lidarslam.cli.main",
        "worker",
        "--parent",
        str(os.getpid()),
    ]
    # The URL (and its password) by environment: a command line is readable by every user (ps).
    env = {**os.environ, **SINGLE_THREADED, "LIDARSLAM_DB": settings.db_url}
    return WorkerSupervisor(cmd, env).start()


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
    frame_budget_s: float = typer.Option(
        None, help="Stop a frame still being mapped after this many seconds, recorded as failed (0: never; "
        "default 10 or $LIDARSLAM_FRAME_BUDGET_S)."),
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
        db_url=_absolute_sqlite(db or settings.db_url), checkpoint_every=checkpoint_every, lease_s=lease_s,
        frame_budget_s=frame_budget_s,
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
