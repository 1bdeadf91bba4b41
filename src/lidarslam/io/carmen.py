"""CARMEN log files (``.clf``, ``.log``, gzipped too): ``FLASER``, ``ROBOTLASER1``, ``RAWLASER1``, ``ODOM``.

Line layouts (CARMEN logger, http://carmen.sourceforge.net/logger_playback.html)::

    FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp
    ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r_1 .. r_n
        n_remissions rem_1 .. rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta
        tv rv forward_safety_dist side_safety_dist turn_axis ipc_timestamp ipc_hostname logger_timestamp
    RAWLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r_1 .. r_n
        n_remissions rem_1 .. rem_m ipc_timestamp ipc_hostname logger_timestamp
    ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp

A FLASER's ``x y theta`` is the log's pose of the laser (SLAM-corrected in the ``radish-corrected`` logs)
and becomes :attr:`LaserScan.pose`; ``odom_*`` becomes :attr:`LaserScan.odom`. FLASER beams are spread
evenly over 180 deg (-90 to +90). ROBOTLASER1 carries both the laser and the robot pose, so the laser's
mounting becomes ``T_base_laser`` and the robot pose both ``odom`` and ``pose``. RAWLASER1 has no pose: its
odometry is interpolated from the ODOM lines at the scan's timestamp. ``stamp`` is the ipc_timestamp.

FLASER lines carry no maximum range, and SICK lasers report "no return" as a maximum reading (81.91 m in
mit-csail, ~51.15 m in edmonton, 32.767 m in orebro). :func:`detect_max_reading` finds that spike at the
top of the log's range histogram, and readings at or above it are invalid.

A log whose last line is cut mid-record (a logger stopped while writing; the line has no newline and fewer
fields than its message holds) is read without that record, with a :class:`~lidarslam.io.ReaderWarning`
naming the file and the line. Any other malformed line raises :class:`ReaderError`.
"""

from __future__ import annotations

import gzip
import math
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, ScanError, WriterError
from lidarslam.geometry import SE2
from lidarslam.io import ReaderWarning
from lidarslam.io._scan_common import floats, integer, number, numbered_lines
from lidarslam.types import LaserScan

LASER_MESSAGES = ("FLASER", "ROBOTLASER1", "RAWLASER1")
KNOWN_MESSAGES = frozenset(
    {"FLASER", "RLASER", "ROBOTLASER0", "ROBOTLASER1", "ROBOTLASER2", "ODOM", "PARAM", "SYNC", "NEFF", "TRUEPOS"}
    | {f"RAWLASER{i}" for i in range(1, 5)}
    | {"LASER3", "LASER4", "REMISSIONFLASER", "GPS-GPGGA", "GPS-RMC", "SONAR", "BUMPER", "VECTORMOVE"}
)
# A "no return" spike: this share of all readings within 0.5 % of the log's maximum, 3x its neighbourhood.
_SPIKE_BAND = 0.005
_SPIKE_MIN_SHARE = 0.0005
_SPIKE_RATIO = 3.0


@dataclass
class _Laser:
    lineno: int
    ranges: NDArray[np.float64]
    angles: NDArray[np.float64]
    stamp: float
    pose: SE2 | None
    odom: SE2 | None
    T_base_laser: SE2
    max_range: float | None  # from the message, when it has one


def _flaser_angles(n: int) -> NDArray[np.float64]:
    return np.asarray(np.linspace(-0.5 * math.pi, 0.5 * math.pi, n), dtype=np.float64)


def _parse_flaser(t: list[str], path: Path, lineno: int) -> _Laser:
    if len(t) < 2:
        raise ReaderError(f"{path}: line {lineno}: FLASER has no beam count")
    n = integer(t[1], path, lineno, "FLASER beam count")
    if n <= 0 or len(t) < n + 9:
        raise ReaderError(f"{path}: line {lineno}: FLASER with {n} beams needs {n + 9} fields, has {len(t)}")
    ranges = floats(t[2 : 2 + n], path, lineno, "FLASER range", first_field=2)
    tail = floats(t[2 + n : 9 + n], path, lineno, "FLASER pose/timestamp", first_field=2 + n)
    return _Laser(
        lineno, ranges, _flaser_angles(n), float(tail[6]), SE2(*tail[0:3]), SE2(*tail[3:6]), SE2.identity(), None
    )


def _parse_laser_config(t: list[str], path: Path, lineno: int) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """The shared head of ROBOTLASER1 / RAWLASER1: config (6,), ranges (n,), index of the token after them."""
    kind = t[0]
    if len(t) < 9:
        raise ReaderError(f"{path}: line {lineno}: {kind} needs at least 9 fields, has {len(t)}")
    cfg = floats(t[1:7], path, lineno, f"{kind} config", first_field=1)
    n = integer(t[8], path, lineno, f"{kind} beam count")
    if n <= 0 or len(t) < 10 + n:
        raise ReaderError(f"{path}: line {lineno}: {kind} with {n} beams has only {len(t)} fields")
    ranges = floats(t[9 : 9 + n], path, lineno, f"{kind} range", first_field=9)
    n_rem = integer(t[9 + n], path, lineno, f"{kind} remission count")
    return cfg, ranges, 10 + n + max(n_rem, 0)


def _laser_angles(cfg: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    start, res = float(cfg[1]), float(cfg[3])
    return np.asarray(start + res * np.arange(n, dtype=np.float64), dtype=np.float64)


def _parse_robotlaser(t: list[str], path: Path, lineno: int) -> _Laser:
    cfg, ranges, k = _parse_laser_config(t, path, lineno)
    if len(t) < k + 12:
        raise ReaderError(f"{path}: line {lineno}: ROBOTLASER1 needs {k + 12} fields, has {len(t)}")
    tail = floats(t[k : k + 12], path, lineno, "ROBOTLASER1 pose/timestamp", first_field=k)
    laser, robot = SE2(*tail[0:3]), SE2(*tail[3:6])
    return _Laser(
        lineno,
        ranges,
        _laser_angles(cfg, ranges.size),
        float(tail[11]),
        robot,
        robot,
        robot.between(laser),
        float(cfg[4]),
    )


def _parse_rawlaser(t: list[str], path: Path, lineno: int) -> _Laser:
    cfg, ranges, k = _parse_laser_config(t, path, lineno)
    if len(t) < k + 1:
        raise ReaderError(f"{path}: line {lineno}: {t[0]} has no timestamp")
    stamp = number(t[k], path, lineno, f"{t[0]} timestamp")
    return _Laser(lineno, ranges, _laser_angles(cfg, ranges.size), stamp, None, None, SE2.identity(), float(cfg[4]))


def detect_max_reading(ranges: NDArray[np.float64]) -> float | None:
    """The "no return" reading of a log, or None when its largest readings look like real returns.

    ranges: all readings of the log (any shape), metres. A spike of at least 0.05 % of the readings within
    0.5 % of the maximum, three times denser than the 1 % below it, is a no-return code; returns the lower
    edge of that band (readings at or above it are invalid).
    """
    r = ranges[np.isfinite(ranges)]
    if r.size == 0:
        return None
    top = float(r.max())
    edge = top * (1.0 - _SPIKE_BAND)
    in_band = int(np.count_nonzero(r >= edge))
    below = int(np.count_nonzero((r >= top * (1.0 - 3.0 * _SPIKE_BAND)) & (r < edge)))
    if in_band >= _SPIKE_MIN_SHARE * r.size and in_band >= _SPIKE_RATIO * max(below, 1):
        return edge
    return None


def _interpolate_odom(stamp: float, odom_t: NDArray[np.float64], odom_xyt: NDArray[np.float64]) -> SE2 | None:
    if odom_t.size == 0:
        return None
    x = float(np.interp(stamp, odom_t, odom_xyt[:, 0]))
    y = float(np.interp(stamp, odom_t, odom_xyt[:, 1]))
    theta = float(np.interp(stamp, odom_t, np.unwrap(odom_xyt[:, 2])))
    return SE2(x, y, theta)


_PARSERS = {"FLASER": _parse_flaser, "ROBOTLASER1": _parse_robotlaser, "RAWLASER1": _parse_rawlaser}
# the fields after the beams (and remissions) of a whole line, ipc_hostname and logger_timestamp included
_TAIL_FIELDS = {"ROBOTLASER1": 14, "RAWLASER1": 3}
_ODOM_FIELDS = 10


def _complete_fields(t: list[str]) -> int | None:
    """How many fields the whole line of the message ``t[0]`` holds, from the counts in ``t``; None when a
    count is itself missing or not an integer (the line ends before it)."""
    try:
        if t[0] == "FLASER":
            return int(t[1]) + 11
        if t[0] == "ODOM":
            return _ODOM_FIELDS
        n = int(t[8])
        return 10 + n + max(int(t[9 + n]), 0) + _TAIL_FIELDS[t[0]]
    except (IndexError, ValueError):
        return None


def _cut_record(t: list[str]) -> str | None:
    """Why the unterminated last line ``t`` is a record cut short, or None when it is whole (or no message
    this reader parses)."""
    parsed = (*_PARSERS, "ODOM")
    if t[0] not in parsed:
        cut_name = any(name.startswith(t[0]) for name in parsed)
        return f"{t[0]!r}, the start of a message name" if cut_name and len(t) == 1 else None
    need = _complete_fields(t)
    if need is None:
        return f"{t[0]} ending before its counts, {len(t)} fields"
    return f"{t[0]} with {len(t)} of its {need} fields" if len(t) < need else None


def read_carmen(path: str | Path, *, laser: str | None = None, range_max: float | None = None) -> list[LaserScan]:
    """All scans of one laser in a CARMEN log, in file order.

    laser: "FLASER", "ROBOTLASER1" or "RAWLASER1"; None takes the first of these the log contains (a log
    may hold the same laser under two messages). range_max: metres; readings at or above are invalid. None:
    the message's max range (ROBOTLASER1/RAWLASER1) or the detected no-return reading (FLASER).
    """
    p = Path(path)
    if laser is not None and laser not in _PARSERS:
        raise ReaderError(f"{p}: unknown CARMEN laser message {laser!r}; known: {', '.join(_PARSERS)}")
    found: dict[str, list[_Laser]] = {k: [] for k in _PARSERS}
    odom_rows: list[tuple[float, float, float, float]] = []
    for lineno, line in numbered_lines(p):
        t = line.split()
        if not t or t[0].startswith("#"):
            continue
        if not line.endswith("\n") and (cut := _cut_record(t)) is not None:  # only the last line lacks one
            warnings.warn(f"{p}: line {lineno}: the last line is cut mid-record ({cut}); read without it",
                          ReaderWarning, stacklevel=2)  # fmt: skip
            continue
        kind = t[0]
        if kind in _PARSERS and (laser is None or kind == laser):
            found[kind].append(_PARSERS[kind](t, p, lineno))
        elif kind == "ODOM":
            if len(t) < 8:
                raise ReaderError(f"{p}: line {lineno}: ODOM needs 8 fields, has {len(t)}")
            v = floats(t[1:8], p, lineno, "ODOM", first_field=1)
            odom_rows.append((float(v[6]), float(v[0]), float(v[1]), float(v[2])))
        elif kind not in KNOWN_MESSAGES and not kind.isupper():
            raise ReaderError(f"{p}: line {lineno}: {kind[:40]!r} is not a CARMEN message")
    chosen = laser or next((k for k in _PARSERS if found[k]), None)
    if chosen is None or not found[chosen]:
        wanted = laser or " / ".join(_PARSERS)
        raise ReaderError(f"{p}: no {wanted} laser messages in this CARMEN log")
    lasers = found[chosen]
    detected = None
    if range_max is None and chosen == "FLASER":
        detected = detect_max_reading(np.concatenate([las.ranges for las in lasers]))
    odom_arr = np.array(sorted(odom_rows), dtype=np.float64).reshape(-1, 4)
    scans: list[LaserScan] = []
    for las in lasers:
        limit = range_max if range_max is not None else (las.max_range if las.max_range else detected)
        # a reading equal to the limit is a no-return code, so the last valid value sits just below it
        rmax = math.inf if limit is None or limit <= 0 else math.nextafter(limit, 0.0)
        odom = las.odom if las.odom is not None else _interpolate_odom(las.stamp, odom_arr[:, 0], odom_arr[:, 1:])
        try:
            scans.append(
                LaserScan(
                    ranges=las.ranges,
                    angles=las.angles,
                    stamp=las.stamp,
                    range_min=0.0,
                    range_max=rmax,
                    odom=odom,
                    pose=las.pose,
                    T_base_laser=las.T_base_laser,
                )
            )
        except ScanError as err:
            raise ReaderError(f"{p}: line {las.lineno}: {err}") from err
    return scans


def sniff_carmen(head: bytes) -> bool:
    """The first line that is neither empty nor a ``#`` comment (of the first 50) starts with a CARMEN message."""
    for raw in head.splitlines()[:50]:
        tokens = raw.split()
        if not tokens or tokens[0].startswith(b"#"):
            continue
        return tokens[0].decode("latin-1") in KNOWN_MESSAGES
    return False


def iter_carmen(path: str | Path, **options: object) -> Iterator[LaserScan]:
    """:func:`read_carmen` as an iterator (the whole log is parsed first: max-range detection needs it)."""
    yield from read_carmen(path, **options)  # type: ignore[arg-type]


def _fmt(values: Iterable[float]) -> str:
    return " ".join("nan" if not math.isfinite(v) else f"{v:.9g}" for v in values)


def _is_flaser_layout(scan: LaserScan) -> bool:
    return scan.beam_count in (180, 181, 361) and np.allclose(scan.angles, _flaser_angles(scan.beam_count), atol=1e-9)


def _open_for_writing(p: Path) -> IO[str]:
    if p.suffix == ".gz":
        return gzip.open(p, "wt", encoding="ascii")
    return p.open("w", encoding="ascii")


def write_carmen(path: str | Path, scans: Iterable[LaserScan], *, hostname: str = "lidarslam") -> int:
    """Write scans as a CARMEN log (gzipped when the name ends in ``.gz``); returns the number written.

    Scans whose beams span -90..+90 deg in 180/181/361 steps become FLASER lines (invalid beams written as
    ``nan``), others ROBOTLASER1 lines (invalid beams as the max range). ``pose`` (else ``odom``, else the
    origin) and ``odom`` (else ``pose``) are written with 9 significant digits.
    """
    p = Path(path)
    count = 0
    try:
        with _open_for_writing(p) as fh:
            fh.write("# message formats defined: ODOM FLASER ROBOTLASER1\n# written by lidarslam\n")
            for scan in scans:
                pose = scan.pose or scan.odom or SE2.identity()
                odom = scan.odom or pose
                stamp = f"{scan.stamp:.6f} {hostname} {scan.stamp:.6f}"
                if _is_flaser_layout(scan) and scan.T_base_laser == SE2.identity():
                    r = np.where(scan.valid_mask(), scan.ranges, np.nan)
                    fh.write(
                        f"FLASER {scan.beam_count} {_fmt(r)} {_fmt(pose.as_vector())} "
                        f"{_fmt(odom.as_vector())} {stamp}\n"
                    )
                else:
                    fh.write(_robotlaser_line(scan, pose, stamp) + "\n")
                count += 1
    except OSError as err:
        raise WriterError(f"{p}: cannot write CARMEN log: {err}") from err
    return count


def _robotlaser_line(scan: LaserScan, pose: SE2, stamp: str) -> str:
    inc = float(np.median(np.diff(scan.angles))) if scan.beam_count > 1 else 0.0
    if scan.beam_count > 1 and not np.allclose(np.diff(scan.angles), inc, atol=1e-9):
        raise WriterError("ROBOTLASER1 needs evenly spaced beams")
    max_range = scan.range_max if math.isfinite(scan.range_max) else 81.91
    r = np.where(scan.valid_mask(), scan.ranges, max_range)
    laser = pose @ scan.T_base_laser
    fov = inc * (scan.beam_count - 1)
    return (
        f"ROBOTLASER1 0 {scan.angles[0]:.9g} {fov:.9g} {inc:.9g} {max_range:.9g} 0.01 0 "
        f"{scan.beam_count} {_fmt(r)} 0 {_fmt(laser.as_vector())} {_fmt(pose.as_vector())} "
        f"0 0 0 0 0 {stamp}"
    )
