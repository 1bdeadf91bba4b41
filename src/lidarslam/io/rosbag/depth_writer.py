"""Writers of depth-camera ROS bags (ROS1 ``.bag``, ROS2 sqlite3 / mcap), the inverse of
:mod:`lidarslam.io.rosbag.depth`: roundtrip tests and exports.

:func:`depth_bag_messages` builds the messages of a capture (Image, CameraInfo, Imu, /tf_static, Odometry) as
``(topic, type, bag time ns, message)`` tuples that a test may edit before :func:`write_bag_messages` writes them;
:func:`encode_compressed_depth` writes the image_transport compressed formats the reader decodes.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import WriterError
from lidarslam.io.rosbag.bags import bag_writer
from lidarslam.io.rosbag.depth_image import COMPRESSED_IMAGE, CONFIG_HEADER, DEPTH_ENCODINGS, IMAGE
from lidarslam.io.rosbag.topics import CAMERA_INFO, IMU, ODOMETRY, POSE_STAMPED, TF_MESSAGE, namespace
from lidarslam.types.depth import DepthFrame, ImuSamples

_TF_MSGDEF = "geometry_msgs/TransformStamped[] transforms"
#: depth_bag_messages' transports: the raw Image or a CompressedImage sub-topic of image_transport
DEPTH_TRANSPORTS = ("raw", "compressedDepth", "compressed")

#: one message to write: (topic, message type, bag time ns, message object of the bag's typestore)
BagMessage = tuple[str, str, int, Any]


def depth_typestore(ros1: bool) -> Any:
    """The rosbags typestore of ROS1 Noetic or ROS2 Humble, with tf2_msgs/TFMessage (Noetic's lacks it)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if TF_MESSAGE not in store.types:
        store.register(get_types_from_msg(_TF_MSGDEF, TF_MESSAGE))
    return store


def _header(store: Any, stamp: float, frame_id: str, seq: int, ros1: bool) -> Any:
    t = store.types
    sec = int(np.floor(stamp))
    time = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9) % 1_000_000_000)
    if ros1:
        return t["std_msgs/msg/Header"](seq=seq, stamp=time, frame_id=frame_id)
    return t["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def tf_static_message(store: Any, transforms: Iterable[tuple[str, str, NDArray[np.float64]]], stamp: float,
                      ros1: bool) -> Any:
    """A tf2_msgs/TFMessage of (parent frame, child frame, T_parent_child (4, 4)) transforms."""
    from lidarslam.geometry.se3 import quaternion_from_matrix

    t = store.types
    out = []
    for parent, child, T in transforms:
        tq, q = quaternion_from_matrix(T)
        transform = t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](*map(float, tq)),
                                                     rotation=t["geometry_msgs/msg/Quaternion"](*map(float, q)))
        out.append(t["geometry_msgs/msg/TransformStamped"](header=_header(store, stamp, parent, 0, ros1),
                                                           child_frame_id=child, transform=transform))
    return t[TF_MESSAGE](transforms=out)


def pose_message(store: Any, msgtype: str, T_world_body: NDArray[np.float64], stamp: float, *, world_frame: str,
                 body_frame: str, seq: int, ros1: bool) -> Any:
    """A nav_msgs/Odometry (child frame ``body_frame``, zero twist) or geometry_msgs/PoseStamped of a pose."""
    from lidarslam.geometry.se3 import quaternion_from_matrix

    t = store.types
    tq, q = quaternion_from_matrix(T_world_body)
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](*map(float, tq)),
                                       orientation=t["geometry_msgs/msg/Quaternion"](*map(float, q)))
    header = _header(store, stamp, world_frame, seq, ros1)
    if msgtype == POSE_STAMPED:
        return t[POSE_STAMPED](header=header, pose=pose)
    zero = t["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)
    twist = t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                       covariance=np.zeros(36))
    return t[ODOMETRY](header=header, child_frame_id=body_frame,
                       pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)), twist=twist)


def _png(code: NDArray[np.uint16], level: int) -> bytes:
    """A single-channel 16-bit PNG of a (H, W) uint16 array."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(code, dtype=np.uint16)).save(buf, format="PNG", compress_level=level)
    return buf.getvalue()


def _rvl(code: NDArray[np.uint16]) -> bytes:
    """RVL of a (H, W) uint16 array as compressed_depth_image_transport writes it: uint32 cols, rows, then the runs
    ``zeros, nonzeros, zigzag(delta)...`` as VLE nibbles (3 bits, 0x8 = more), 8 to a little-endian uint32 word,
    first nibble in the top bits, the last word padded with zero nibbles."""
    flat = code.ravel().astype(np.int64)
    nonzero = flat != 0
    change = np.flatnonzero(np.diff(nonzero.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    lengths = np.diff(bounds).tolist()
    if nonzero[0]:
        lengths.insert(0, 0)  # every run pair starts with its zeros
    if len(lengths) % 2:
        lengths.append(0)  # and ends with its nonzeros
    values = flat[nonzero]
    deltas = np.diff(values, prepend=0)
    zigzag = np.where(deltas >= 0, 2 * deltas, -2 * deltas - 1).tolist()
    numbers: list[int] = []
    k = 0
    for zeros, nonzeros in zip(lengths[0::2], lengths[1::2], strict=True):
        numbers += [zeros, nonzeros, *zigzag[k : k + nonzeros]]
        k += nonzeros
    nums = np.asarray(numbers, dtype=np.int64)
    count = np.maximum(1, (np.floor(np.log2(np.maximum(nums, 1))).astype(np.int64) + 3) // 3)
    count[nums == 0] = 1
    owner = np.repeat(np.arange(nums.size), count)
    position = np.arange(owner.size) - np.repeat(np.cumsum(count) - count, count)
    nibbles = (nums[owner] >> (3 * position)) & 7
    nibbles |= np.where(position < count[owner] - 1, 8, 0)
    nibbles = np.concatenate([nibbles, np.zeros(-nibbles.size % 8, np.int64)]).reshape(-1, 8)
    words = (nibbles << np.arange(28, -4, -4)).sum(axis=1).astype("<u4")
    h, w = code.shape
    return struct.pack("<II", w, h) + words.tobytes()


def encode_compressed_depth(depth: NDArray[np.floating[Any]], encoding: str, *, transport: str = "compressedDepth",
                            depth_max_m: float = 10.0, depth_quantization: float = 100.0,
                            png_level: int = 6, codec: str = "png") -> tuple[str, bytes]:
    """(format, data) of a ``sensor_msgs/CompressedImage`` of a (H, W) depth image in metres (0 / NaN: no return).

    ``compressedDepth`` (compressed_depth_image_transport's PNG codec): the 12-byte ConfigHeader
    (``<iff``: INV_DEPTH = 0, depthParam A, B) then a 16-bit PNG. 16UC1 holds millimetres, those beyond
    ``depth_max_m`` zeroed (A = B = 0); 32FC1 holds the inverse-depth code ``q = trunc(A / z + B)`` with
    ``A = d_q (d_q + 1)``, ``B = 1 - A / depth_max_m`` (``d_q = depth_quantization``; float32 as the publisher),
    q = 0 for no return and for ``z >= depth_max_m``, saturated at 65535 below ``A / (65535 - B)`` (0.15 m by
    default) where the publisher's cast overflows. ``compressed`` (compressed_image_transport): 16UC1 only,
    the millimetre PNG alone, format ``"16UC1; png compressed "``. ``codec="rvl"``: compressedDepth with the
    RVL image (:func:`_rvl`) in place of the PNG."""
    if encoding not in DEPTH_ENCODINGS:
        raise WriterError(f"encoding {encoding!r}: write 16UC1 or 32FC1")
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if transport == "compressed":
        if encoding != "16UC1":
            raise WriterError(f"compressed_image_transport writes 16-bit PNGs: {encoding} needs compressedDepth")
        mm = np.where(valid, np.clip(np.round(d.astype(np.float64) * 1000.0), 0, 65535), 0).astype(np.uint16)
        return "16UC1; png compressed ", _png(mm, png_level)
    if transport != "compressedDepth":
        raise WriterError(f"transport {transport!r}: write compressedDepth or compressed")
    if codec not in ("png", "rvl"):
        raise WriterError(f"compressedDepth codec {codec!r}: write png or rvl")
    if encoding == "16UC1":
        mm = np.where(valid, np.clip(np.round(d.astype(np.float64) * 1000.0), 0, 65535), 0)
        mm[mm > np.floor(depth_max_m * 1000.0)] = 0  # the publisher's unsigned short of depth_max in mm
        header, code = CONFIG_HEADER.pack(0, 0.0, 0.0), mm.astype(np.uint16)
    else:
        z0, zmax = np.float32(depth_quantization), np.float32(depth_max_m)
        a = np.float32(z0 * (z0 + np.float32(1.0)))
        b = np.float32(np.float32(1.0) - a / zmax)
        inside = valid & (d < zmax)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(inside, a / np.where(inside, d, np.float32(1.0)) + b, np.float32(0.0))
        code = np.clip(np.trunc(q), 0, 65535).astype(np.uint16)
        header = CONFIG_HEADER.pack(0, float(a), float(b))
    return f"{encoding}; compressedDepth {codec}", header + (_png(code, png_level) if codec == "png" else _rvl(code))


def depth_bag_messages(
    frames: Iterable[DepthFrame],
    *,
    ros1: bool,
    imu: ImuSamples | None = None,
    encoding: str = "16UC1",
    depth_topic: str = "/camera/depth/image_raw",
    imu_topic: str = "/camera/imu",
    camera_frame: str = "camera_depth_optical_frame",
    imu_frame: str | None = None,
    T_camera_imu: NDArray[np.float64] | None = None,
    bigendian: bool = False,
    row_padding: int = 0,
    odometry_topic: str | None = None,
    transport: str = "raw",
    depth_max_m: float = 10.0,
    codec: str = "png",
) -> list[BagMessage]:
    """The messages of a depth capture: each frame's Image (depth as 16UC1 mm, invalid 0, or 32FC1 m, invalid
    NaN; ``row_padding`` bytes after each row, so ``step`` > width x pixel size) and a CameraInfo at its stamp,
    the IMU samples (accel and gyro as given; frame ``imu_frame``, default ``camera_frame``) and, with
    ``T_camera_imu``, one /tf_static TFMessage making ``imu_frame`` a child of ``camera_frame``; with
    ``odometry_topic``, each frame's ``T_world_camera`` as a nav_msgs/Odometry of ``camera_frame``. With
    ``transport`` ``"compressedDepth"`` or ``"compressed"`` the images are CompressedImages on
    ``<depth_topic>/<transport>`` (:func:`encode_compressed_depth`, ``depth_max_m``, ``codec`` png or rvl),
    CameraInfo unchanged."""
    if encoding not in DEPTH_ENCODINGS:
        raise WriterError(f"encoding {encoding!r}: write 16UC1 or 32FC1")
    if transport not in DEPTH_TRANSPORTS:
        raise WriterError(f"transport {transport!r}: write one of {', '.join(DEPTH_TRANSPORTS)}")
    store = depth_typestore(ros1)
    t = store.types
    info_topic = f"{namespace(depth_topic)}/camera_info"
    dtype = np.dtype(DEPTH_ENCODINGS[encoding][0]).newbyteorder(">" if bigendian else "<")
    out: list[BagMessage] = []
    frame_list = list(frames)
    t0 = min([f.stamp for f in frame_list] + ([float(imu.stamps[0])] if imu is not None and len(imu.stamps) else []))
    if T_camera_imu is not None:
        tf = tf_static_message(store, [(camera_frame, imu_frame or "imu", T_camera_imu)], t0, ros1)
        out.append(("/tf_static", TF_MESSAGE, round(t0 * 1e9), tf))
    for seq, f in enumerate(frame_list):
        header = _header(store, f.stamp, camera_frame, seq, ros1)
        if transport == "raw":
            image = _raw_image(t, f, header, encoding, dtype, bigendian, row_padding)
            out.append((depth_topic, IMAGE, round(f.stamp * 1e9), image))
        else:
            fmt, data = encode_compressed_depth(f.depth, encoding, transport=transport, depth_max_m=depth_max_m,
                                                codec=codec)
            image = t[COMPRESSED_IMAGE](header=header, format=fmt, data=np.frombuffer(data, np.uint8).copy())
            out.append((f"{depth_topic}/{transport}", COMPRESSED_IMAGE, round(f.stamp * 1e9), image))
        out.append((info_topic, CAMERA_INFO, round(f.stamp * 1e9), _camera_info(t, f, header, ros1)))
        if odometry_topic is not None and f.T_world_camera is not None:
            odo = pose_message(store, ODOMETRY, f.T_world_camera, f.stamp, world_frame="odom", body_frame=camera_frame,
                               seq=seq, ros1=ros1)
            out.append((odometry_topic, ODOMETRY, round(f.stamp * 1e9), odo))
    if imu is not None:
        out.extend(_imu_messages(store, imu, imu_topic, imu_frame or camera_frame, ros1))
    out.sort(key=lambda m: m[2])
    return out


def _raw_image(t: Any, f: DepthFrame, header: Any, encoding: str, dtype: np.dtype[Any], bigendian: bool,
               row_padding: int) -> Any:
    """The frame's sensor_msgs/Image: 16UC1 mm (invalid 0) or 32FC1 m (invalid NaN) as ``dtype`` (of that byte
    order), ``row_padding`` bytes after each row."""
    d = f.depth.astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    if encoding == "16UC1":
        px = np.where(valid, np.clip(np.round(d * 1000.0), 0, 65535), 0).astype(dtype)
    else:
        px = np.where(valid, d, np.nan).astype(dtype)
    h, w = f.shape
    rows = np.zeros((h, w * dtype.itemsize + row_padding), np.uint8)
    rows[:, : w * dtype.itemsize] = px.view(np.uint8).reshape(h, -1)
    return t[IMAGE](header=header, height=h, width=w, encoding=encoding, is_bigendian=int(bigendian),
                    step=rows.shape[1], data=rows.reshape(-1))


def _camera_info(t: Any, f: DepthFrame, header: Any, ros1: bool) -> Any:
    """The frame's sensor_msgs/CameraInfo: its K, no distortion (the field names are upper case in ROS1)."""
    h, w = f.shape
    k = f.K.reshape(-1).astype(np.float64)
    P = np.hstack([f.K, np.zeros((3, 1))]).reshape(-1)
    arrays = {"D": np.zeros(5), "K": k, "R": np.eye(3).reshape(-1), "P": P}
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return t[CAMERA_INFO](header=header, height=h, width=w, distortion_model="plumb_bob", binning_x=0,
                          binning_y=0, roi=roi, **{(n if ros1 else n.lower()): a for n, a in arrays.items()})


def _imu_messages(store: Any, imu: ImuSamples, topic: str, frame_id: str, ros1: bool) -> list[BagMessage]:
    """One sensor_msgs/Imu a sample (accel and gyro as given, no orientation estimate: REP 145)."""
    t = store.types
    vec, quat = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    unknown = np.zeros(9)
    unknown[0] = -1.0  # REP 145: no orientation estimate
    out: list[BagMessage] = []
    for seq, (s, a, g) in enumerate(zip(imu.stamps, imu.accel, imu.gyro, strict=True)):
        msg = t[IMU](header=_header(store, float(s), frame_id, seq, ros1),
                     orientation=quat(0.0, 0.0, 0.0, 1.0), orientation_covariance=unknown,
                     angular_velocity=vec(*map(float, g)), angular_velocity_covariance=np.zeros(9),
                     linear_acceleration=vec(*map(float, a)), linear_acceleration_covariance=np.zeros(9))
        out.append((topic, IMU, round(float(s) * 1e9), msg))
    return out


def write_bag_messages(path: str | Path, messages: Iterable[BagMessage], *, ros2: bool | None = None,
                       storage: str = "sqlite3", compression: str | None = None) -> int:
    """Write messages (of :func:`depth_typestore`'s types) to a bag; returns the count. ros2: None decides by
    the name (``.bag`` is ROS1); storage ``"sqlite3"`` or ``"mcap"``; compression ROS1 ``"bz2"`` / ``"lz4"``."""
    p = Path(path)
    as_ros2 = p.suffix != ".bag" if ros2 is None else ros2
    store = depth_typestore(not as_ros2)
    count = 0
    try:
        with bag_writer(p, ros2=as_ros2, storage=storage, compression=compression) as writer:
            conns: dict[str, Any] = {}
            for topic, msgtype, time_ns, msg in messages:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                data = store.serialize_cdr(msg, msgtype) if as_ros2 else store.serialize_ros1(msg, msgtype)
                writer.write(conns[topic], time_ns, data)
                count += 1
    except Exception as err:  # rosbags' WriterError, serde errors, OSError
        raise WriterError(f"{p}: cannot write bag: {err}") from err
    return count


def write_depth_rosbag(path: str | Path, frames: Iterable[DepthFrame], *, ros2: bool | None = None,
                       storage: str = "sqlite3", compression: str | None = None, **options: Any) -> int:
    """:func:`depth_bag_messages` (``options``) written by :func:`write_bag_messages`; returns the message count."""
    p = Path(path)
    as_ros2 = p.suffix != ".bag" if ros2 is None else ros2
    return write_bag_messages(p, depth_bag_messages(frames, ros1=not as_ros2, **options), ros2=as_ros2,
                              storage=storage, compression=compression)
