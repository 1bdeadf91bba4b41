"""YDLIDAR X4 ``.dat`` logs (the ``ydlidar-x4`` broombot runs).

One line a scan, comma separated: ``dist_travelled, dtheta, dt, r_0, r_1, ...``: the motion since the
previous scan, then a full 360 deg turn of ranges in metres with a constant angle step (the count varies
from line to line, so the step is 360 deg / count). 0 means no return; the sensor's limits are 0.12-10 m.

The README does not give the units of the motion. Per-scan values (up to ~38 for dist_travelled in
0.14 s, up to ~20 for dtheta) fit millimetres and degrees (0.27 m/s, 140 deg/s), the defaults here.
The first line's motion refers to a time before the log (dt of 89 s and 185 s in the two runs), so the
odometry starts at the origin with the first scan. Each line is one turn of the head (a line registered
to the previous one of a standing robot fits at 1.00 times its angle step, also the lines of twice the
usual count). The beams' timing is not in the log, so the scans carry none (``time_increment`` 0): taken
as one turn in the median dt (~0.13 s) over the line's samples, the SLAM's de-skew made both runs' maps
worse without odometry (hits kept 51 -> 33 % and 84 -> 58 %), so that guess is not made.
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


@dataclass(frozen=True)
class YdlidarDatConfig:
    """Units of the motion fields and the laser's limits and mounting."""

    distance_unit_m: float = 0.001
    angle_unit_rad: float = math.pi / 180.0
    range_min_m: float = 0.12
    range_max_m: float = 10.0
    T_base_laser: SE2 = field(default_factory=SE2.identity)


def integrate_odometry(dist: NDArray[np.float64], dtheta: NDArray[np.float64]) -> list[SE2]:
    """Poses (N,) from per-step travel (N,) metres and turn (N,) rad (step i moves from pose i-1 to i;
    step 0 is ignored), each step a circular arc."""
    poses = [SE2.identity()]
    for d, dth in zip(dist[1:], dtheta[1:], strict=True):
        last = poses[-1]
        mid = last.theta + 0.5 * float(dth)
        chord = float(d) * float(np.sinc(float(dth) / (2.0 * math.pi)))  # the chord of an arc of length d
        poses.append(SE2(last.x + chord * math.cos(mid), last.y + chord * math.sin(mid), last.theta + float(dth)))
    return poses


def read_ydlidar_dat(path: str | Path, *, config: YdlidarDatConfig | None = None) -> list[LaserScan]:
    """All scans of a YDLIDAR ``.dat`` log with odometry integrated from the motion fields; ``stamp`` is
    the cumulative dt from the first scan (s)."""
    cfg = config or YdlidarDatConfig()
    p = Path(path)
    motion: list[NDArray[np.float64]] = []
    ranges: list[NDArray[np.float64]] = []
    for lineno, line in numbered_lines(p):
        text = line.strip().rstrip(",")
        if not text:
            continue
        t = text.split(",")
        if len(t) < 4:
            raise ReaderError(f"{p}: line {lineno}: a YDLIDAR scan needs 3 motion fields and ranges, has {len(t)}")
        v = floats([tok.strip() for tok in t], p, lineno, "YDLIDAR")
        if not np.all(np.isfinite(v[:3])) or v[2] < 0.0:
            raise ReaderError(f"{p}: line {lineno}: YDLIDAR motion fields {v[:3].tolist()} are invalid")
        motion.append(v[:3])
        ranges.append(v[3:])
    if not motion:
        raise ReaderError(f"{p}: no scans in this YDLIDAR .dat log")
    m = np.stack(motion)
    odom = integrate_odometry(m[:, 0] * cfg.distance_unit_m, m[:, 1] * cfg.angle_unit_rad)
    stamps = np.concatenate(([0.0], np.cumsum(m[1:, 2])))
    return [
        LaserScan(
            ranges=r,
            angles=np.arange(r.size, dtype=np.float64) * (2.0 * math.pi / r.size),
            stamp=float(stamps[i]),
            range_min=cfg.range_min_m,
            range_max=cfg.range_max_m,
            odom=odom[i],
            T_base_laser=cfg.T_base_laser,
        )
        for i, r in enumerate(ranges)
    ]


def iter_ydlidar_dat(path: str | Path, *, config: YdlidarDatConfig | None = None) -> Iterator[LaserScan]:
    """:func:`read_ydlidar_dat` as an iterator."""
    yield from read_ydlidar_dat(path, config=config)


def sniff_ydlidar_dat(head: bytes) -> bool:
    """A first line of at least 4 comma-separated decimals."""
    first = head.split(b"\n", 1)[0].strip().rstrip(b",")
    tokens = [tok.strip() for tok in first.split(b",")]
    if len(tokens) < 4:
        return False
    try:
        [float(tok) for tok in tokens[: min(len(tokens), 40)]]
    except ValueError:
        return False
    return True
