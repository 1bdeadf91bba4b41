"""``serve`` binds before it prints; ``replay`` checks its URL and says when the service cannot be reached.
Real subprocesses of the entry point."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(5), np.random.default_rng(0))
    log = tmp_path_factory.mktemp("replay") / "office.log"
    write_carmen(log, scans)
    return log


def test_serve_on_a_busy_port_is_one_line_before_any_url(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        db = tmp_path / "busy.db"
        proc = subprocess.run([*CLI, "serve", "--port", str(port), "--db", f"sqlite:///{db}", "--no-worker"],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 1
    assert proc.stderr.splitlines() == [
        f"error: port {port} on 127.0.0.1 is already in use (another lidarslam serve?); choose another with --port"]
    assert proc.stdout == ""  # no URL, no admin token
    assert not db.exists()


def test_serve_prints_the_url_it_listens_on(tmp_path: Path) -> None:
    args = ["serve", "--port", "0", "--db", f"sqlite:///{tmp_path / 'ok.db'}", "--no-worker", "--admin-token", "t0ken"]
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first, second = proc.stdout.readline(), proc.stdout.readline()
        url = re.match(r"lidarslam service on (http://127\.0\.0\.1:\d+) ", first)
        assert url, first
        assert second.strip() == f"sessions: {url.group(1)}/ (with your admin token)"  # a supplied one: never shown
        deadline = time.monotonic() + 30
        while True:
            try:
                assert httpx.get(f"{url.group(1)}/healthz", timeout=2).status_code == 200
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "the printed URL never answered"
                time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize(("url", "message"), [
    ("127.0.0.1:8000", "not an http:// or https:// URL with a host; did you mean http://127.0.0.1:8000?"),
    ("localhost:8000", "did you mean http://localhost:8000?"),
    ("http://127.0.0.1:port", "the port is not a number"),
    ("ftp://127.0.0.1", "not an http:// or https:// URL"),
])  # fmt: skip
def test_replay_fails_at_once_on_a_malformed_url(small_log: Path, url: str, message: str) -> None:
    start = time.monotonic()
    proc = subprocess.run([*CLI, "replay", str(small_log), "--url", url], capture_output=True, text=True, timeout=60)
    assert time.monotonic() - start < 20  # no retries (was about 36 s)
    assert proc.returncode == 1
    (line,) = proc.stderr.splitlines()
    assert line.startswith(f"error: --url {url}: ") and message in line


def test_replay_says_a_refused_connection_on_the_first_retry(small_log: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    proc = subprocess.run([*CLI, "replay", str(small_log), "--url", url, "--retries", "2"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0] == (f"cannot reach {url}: connection refused (is `lidarslam serve` running there?); "
                        "retrying 2 times over about 1 s (--retries)")  # fmt: skip
    assert len(lines) == 2 and lines[1].startswith("error: ") and "failed after 3 attempts" in lines[1]
