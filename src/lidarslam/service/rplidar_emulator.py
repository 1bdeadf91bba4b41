"""A small RPLIDAR (A1/A2 serial protocol) emulator on a pseudo-terminal, for tests and demos without hardware.

It answers GET_INFO, GET_HEALTH, SET_PWM, SCAN, STOP and RESET like the device: a 7-byte response descriptor
(``A5 5A``, 30-bit length + 2-bit mode, type), then the payload; SCAN streams 5-byte measurement nodes
(start flag and its inverse, quality, check bit, angle in 1/64 degree clockwise, distance in 1/4 mm).
Ranges come from a simulated 2D world seen from a robot moving along a path.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

SYNC, SYNC2 = 0xA5, 0x5A
INFO_DESCRIPTOR = bytes([SYNC, SYNC2, 20, 0, 0, 0, 4])
HEALTH_DESCRIPTOR = bytes([SYNC, SYNC2, 3, 0, 0, 0, 6])
SCAN_DESCRIPTOR = bytes([SYNC, SYNC2, 5, 0, 0, 0x40, 0x81])


def encode_node(start: bool, quality: int, angle_deg_cw: float, distance_mm: float) -> bytes:
    """One 5-byte SCAN measurement node."""
    b0 = ((quality & 0x3F) << 2) | ((0 if start else 1) << 1) | (1 if start else 0)
    angle_q6 = round(angle_deg_cw * 64.0) % (360 * 64)
    dist_q2 = max(0, min(round(distance_mm * 4.0), 0xFFFF))
    return struct.pack("<BBBH", b0, ((angle_q6 & 0x7F) << 1) | 1, angle_q6 >> 7, dist_q2)


class RplidarEmulator:
    """Serves the protocol on the master side of a pty; ``port`` is the slave device path to open."""

    def __init__(self, turn: Callable[[int], tuple[NDArray[np.float64], NDArray[np.float64]]], rate_hz: float = 10.0):
        """``turn(k)`` -> (angles rad CCW, ranges m) of turn k; NaN/inf ranges are sent as distance 0."""
        self.turn = turn
        self.rate_hz = rate_hz
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.turns_sent = 0
        self.commands: list[int] = []
        self._scanning = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rplidar-emulator", daemon=True)

    def start(self) -> RplidarEmulator:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> RplidarEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                time.sleep(0.001)
                continue
            except OSError:
                return
            view = view[n:]

    def _run(self) -> None:
        buf = b""
        next_turn = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_turn - time.monotonic()) if self._scanning else 0.05
            try:
                ready, _, _ = select.select([self.master], [], [], timeout)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    buf += os.read(self.master, 4096)
                except OSError:
                    return
                buf = self._handle(buf)
            if self._scanning and time.monotonic() >= next_turn:
                self._send_turn()
                next_turn += 1.0 / self.rate_hz

    def _handle(self, buf: bytes) -> bytes:
        while len(buf) >= 2:
            if buf[0] != SYNC:
                buf = buf[1:]
                continue
            cmd = buf[1]
            if cmd & 0x80 or cmd == 0xF0:  # a command with payload: A5 cmd size payload checksum
                if len(buf) < 3 or len(buf) < 4 + buf[2]:
                    return buf
                buf = buf[4 + buf[2] :]
            else:
                buf = buf[2:]
            self.commands.append(cmd)
            if cmd == 0x50:
                serial = bytes(range(16))
                self._write(INFO_DESCRIPTOR + bytes([0x28, 0x18, 0x01, 0x05]) + serial)
            elif cmd == 0x52:
                self._write(HEALTH_DESCRIPTOR + bytes([0, 0, 0]))
            elif cmd in (0x20, 0x21):
                self._write(SCAN_DESCRIPTOR)
                self._scanning = True
            elif cmd in (0x25, 0x40):
                self._scanning = False
        return buf

    def _send_turn(self) -> None:
        angles, ranges = self.turn(self.turns_sent)
        cw = np.rad2deg(-np.asarray(angles, dtype=np.float64)) % 360.0
        order = np.argsort(cw, kind="stable")
        nodes = []
        for j, i in enumerate(order):
            r = float(ranges[i])
            mm = r * 1000.0 if math.isfinite(r) and r > 0 else 0.0
            nodes.append(encode_node(j == 0, 47 if mm > 0 else 0, float(cw[i]), mm))
        self._write(b"".join(nodes))
        self.turns_sent += 1


def simulated_turns(seed: int = 0) -> Callable[[int], tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Turns of a simulated RPLIDAR A2 in the office world, the robot driving along the office path."""
    from lidarslam.sim import sensors, simulate_scan, worlds

    world, sensor = worlds.office(), sensors.RPLIDAR_A2
    path = worlds.office_path(400)
    rng = np.random.default_rng(seed)

    def turn(k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        scan = simulate_scan(world, sensor, path[k % len(path)], rng)
        return scan.angles, scan.ranges

    return turn
