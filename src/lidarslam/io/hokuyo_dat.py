"""Hokuyo URG-04LX ``.dat`` logs with wheel odometry (the ``hokuyo-urg-mines`` recording).

One line a scan, space separated: field 0 the timestamp (microseconds), fields 2 and 3 the cumulative
left and right wheel encoder ticks, further robot status fields, then (after a double space) the last
682 fields: ranges in millimetres, 0 and error codes below 20 mm meaning no return. The beams are
360/1024 deg apart, centred on the laser's x axis, counter-clockwise.

Odometry is dead-reckoned from the tick increments of a differential drive (4000 ticks a wheel turn,
77 mm wheel radius, 165 mm half axle), each step an exact circular arc (constant wheel speeds within
it); the laser sits 145 mm ahead of the axle.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError
from lidarslam.geometry import SE2
from lidarslam.io._scan_common import floats, numbered_lines
from lidarslam.types import LaserScan

URG_BEAMS = 682
URG_STEP_RAD = 2.0 * math.pi / 1024.0


@dataclass(frozen=True)
class HokuyoDatConfig:
    """The robot of the log: encoder, wheels, laser mounting and the laser's limits (metres, radians)."""

    beams: int = URG_BEAMS
    ticks_per_turn: float = 4000.0
    wheel_radius_m: float = 0.077
    half_axle_m: float = 0.165
    T_base_laser: SE2 = field(default_factory=lambda: SE2(0.145, 0.0, 0.0))
    range_min_m: float = 0.02
    range_max_m: float = 5.6
    time_increment_s: float = 0.1 / 1024.0  # the URG-04LX turns in 100 ms, 1024 steps, one beam a step
    time_field: int = 0
    left_ticks_field: int = 2
    right_ticks_field: int = 3


def urg_angles(beams: int = URG_BEAMS) -> NDArray[np.float64]:
    """(beams,) rad: the URG's 1024-a-turn steps centred on the x axis."""
    return np.asarray((np.arange(beams) - 0.5 * (beams - 1)) * URG_STEP_RAD, dtype=np.float64)


def differential_drive(
    left_ticks: NDArray[np.float64], right_ticks: NDArray[np.float64], config: HokuyoDatConfig
) -> list[SE2]:
    """Odometry poses (N,) of the base from cumulative wheel ticks (N,), starting at the origin; each step is
    the arc driven at constant wheel speeds."""
    metres_per_tick = 2.0 * math.pi * config.wheel_radius_m / config.ticks_per_turn
    dl = np.diff(left_ticks) * metres_per_tick
    dr = np.diff(right_ticks) * metres_per_tick
    ds = 0.5 * (dl + dr)
    dtheta = (dr - dl) / (2.0 * config.half_axle_m)
    theta = np.concatenate(([0.0], np.cumsum(dtheta)))
    mid = theta[:-1] + 0.5 * dtheta  # the chord of an arc points along the heading halfway through it
    chord = ds * np.sinc(dtheta / (2.0 * np.pi))  # 2 R sin(dtheta / 2) for an arc of length ds
    x = np.concatenate(([0.0], np.cumsum(chord * np.cos(mid))))
    y = np.concatenate(([0.0], np.cumsum(chord * np.sin(mid))))
    return [SE2(float(a), float(b), float(c)) for a, b, c in zip(x, y, theta, strict=True)]


def read_hokuyo_dat(path: str | Path, *, config: HokuyoDatConfig | None = None) -> list[LaserScan]:
    """All scans of a Hokuyo ``.dat`` log with their wheel odometry (``odom``; no reference ``pose``)."""
    cfg = config or HokuyoDatConfig()
    p = Path(path)
    heads: list[NDArray[np.float64]] = []
    ranges: list[NDArray[np.float64]] = []
    lines: list[int] = []
    need = max(cfg.time_field, cfg.left_ticks_field, cfg.right_ticks_field) + 1
    for lineno, line in numbered_lines(p):
        t = line.split()
        if not t:
            continue
        if len(t) < need + cfg.beams:
            raise ReaderError(f"{p}: line {lineno}: a Hokuyo scan needs {need + cfg.beams} fields, has {len(t)}")
        heads.append(floats(t[:need], p, lineno, "Hokuyo header"))
        ranges.append(floats(t[-cfg.beams :], p, lineno, "Hokuyo range", first_field=len(t) - cfg.beams))
        lines.append(lineno)
    if not heads:
        raise ReaderError(f"{p}: no scans in this Hokuyo .dat log")
    head = np.stack(heads)
    stamps = head[:, cfg.time_field] * 1e-6
    odom = differential_drive(head[:, cfg.left_ticks_field], head[:, cfg.right_ticks_field], cfg)
    angles = urg_angles(cfg.beams)
    mm = np.stack(ranges)
    if np.any(mm < 0.0) or not np.all(np.isfinite(mm)):
        bad = int(np.nonzero(np.any((mm < 0.0) | ~np.isfinite(mm), axis=1))[0][0])
        raise ReaderError(f"{p}: line {lines[bad]}: negative or non-finite range in millimetres")
    return [
        LaserScan(
            ranges=mm[i] * 1e-3,
            angles=angles,
            stamp=float(stamps[i]),
            range_min=cfg.range_min_m,
            range_max=cfg.range_max_m,
            odom=odom[i],
            T_base_laser=cfg.T_base_laser,
            time_increment=cfg.time_increment_s,
        )
        for i in range(len(lines))
    ]


def iter_hokuyo_dat(path: str | Path, *, config: HokuyoDatConfig | None = None) -> Iterator[LaserScan]:
    """:func:`read_hokuyo_dat` as an iterator."""
    yield from read_hokuyo_dat(path, config=config)


def write_hokuyo_dat(
    path: str | Path,
    stamps_us: NDArray[np.int64],
    left_ticks: NDArray[np.int64],
    right_ticks: NDArray[np.int64],
    ranges_mm: NDArray[np.int64],
) -> None:
    """A log in the same layout (for tests): 24 status fields (zeros but time and ticks), then the ranges."""
    rows = np.asarray(ranges_mm, dtype=np.int64)
    with Path(path).open("w", encoding="ascii") as fh:
        for i in range(rows.shape[0]):
            status = ["0"] * 24
            status[0], status[2], status[3] = str(int(stamps_us[i])), str(int(left_ticks[i])), str(int(right_ticks[i]))
            fh.write(" ".join(status) + "  " + " ".join(str(int(v)) for v in rows[i]) + " \n")


def sniff_hokuyo_dat(head: bytes) -> bool:
    """A line of at least 700 space-separated integers/decimals and no commas."""
    first = head.split(b"\n", 1)[0]
    if b"," in first:
        return False
    tokens = first.split()
    if len(tokens) < 700:
        return False
    return all(tok.replace(b".", b"", 1).lstrip(b"-").isdigit() for tok in tokens[:40])
