"""Reading a ROS bag's topics: the message types the depth reader looks for, the connections of each topic, one
topic's messages deserialised in time order (errors naming the message), header stamps."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lidarslam.errors import ReaderError
from lidarslam.io.rosbag.bags import guarded_messages

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_TYPES = (ODOMETRY, POSE_STAMPED)


def header_stamp(header: Any, time_ns: int) -> float:
    """The header's stamp in seconds; the bag time when the stamp is zero."""
    sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
    return sec + 1e-9 * nsec if (sec or nsec) else time_ns * 1e-9


def namespace(topic: str) -> str:
    """The topic's namespace: ``/camera/depth`` of ``/camera/depth/image_raw``."""
    return topic.rsplit("/", 1)[0]


@dataclass(frozen=True)
class Topics:
    """The connections of each topic of an open bag and the message type of each topic."""

    conns: dict[str, list[Any]]
    types: dict[str, str]

    @classmethod
    def of(cls, reader: Any) -> Topics:
        conns: dict[str, list[Any]] = {}
        for c in reader.connections:
            conns.setdefault(c.topic, []).append(c)
        return cls(conns, {t: cs[0].msgtype for t, cs in conns.items()})

    def with_type(self, msgtype: str) -> list[str]:
        return sorted(t for t, typ in self.types.items() if typ == msgtype)


def topic_messages(reader: Any, topics: Topics, topic: str, p: Path, **window: int) -> Iterator[tuple[int, Any]]:
    """(bag time ns, deserialised message) of one topic, in time order."""
    for i, (conn, t, raw) in enumerate(guarded_messages(reader.messages(connections=topics.conns[topic], **window), p)):
        try:
            yield t, reader.deserialize(raw, conn.msgtype)
        except Exception as err:  # rosbags' serde errors on a corrupt payload
            raise ReaderError(f"{p}: message {i} on {topic} does not deserialise: {err}") from err
