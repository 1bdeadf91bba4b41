"""Live RPLIDAR capture through the ``rplidar-roboticia`` package (module ``rplidar``), streamed to the service.

RPLIDAR angles are degrees clockwise seen from above and distances millimetres; a scan here is one full turn,
converted to counter-clockwise radians in [-π, π) and metres, sorted by angle, sent with its own angles (the
number of measurements varies from turn to turn).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ServiceError

RPLIDAR_RANGE_MIN_M = 0.15
RPLIDAR_RANGE_MAX_M = 12.0


def turn_to_scan(measures: list[tuple[float, float, float]]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(ranges m, angles rad CCW) of one turn of ``(quality, angle_deg_cw, distance_mm)`` measurements."""
    m = np.asarray(measures, dtype=np.float64).reshape(-1, 3)
    angles = -np.deg2rad(m[:, 1])
    angles = (angles + np.pi) % (2 * np.pi) - np.pi
    order = np.argsort(angles, kind="stable")
    return (m[order, 2] / 1000.0).astype(np.float32), angles[order].astype(np.float32)


def open_lidar(port: str, baudrate: int = 115200, timeout_s: float = 1.0) -> Any:
    """An ``rplidar.RPLidar`` that tolerates ports without modem lines (DTR drives only the A1's motor)."""
    try:
        from rplidar import RPLidar, RPLidarException
    except ImportError as err:
        raise ServiceError("the rplidar-roboticia package is not installed (pip install rplidar-roboticia)") from err

    class TolerantRPLidar(RPLidar):
        def start_motor(self) -> None:
            try:
                super().start_motor()
            except OSError:  # no DTR on this port (pseudo-terminal, some USB bridges): PWM alone drives the A2
                self._set_pwm(self._motor_speed)
                self.motor_running = True

        def stop_motor(self) -> None:
            try:
                super().stop_motor()
            except OSError:
                self.motor_running = False

    try:
        return TolerantRPLidar(port, baudrate=baudrate, timeout=timeout_s)
    except RPLidarException as err:
        raise ServiceError(f"{port}: cannot open the RPLIDAR: {err}") from err


def iter_turns(lidar: Any, *, min_len: int = 20) -> Iterator[tuple[float, NDArray[np.float32], NDArray[np.float32]]]:
    """(stamp s, ranges, angles) per full turn; the stamp is the host clock when the turn completed."""
    for measures in lidar.iter_scans(max_buf_meas=False, min_len=min_len):
        ranges, angles = turn_to_scan(measures)
        yield time.time(), ranges, angles


def stream_rplidar(
    port: str,
    client: Any,
    *,
    baudrate: int = 115200,
    max_scans: int | None = None,
    on_scan: Callable[[int, dict[str, Any]], None] | None = None,
    name: str = "rplidar",
) -> tuple[str, int]:
    """Create a lidar2d session and upload every turn of the RPLIDAR on ``port``; returns (session id, scans)."""
    from rplidar import RPLidarException

    lidar = open_lidar(port, baudrate)
    sent = 0
    try:
        info = lidar.get_info()
        health = lidar.get_health()
        if isinstance(health, tuple) and health[0] == "Error":
            raise ServiceError(f"{port}: RPLIDAR reports a hardware error (code {health[1]})")
        sid = client.create_session(
            "lidar2d",
            name=f"{name} model {info.get('model') if isinstance(info, dict) else '?'}",
            range_min=RPLIDAR_RANGE_MIN_M,
            range_max=RPLIDAR_RANGE_MAX_M,
            rate_hz=10.0,
        )
        for stamp, ranges, angles in iter_turns(lidar):
            ack = client.upload_scan(sid, sent, ranges, stamp, angles=angles)
            if on_scan is not None:
                on_scan(sent, ack)
            sent += 1
            if max_scans is not None and sent >= max_scans:
                break
    except RPLidarException as err:
        raise ServiceError(f"{port}: RPLIDAR protocol error after {sent} scans: {err}") from err
    finally:
        try:
            lidar.stop()
            lidar.stop_motor()
        finally:
            lidar.disconnect()
    return sid, sent
