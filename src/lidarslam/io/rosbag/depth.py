"""Depth cameras in ROS1 bags (``.bag``) and ROS2 bags (folders with ``metadata.yaml``, ``.db3``, ``.mcap``).

A capture is one ``sensor_msgs/msg/Image`` depth topic (``16UC1`` millimetres or ``32FC1`` metres, as
``depth_image_proc`` and the RealSense / Azure Kinect / OAK drivers publish them; REP 118), the
``sensor_msgs/msg/CameraInfo`` of the same namespace (``/camera/depth/image_raw`` ->
``/camera/depth/camera_info``; its ``K`` at the image's width and height) and, optionally, a
``sensor_msgs/msg/Imu`` topic. Stamps are the messages' ``header.stamp`` (the bag's receive time only
when a header stamp is zero).

The IMU keeps the ROS convention of REP 145: at rest the accelerometer reads +9.81 m/s² *up*, the specific
force, where CoreMotion (iPhone captures, the mapper's default ``motion.accel_sign = -1``) reports minus
it; the samples declare it (``ImuSamples.accel_sign = 1``), so the mapper and ``lidarslam replay`` (a session's
``imu_accel_sign``) read them right without a setting. ``R_camera_imu`` comes from ``/tf_static`` when it
links the IMU's frame to the depth image's frame, else it is the identity (a note on the capture says which).
The reference trajectory is the poses of the bag's one ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped``
topic (or ``pose_topic=``), moved from the message's child frame to the depth camera by ``/tf_static``; never fed
to the mapper.

Frames load lazily: the bag's message times of the depth topic are listed once (a ROS1 bag's index, a
ROS2 bag's one pass over the topic), and frame i is read with a one-nanosecond time window, which
rosbags answers from the ROS1 index, the SQLite timestamp index or the MCAP chunk index without reading
the other frames (a 185 MB bag of 300 640x480 frames: +10 MB resident). A ROS1 bag whose index rosbags
refuses (an interrupted recording never wrote it) is read by the 2D reader's record scan, held in memory.
The writers are in :mod:`lidarslam.io.rosbag.depth_writer`.
Images and their compressed transports are decoded by :mod:`lidarslam.io.rosbag.depth_image`; the IMU and the
reference poses are read by :mod:`lidarslam.io.rosbag.motion`.
"""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError, ReaderError
from lidarslam.io.rosbag.bags import bag_path, guarded_messages, sniff_rosbag
from lidarslam.io.rosbag.depth_image import (
    COMPRESSED_IMAGE,
    DEPTH_ENCODINGS,
    DEPTH_IMAGE_TYPES,
    IMAGE,
    TRANSPORTS,
    base_topic,
    depth_from_compressed,
    depth_from_image,
)
from lidarslam.io.rosbag.motion import choose_imu_topic, choose_pose_topic, imu_samples, reference_poses, static_tree
from lidarslam.io.rosbag.records import ROS1_MAGIC, RecordScanReader
from lidarslam.io.rosbag.topics import CAMERA_INFO, Topics, header_stamp, namespace, topic_messages
from lidarslam.types.depth import Capture, DepthFrame, LazyFrames


def is_depth_rosbag(path: Path) -> bool:
    """A ROS1 bag file, a ROS2 bag folder, or a ROS2 storage file beside its metadata.yaml, that holds a
    sensor_msgs/Image topic, a CompressedImage on ``.../compressedDepth`` or one on ``.../compressed`` whose first
    message is 16UC1 (a LaserScan bag, with or without a JPEG camera, is a 2D log) or cannot be opened (the reader
    then says why)."""
    if path.is_dir():
        is_bag = (path / "metadata.yaml").is_file()
    elif path.suffix in (".db3", ".mcap"):
        is_bag = (path.parent / "metadata.yaml").is_file()
    else:
        try:
            with path.open("rb") as fh:
                is_bag = sniff_rosbag(path, fh.read(len(ROS1_MAGIC))) == "ros1"
        except OSError:
            return False
    if not is_bag:
        return False
    try:
        reader = _open(bag_path(path), path)[0]
    except ReaderError:
        return True
    try:
        topics = Topics.of(reader)
        if topics.with_type(IMAGE) or any(t.endswith("/compressedDepth") for t in topics.with_type(COMPRESSED_IMAGE)):
            return True
        for t in (t for t in topics.with_type(COMPRESSED_IMAGE) if t.endswith("/compressed")):
            first = next(topic_messages(reader, topics, t, path), None)
            if first is not None and _depth_encoding(first[1], COMPRESSED_IMAGE) in DEPTH_ENCODINGS:
                return True
        return False
    except ReaderError:
        return True
    finally:
        reader.close()


def _K_of(info: Any) -> NDArray[np.float64]:
    k = info.k if hasattr(info, "k") else info.K  # ROS2 spells the fields in lower case
    return np.asarray(k, dtype=np.float64).reshape(3, 3)


def _depth_encoding(msg: Any, msgtype: str) -> str:
    """The encoding of an Image, or the encoding part of a CompressedImage's format ("16UC1; compressedDepth")."""
    return str(msg.encoding) if msgtype == IMAGE else str(msg.format).partition(";")[0].strip()


def _choose_depth_topic(reader: Any, topics: Topics, depth_topic: str | None, p: Path) -> str:
    listing = ", ".join(f"{t} ({typ})" for t, typ in sorted(topics.types.items())) or "none"
    if depth_topic is not None:
        if depth_topic not in topics.types:
            raise ReaderError(f"{p}: no topic {depth_topic!r}; topics: {listing}")
        if topics.types[depth_topic] not in DEPTH_IMAGE_TYPES:
            raise ReaderError(f"{p}: topic {depth_topic!r} is {topics.types[depth_topic]}, not {IMAGE} or "
                              f"{COMPRESSED_IMAGE}")
        return depth_topic
    encodings = {}
    candidates = topics.with_type(IMAGE) + [t for t in topics.with_type(COMPRESSED_IMAGE)
                                            if base_topic(t, COMPRESSED_IMAGE) != t]
    for t in sorted(candidates):  # the first message's encoding tells depth from colour and infrared
        first = next(topic_messages(reader, topics, t, p), None)
        encodings[t] = _depth_encoding(first[1], topics.types[t]) if first is not None else "no messages"
    depth = [t for t, enc in encodings.items() if enc in DEPTH_ENCODINGS]
    # one camera recorded in several transports: the raw image, else compressedDepth (lossless), else compressed
    rank = {"": 0, **{tr: k + 1 for k, tr in enumerate(TRANSPORTS)}}
    by_base: dict[str, list[str]] = {}
    for t in depth:
        by_base.setdefault(base_topic(t, topics.types[t]), []).append(t)
    if len(by_base) == 1:
        return min(depth, key=lambda t: rank[t[len(base_topic(t, topics.types[t])) + 1 :]])
    if depth:
        raise ReaderError(f"{p}: several depth image topics ({', '.join(depth)}); choose one with depth_topic=")
    images = ", ".join(f"{t} ({enc})" for t, enc in encodings.items()) or "none"
    raise ReaderError(f"{p}: no 16UC1/32FC1 depth image topic; image topics: {images}; topics: {listing}")


def _camera_info(reader: Any, topics: Topics, depth_topic: str, p: Path) -> tuple[NDArray[np.float64], int, int]:
    info_topic = f"{namespace(base_topic(depth_topic, topics.types[depth_topic]))}/camera_info"
    if topics.types.get(info_topic) != CAMERA_INFO:
        others = ", ".join(topics.with_type(CAMERA_INFO)) or "none"
        raise ReaderError(f"{p}: no {CAMERA_INFO} on {info_topic} for {depth_topic} (camera_info topics: {others})")
    first = next(topic_messages(reader, topics, info_topic, p), None)
    if first is None:
        raise ReaderError(f"{p}: {info_topic} holds no messages")
    K = _K_of(first[1])
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ReaderError(f"{p}: message 0 on {info_topic}: K {K.tolist()} is not a pinhole matrix")
    return K, int(first[1].width), int(first[1].height)


def _depth_times(reader: Any, topics: Topics, topic: str, p: Path) -> list[int]:
    """The bag times (ns) of the topic's messages, in order, without deserialising them."""
    from rosbags.rosbag1 import Reader as Reader1

    owner = reader.readers[0]
    if isinstance(owner, Reader1):  # the index holds them: no chunk is read
        ids = {c.id for c in topics.conns[topic]}
        return sorted(e.time for cid, entries in owner.indexes.items() if cid in ids for e in entries)
    return [t for _, t, _ in guarded_messages(reader.messages(connections=topics.conns[topic]), p)]


def _open(bag: Path, p: Path) -> tuple[Any, str | None]:
    """An open reader of the bag and, when rosbags refused a ROS1 bag's index, a note on the record scan."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    try:
        reader.open()
    except Exception as err:  # rosbags' reader fails with ReaderError, AssertionError, struct.error ...
        if bag.is_dir():
            raise ReaderError(f"{p}: rosbags cannot open this bag: {err!r}") from err
        try:
            scanned = RecordScanReader(bag)
        except ReaderError as scan_err:
            raise ReaderError(f"{p}: rosbags cannot open this bag ({err!r}), nor a record scan: {scan_err}") from err
        return scanned, f"rosbags refused the bag's index ({err}): read by a record scan, the whole bag in memory"
    return reader, None


def read_depth_rosbag(path: str | Path, *, depth_topic: str | None = None, imu_topic: str | None = None,
                      pose_topic: str | None = None) -> Capture:
    """A :class:`Capture` of a bag's depth topic (the only 16UC1/32FC1 image topic when None; of one camera's
    transports the raw image, else compressedDepth, else compressed), its camera_info's
    K, the IMU topic (the only one, or the one nearest the depth topic's namespace) and as the reference the
    poses of ``pose_topic`` (default: the only nav_msgs/Odometry or geometry_msgs/PoseStamped topic).
    Frames load lazily and hold the bag open (closed when the capture is collected)."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such bag")
    bag = bag_path(p)
    reader, scanned = _open(bag, p)
    try:
        topics = Topics.of(reader)
        topic = _choose_depth_topic(reader, topics, depth_topic, p)
        K, width, height = _camera_info(reader, topics, topic, p)
        times = _depth_times(reader, topics, topic, p)
        if not times:
            raise ReaderError(f"{p}: {topic} holds no messages")
        first = next(topic_messages(reader, topics, topic, p))[1]
        msgtype = topics.types[topic]
        described = first.encoding if msgtype == IMAGE else f"{COMPRESSED_IMAGE} {first.format!r}"
        notes = [f"depth {topic} ({described}, {width}x{height}), K from "
                 f"{namespace(base_topic(topic, msgtype))}/camera_info"]
        notes.extend([scanned] if scanned else [])
        camera_frame = str(first.header.frame_id).lstrip("/")
        tree = static_tree(reader, topics, p)
        imu = reference = None
        chosen_imu, unchosen = choose_imu_topic(topics, imu_topic, topic, p)
        if chosen_imu is not None:
            imu, unchosen = imu_samples(reader, topics, chosen_imu, camera_frame, tree, p)
        notes.extend([unchosen] if unchosen else [])
        chosen_poses, unchosen = choose_pose_topic(topics, pose_topic, p)
        if chosen_poses is not None:
            reference, unchosen = reference_poses(reader, topics, chosen_poses, camera_frame, tree, p)
        notes.extend([unchosen] if unchosen else [])
    finally:
        reader.close()
    # frame i is the rank-th message at its bag time (two messages may share one nanosecond)
    ranks = [0] * len(times)
    for k in range(1, len(times)):
        ranks[k] = ranks[k - 1] + 1 if times[k] == times[k - 1] else 0
    state: dict[str, Any] = {"reader": reader} if scanned else {}

    def load(i: int) -> DepthFrame:
        if "reader" not in state:
            state["reader"] = _open(bag, p)[0]
            weakref.finalize(frames, state["reader"].close)
        where = f"{p}: message {i} on {topic}"
        window = {"start": times[i], "stop": times[i] + 1}
        msgs = [m for _, m in topic_messages(state["reader"], topics_open(), topic, p, **window)]
        if len(msgs) <= ranks[i]:
            raise ReaderError(f"{where}: the message is gone (bag changed since it was opened?)")
        msg = msgs[ranks[i]]
        if msgtype == COMPRESSED_IMAGE:
            depth = depth_from_compressed(msg, where, (width, height))
        else:
            depth = depth_from_image(msg, f"{where} ({msg.encoding}, step {msg.step})")
        if depth.shape != (height, width):
            raise ReaderError(f"{where}: image is {depth.shape[1]}x{depth.shape[0]}, its camera_info {width}x{height}")
        try:
            return DepthFrame(depth, K, header_stamp(msg.header, times[i]), i, None, None, where)
        except DepthError as err:
            raise ReaderError(str(err)) from err

    def topics_open() -> Topics:
        if "topics" not in state:
            state["topics"] = Topics.of(state["reader"])
        return state["topics"]

    frames = LazyFrames(len(times), load)
    return Capture(bag.stem if bag.is_file() else bag.name, frames, reference, imu, "rosbag", tuple(notes))
