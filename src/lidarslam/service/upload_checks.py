"""What both upload formats share: :class:`UploadError` (an HTTP 4xx with the field at fault) and the checks
of single values (sequence numbers, finite numbers, number lists, poses, intrinsics)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ServiceError

MAX_ABS_RANGE_M = 1000.0  # a range or depth beyond this is an error, not a far return
MAX_IMU_SAMPLES = 4096  # per frame: 4 s of a 1 kHz IMU, 40 s of a phone's 100 Hz
IMU_MAX_LEAD_S = 0.2  # a frame's samples may run this far past its stamp (the prior needs the one after it)
IMU_MAX_AGE_S = 60.0  # ... and start at most this long before it
MAX_ABS_ACCEL_M_S2 = 160.0  # 16 g, the full scale of phone accelerometers
MAX_ABS_GYRO_RAD_S = 35.0  # 2000 deg/s, the full scale of phone gyroscopes


class UploadError(ServiceError):
    """An upload that cannot be accepted; ``status`` is the HTTP status to answer with (4xx)."""

    def __init__(self, message: str, status: int = 400, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.field = field


def json_nodes(raw: str | bytes) -> int:
    """An upper bound on the values in a JSON text, from its structural characters (commas, brackets and colons;
    those inside strings count too): 8 ms for 15 MB, where parsing ``[{},{},…]`` costs seconds and 20x its size
    in Python objects. Counted by numpy, which releases the GIL: ``bytes.count`` took 22 ms holding it, which the
    event loop waited for while JSON bodies arrived in a loop."""
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else raw
    chars = np.frombuffer(data, dtype=np.uint8)
    return sum(int(np.count_nonzero(chars == ord(c))) for c in ",[{:") + 1


def parse_json_bounded(raw: str | bytes, max_nodes: int, name: str) -> Any:
    """``json.loads(raw)`` when it holds at most ``max_nodes`` values (see :func:`json_nodes`); else UploadError 413
    before parsing anything. Malformed JSON is UploadError 400."""
    import json

    nodes = json_nodes(raw)
    if nodes > max_nodes:
        raise UploadError(f"{name} holds up to {nodes} JSON values, the limit is {max_nodes}", 413, name)
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as err:  # RecursionError: [[[[...]]]]
        raise UploadError(f"{name} is not valid JSON: {err}", 400, name) from err


def check_seq(value: Any, max_seq: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UploadError(f"seq must be an integer, got {type(value).__name__}", 422, "seq")
    if not 0 <= value <= max_seq:
        raise UploadError(f"seq {value} is out of range [0, {max_seq}]", 422, "seq")
    return value


def check_finite(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UploadError(f"{name} must be a number, got {type(value).__name__}", 422, name)
    try:
        out = float(value)
    except OverflowError as err:  # an integer of hundreds of digits
        raise UploadError(f"{name} is an integer of {len(str(abs(value)))} digits, beyond float64", 422, name) from err
    if not np.isfinite(out):
        raise UploadError(f"{name} must be finite, got {out}", 422, name)
    return out


def float_list(value: Any, name: str, max_len: int) -> NDArray[np.float32]:
    if not isinstance(value, list):
        raise UploadError(f"{name} must be a list of numbers", 422, name)
    if len(value) > max_len:
        raise UploadError(f"{name} has {len(value)} values, the limit is {max_len}", 413, name)
    out = np.empty(len(value), dtype=np.float32)
    for i, v in enumerate(value):
        if v is None:  # JSON has no NaN: null means no return
            out[i] = np.nan
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise UploadError(f"{name}[{i}] must be a number or null, got {type(v).__name__}", 422, name)
        elif v != v:  # JSON NaN (Python's json reads it): no return, as null
            out[i] = np.nan
        else:
            out[i] = np.float32(v) if abs(v) < 3e38 else np.float32(np.inf if v > 0 else -np.inf)  # no float(10**400)
    return out


def check_pose_matrix(value: Any, name: str = "pose") -> NDArray[np.float64]:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as err:  # OverflowError: an integer beyond float64
        raise UploadError(f"{name} must be 16 numbers (a row-major 4x4 matrix)", 422, name) from err
    if T.size != 16:
        raise UploadError(f"{name} must have 16 numbers (row-major 4x4), got {T.size}", 422, name)
    T = T.reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise UploadError(f"{name} contains NaN or inf", 422, name)
    return T


def check_intrinsics(value: Any, width: int, height: int, name: str = "intrinsics") -> tuple[float, ...]:
    if isinstance(value, dict):
        try:
            vals = [value[k] for k in ("fx", "fy", "cx", "cy")]
        except KeyError as err:
            raise UploadError(f"{name} needs fx, fy, cx, cy (missing {err.args[0]})", 422, name) from err
    elif isinstance(value, (list, tuple)) and len(value) == 4:
        vals = list(value)
    else:
        raise UploadError(f"{name} must be an object with fx, fy, cx, cy", 422, name)
    fx, fy, cx, cy = (check_finite(v, f"{name}.{k}") for v, k in zip(vals, ("fx", "fy", "cx", "cy"), strict=True))
    if fx <= 0 or fy <= 0:
        raise UploadError(f"{name}: fx and fy must be positive, got {fx}, {fy}", 422, name)
    if width > 0 and not (0 <= cx <= width and 0 <= cy <= height):
        raise UploadError(f"{name}: principal point ({cx}, {cy}) lies outside the {width}x{height} image", 422, name)
    return (fx, fy, cx, cy)


def check_imu_samples(stamps: NDArray[np.float64], accel: NDArray[np.float64], gyro: NDArray[np.float64],
                      frame_stamp: float, name: str = "imu") -> None:
    """A frame's inertial samples: stamps (N,) s strictly increasing, within [frame_stamp - IMU_MAX_AGE_S,
    frame_stamp + IMU_MAX_LEAD_S]; accel (N, 3) m/s² and gyro (N, 3) rad/s finite and within the full scale
    of a phone's sensors. Raises UploadError naming the field (``imu.stamps``, ``imu.accel``, ``imu.gyro``)."""
    n = len(stamps)
    if n > MAX_IMU_SAMPLES:
        raise UploadError(f"{name} has {n} samples, the limit is {MAX_IMU_SAMPLES} a frame", 413, f"{name}.stamps")
    for arr, key in ((accel, "accel"), (gyro, "gyro")):
        if arr.shape != (n, 3):
            raise UploadError(f"{name}.{key} must be {n} rows of 3 numbers (one per stamp), got shape {arr.shape}",
                              422, f"{name}.{key}")
    for arr, key in ((stamps, "stamps"), (accel, "accel"), (gyro, "gyro")):
        if not np.all(np.isfinite(arr)):
            i = int(np.nonzero((~np.isfinite(arr.reshape(n, -1))).any(axis=1))[0][0])
            raise UploadError(f"{name}.{key}[{i}] is not finite", 422, f"{name}.{key}")
    if n == 0:
        return
    steps = np.diff(stamps)
    if np.any(steps <= 0):
        i = int(np.nonzero(steps <= 0)[0][0]) + 1
        raise UploadError(f"{name}.stamps[{i}] = {stamps[i]!r} does not increase", 422, f"{name}.stamps")
    if stamps[-1] > frame_stamp + IMU_MAX_LEAD_S:
        raise UploadError(f"{name}.stamps[{n - 1}] = {stamps[-1]!r} is more than {IMU_MAX_LEAD_S} s after the"
                          f" frame's stamp {frame_stamp!r} (same clock as the frames?)", 422, f"{name}.stamps")
    if stamps[0] < frame_stamp - IMU_MAX_AGE_S:
        raise UploadError(f"{name}.stamps[0] = {stamps[0]!r} is more than {IMU_MAX_AGE_S} s before the frame's"
                          f" stamp {frame_stamp!r} (same clock as the frames?)", 422, f"{name}.stamps")
    for arr, key, limit, unit in ((accel, "accel", MAX_ABS_ACCEL_M_S2, "m/s²"),
                                  (gyro, "gyro", MAX_ABS_GYRO_RAD_S, "rad/s")):
        big = np.abs(arr) > limit
        if big.any():
            i, k = (int(v[0]) for v in np.nonzero(big))
            raise UploadError(f"{name}.{key}[{i}][{k}] = {arr[i, k]!r} is beyond ±{limit} {unit}", 422, f"{name}.{key}")


def check_rotation_matrix(value: Any, name: str) -> list[float]:
    """A 3x3 rotation as 9 numbers, row-major: finite, orthonormal to 1e-6, determinant +1."""
    if not isinstance(value, (list, tuple)) or len(value) != 9:
        raise UploadError(f"{name} must be 9 numbers (a row-major 3x3 rotation)", 422, name)
    vals = [check_finite(v, name) for v in value]
    R = np.array(vals).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise UploadError(f"{name} is not a rotation (orthonormal, determinant +1)", 422, name)
    return vals
