"""Running the real entry point in a subprocess with stdout or stderr on a pseudo-terminal, so rich draws
what a user sees (progress bars, tables at the terminal's width)."""

from __future__ import annotations

import fcntl
import os
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


@dataclass
class TerminalRun:
    code: int
    tty: str  # what the terminal showed, escape codes removed
    piped: str  # the other stream
    interrupted: bool  # whether SIGINT was sent


def run_on_terminal(
    args: list[str],
    *,
    tty: str = "stderr",
    columns: int = 120,
    interrupt_when: Callable[[str], bool] | None = None,
    timeout: float = 180,
) -> TerminalRun:
    """``lidarslam ARGS`` with ``tty`` ("stdout" or "stderr") on a terminal of ``columns`` columns; SIGINT
    is sent once ``interrupt_when(what the terminal showed so far)`` holds."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    streams = {"stdout": slave, "stderr": subprocess.PIPE} if tty == "stdout" else \
        {"stdout": subprocess.PIPE, "stderr": slave}  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "lidarslam.cli.main", *args], stdin=subprocess.DEVNULL,
                            text=True, **streams)  # type: ignore[call-overload]  # fmt: skip
    os.close(slave)
    shown, sent, deadline = b"", False, time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 0.1)
        if ready:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the process closed its end
                break
            if not chunk:
                break
            shown += chunk
        if interrupt_when is not None and not sent and interrupt_when(clean(shown)):
            proc.send_signal(signal.SIGINT)
            sent = True
    os.close(master)
    if proc.poll() is None and time.monotonic() >= deadline:
        proc.kill()
    piped, piped_err = proc.communicate(timeout=60)
    return TerminalRun(proc.returncode, clean(shown), piped if tty == "stderr" else piped_err, sent)


def clean(raw: bytes) -> str:
    return ANSI.sub("", raw.decode(errors="replace"))


def last_lines(shown: str) -> list[str]:
    """What stays on screen after a transient progress bar: the lines printed after its last redraw."""
    tail = shown.replace("\r\n", "\n").split("\r")[-1]
    return [line for line in tail.split("\n") if line.strip()]
