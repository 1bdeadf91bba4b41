"""2D scan uploads: parse and validate what clients send (JSON or binary) and the compact binary stored form.

2D scan, binary (``application/octet-stream``, also the stored form, encoding ``ls2d-v1``), little-endian::

    offset size  field
    0      4     magic b"LS2D"
    4      2     version u16 = 1
    6      2     flags u16: bit0 odometry present, bit1 angles present
    8      4     seq u32 (0 .. 2**31-1)
    12     4     n u32, number of beams
    16     8     stamp f64, seconds
    24     24    odometry x, y, theta f64 (metres, radians; zeros when bit0 is clear)
    48     4n    ranges f32, metres (NaN, +inf or 0 = no return)
    48+4n  4n    angles f32, radians (only when bit1 is set; else the session's beam angles)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.service.upload_checks import MAX_ABS_RANGE_M, UploadError, check_finite, check_seq, float_list

SCAN_MAGIC = b"LS2D"
SCAN_HEADER = struct.Struct("<4sHHIId3d")
SCAN_ENCODING = "ls2d-v1"
F_ODOM, F_ANGLES = 1, 2


@dataclass(frozen=True, eq=False)
class ScanUpload:
    """A validated 2D scan: ranges (N,) float32 metres, angles (N,) float32 radians or None, odom (x, y, theta)."""

    seq: int
    stamp: float
    ranges: NDArray[np.float32]
    angles: NDArray[np.float32] | None
    odom: tuple[float, float, float] | None

    def encode(self) -> bytes:
        flags = (F_ODOM if self.odom is not None else 0) | (F_ANGLES if self.angles is not None else 0)
        odom = self.odom or (0.0, 0.0, 0.0)
        head = SCAN_HEADER.pack(SCAN_MAGIC, 1, flags, self.seq, self.ranges.size, self.stamp, *odom)
        parts = [head, self.ranges.astype("<f4").tobytes()]
        if self.angles is not None:
            parts.append(self.angles.astype("<f4").tobytes())
        return b"".join(parts)


def check_ranges(ranges: NDArray[np.float32], max_beams: int) -> NDArray[np.float32]:
    if ranges.ndim != 1 or ranges.size == 0:
        raise UploadError("ranges must be a non-empty list of numbers", 422, "ranges")
    if ranges.size > max_beams:
        raise UploadError(f"scan has {ranges.size} beams, the limit is {max_beams}", 413, "ranges")
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(ranges) & ((ranges < 0.0) | (ranges > MAX_ABS_RANGE_M))
        bad |= np.isneginf(ranges)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise UploadError(
            f"ranges[{i}] = {float(ranges[i])} is negative or beyond {MAX_ABS_RANGE_M} m"
            " (use NaN, +inf or 0 for no return)",
            422,
            "ranges",
        )
    return ranges


def check_angles(angles: NDArray[np.float32], n: int) -> NDArray[np.float32]:
    if angles.ndim != 1 or angles.size != n:
        raise UploadError(f"angles has {angles.size} values but ranges has {n}", 422, "angles")
    if not np.all(np.isfinite(angles)):
        raise UploadError("angles contain NaN or inf", 422, "angles")
    if np.any(np.abs(angles) > 4 * np.pi):
        raise UploadError("angles must be radians within [-4π, 4π]", 422, "angles")
    return angles


def parse_scan_json(obj: Any, *, max_seq: int, max_beams: int) -> ScanUpload:
    """A 2D scan from JSON: ``{"seq", "stamp", "ranges": [...], "angles"?: [...], "odom"?: [x, y, theta]}``."""
    if not isinstance(obj, dict):
        raise UploadError("the JSON body must be an object", 422)
    unknown = set(obj) - {"seq", "stamp", "ranges", "angles", "odom"}
    if unknown:
        raise UploadError(f"unknown fields: {sorted(unknown)}", 422)
    for key in ("seq", "stamp", "ranges"):
        if key not in obj:
            raise UploadError(f"missing field {key!r}", 422, key)
    seq = check_seq(obj["seq"], max_seq)
    stamp = check_finite(obj["stamp"], "stamp")
    ranges = check_ranges(float_list(obj["ranges"], "ranges", max_beams), max_beams)
    angles = None
    if obj.get("angles") is not None:
        angles = check_angles(float_list(obj["angles"], "angles", max_beams), ranges.size)
    odom = None
    if obj.get("odom") is not None:
        od = obj["odom"]
        if not isinstance(od, list) or len(od) != 3:
            raise UploadError("odom must be [x, y, theta]", 422, "odom")
        odom = (check_finite(od[0], "odom.x"), check_finite(od[1], "odom.y"), check_finite(od[2], "odom.theta"))
    return ScanUpload(seq, stamp, ranges, angles, odom)


def parse_scan_binary(body: bytes, *, max_seq: int, max_beams: int) -> ScanUpload:
    """A 2D scan from the LS2D binary layout (see the module docstring)."""
    if len(body) < SCAN_HEADER.size:
        raise UploadError(f"binary scan is {len(body)} bytes, shorter than its {SCAN_HEADER.size}-byte header")
    magic, version, flags, seq, n, stamp, ox, oy, oth = SCAN_HEADER.unpack_from(body)
    if magic != SCAN_MAGIC:
        raise UploadError(f"binary scan must start with {SCAN_MAGIC!r}, got {magic!r}")
    if version != 1:
        raise UploadError(f"binary scan version {version} is not supported (only 1)")
    if flags & ~(F_ODOM | F_ANGLES):
        raise UploadError(f"binary scan flags {flags:#x} has unknown bits")
    check_seq(seq, max_seq)
    if n == 0 or n > max_beams:
        raise UploadError(f"binary scan has {n} beams; allowed 1..{max_beams}", 422, "n")
    expected = SCAN_HEADER.size + 4 * n * (2 if flags & F_ANGLES else 1)
    if len(body) != expected:
        raise UploadError(f"binary scan with {n} beams must be {expected} bytes, got {len(body)}")
    stamp = check_finite(stamp, "stamp")
    ranges = check_ranges(np.frombuffer(body, "<f4", n, SCAN_HEADER.size).astype(np.float32), max_beams)
    angles = None
    if flags & F_ANGLES:
        angles = check_angles(np.frombuffer(body, "<f4", n, SCAN_HEADER.size + 4 * n).astype(np.float32), n)
    odom = None
    if flags & F_ODOM:
        odom = (check_finite(ox, "odom.x"), check_finite(oy, "odom.y"), check_finite(oth, "odom.theta"))
    return ScanUpload(seq, stamp, ranges, angles, odom)


def decode_scan(payload: bytes) -> ScanUpload:
    """The stored form back, read as it was stored: it passed :func:`parse_scan_binary`'s checks on upload, so
    nothing is checked again (the values are those the checks returned)."""
    _magic, _version, flags, seq, n, stamp, ox, oy, oth = SCAN_HEADER.unpack_from(payload)
    ranges = np.frombuffer(payload, "<f4", n, SCAN_HEADER.size).astype(np.float32)
    angles = None
    if flags & F_ANGLES:
        angles = np.frombuffer(payload, "<f4", n, SCAN_HEADER.size + 4 * n).astype(np.float32)
    odom = (float(ox), float(oy), float(oth)) if flags & F_ODOM else None
    return ScanUpload(seq, float(stamp), ranges, angles, odom)
