"""``serve --foxglove-port``: the WebSocket address printed after the session list, a client connects to it; a
busy port is one line and exit code 1 before any URL. Real subprocesses of the entry point."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

from lidarslam.service.foxglove_ws_client import FoxgloveWsClient

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


def test_serve_prints_the_foxglove_address_and_a_client_connects(tmp_path: Path) -> None:
    args = ["serve", "--port", "0", "--foxglove-port", "0", "--db", f"sqlite:///{tmp_path / 'fx.db'}", "--no-worker",
            "--admin-token", "t0ken"]
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(3)]
        ws = re.match(r"foxglove: (ws://127\.0\.0\.1:\d+)  \(in Foxglove: Open connection", lines[2])
        assert ws, lines
        with FoxgloveWsClient(ws.group(1)) as client:
            assert client.error is None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_busy_foxglove_port_is_one_line(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run([*CLI, "serve", "--port", "0", "--foxglove-port", str(port), "--no-worker", "--db",
                               f"sqlite:///{tmp_path / 'b.db'}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1 and f"cannot listen on 127.0.0.1:{port}" in proc.stderr


def test_the_stream_without_a_token_is_not_exposed_unless_asked(tmp_path: Path) -> None:
    """The Foxglove stream has no token: a non-loopback ``--foxglove-host`` needs ``--allow-remote`` (one line, exit
    1, before any URL); with the HTTP API exposed (``--host 0.0.0.0 --allow-remote``) the stream stays on loopback."""
    db = f"sqlite:///{tmp_path / 'r.db'}"
    refused = subprocess.run([*CLI, "serve", "--port", "0", "--foxglove-port", "0", "--foxglove-host", "0.0.0.0",
                              "--no-worker", "--db", db], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert refused.returncode == 1 and refused.stdout == ""
    assert len(refused.stderr.splitlines()) == 1 and "Foxglove stream to 0.0.0.0: it has no token" in refused.stderr
    proc = subprocess.Popen([*CLI, "serve", "--host", "0.0.0.0", "--allow-remote", "--port", "0", "--foxglove-port",
                             "0", "--no-worker", "--db", db, "--admin-token", "t0ken"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(3)]
        assert lines[0].startswith("lidarslam service on http://0.0.0.0:"), lines
        assert re.match(r"foxglove: ws://127\.0\.0\.1:\d+  ", lines[2]), lines
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
