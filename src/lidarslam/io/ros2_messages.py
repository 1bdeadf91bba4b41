"""ROS 2 messages (CDR, through ``rosbags``' Humble typestore) from numpy arrays: the ROS 2 flavour of an MCAP run.

Each builder returns the serialised message; :data:`TYPES` names the message type of each, and
:func:`message_definition` gives the ``ros2msg`` schema text an MCAP channel of that type carries. The types are
the ones ROS tools read (rviz, nav2's map_server, ``ros2 bag play``) and Foxglove displays as its own:
``sensor_msgs/LaserScan`` / ``PointCloud2``, ``tf2_msgs/TFMessage``, ``nav_msgs/Path`` / ``OccupancyGrid``,
``visualization_msgs/MarkerArray``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.io.foxglove_messages import occupancy_values, quaternion_xyzw

FloatArray = NDArray[np.float64]

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
PATH = "nav_msgs/msg/Path"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"


@cache
def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def message_definition(msgtype: str) -> str:
    """The ``ros2msg`` text of a message type, with its dependencies (what rosbag2 writes into a schema)."""
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return str(text)


@cache
def qos_metadata(latched: bool) -> dict[str, str]:
    """An MCAP channel's ``offered_qos_profiles`` as rosbag2 records it: reliable, keep last, and transient local
    for a ``latched`` topic (the map, ``/tf_static``: a subscriber that joins late still gets the last message)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2.metadata import dump_qos_v8

    zero = QosTime(0, 0)  # unspecified: the middleware's default (no deadline, no lifespan)
    durability = QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE
    qos = Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE, durability, zero, zero,
              QosLiveliness.AUTOMATIC, zero, False)
    return {"offered_qos_profiles": dump_qos_v8([qos])}


def _t(name: str) -> Any:
    return typestore().types[name]


def _serialize(msg: Any) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def _header(stamp_s: float, frame_id: str) -> Any:
    ns = max(0, round(stamp_s * 1e9))
    stamp = _t("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    return _t("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def _pose(T: FloatArray) -> Any:
    t, q = np.asarray(T, dtype=np.float64)[:3, 3], quaternion_xyzw(T)
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def tf_message(stamp_s: float, transforms: Sequence[tuple[str, str, FloatArray]]) -> bytes:
    """``/tf`` or ``/tf_static``: (parent, child, T_parent_child) each."""
    items = []
    for parent, child, T in transforms:
        t, q = np.asarray(T, dtype=np.float64)[:3, 3], quaternion_xyzw(T)
        transform = _t("geometry_msgs/msg/Transform")(
            translation=_t("geometry_msgs/msg/Vector3")(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=_t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        items.append(_t("geometry_msgs/msg/TransformStamped")(header=_header(stamp_s, parent), child_frame_id=child,
                                                                transform=transform))
    return _serialize(_t(TF_MESSAGE)(transforms=items))


def laser_scan(stamp_s: float, frame_id: str, ranges_m: FloatArray, angle_min_rad: float, angle_increment_rad: float,
               range_min_m: float, range_max_m: float, *, time_increment_s: float = 0.0) -> bytes:
    """``sensor_msgs/LaserScan`` stamped at its first-measured beam, ``time_increment_s`` between beams."""
    ranges = np.asarray(ranges_m, dtype=np.float32)
    return _serialize(_t(LASER_SCAN)(
        header=_header(stamp_s, frame_id), angle_min=float(angle_min_rad),
        angle_max=float(angle_min_rad + angle_increment_rad * (len(ranges) - 1)),
        angle_increment=float(angle_increment_rad), time_increment=float(time_increment_s), scan_time=0.0,
        range_min=float(range_min_m), range_max=min(float(range_max_m), float(np.finfo(np.float32).max)),
        ranges=ranges, intensities=np.zeros(0, np.float32)))


def point_cloud2(stamp_s: float, frame_id: str, points_m: FloatArray) -> bytes:
    """(N, 3) points (or (N, 2), z = 0) as an unordered cloud of float32 x, y, z."""
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim == 2 and p.shape[1] == 2:
        p = np.column_stack((p, np.zeros(len(p))))
    p = np.ascontiguousarray(p.reshape(-1, 3), dtype="<f4")
    field = _t("sensor_msgs/msg/PointField")
    fields = [field(name=n, offset=4 * k, datatype=field.FLOAT32, count=1) for k, n in enumerate("xyz")]
    return _serialize(_t(POINT_CLOUD2)(
        header=_header(stamp_s, frame_id), height=1, width=len(p), fields=fields, is_bigendian=False, point_step=12,
        row_step=12 * len(p), data=np.frombuffer(p.tobytes(), dtype=np.uint8), is_dense=True))


def path(stamp_s: float, frame_id: str, stamps_s: FloatArray, T_frame_body: FloatArray) -> bytes:
    stamped = _t("geometry_msgs/msg/PoseStamped")
    poses = [stamped(header=_header(float(t), frame_id), pose=_pose(T))
             for t, T in zip(stamps_s, T_frame_body, strict=True)]
    return _serialize(_t(PATH)(header=_header(stamp_s, frame_id), poses=poses))


def occupancy_grid(stamp_s: float, frame_id: str, probabilities: FloatArray, observed: NDArray[np.bool_],
                   resolution_m: float, origin_xy_m: Sequence[float]) -> bytes:
    values = occupancy_values(probabilities, observed)
    origin = np.eye(4)
    origin[:2, 3] = origin_xy_m
    header = _header(stamp_s, frame_id)
    info = _t("nav_msgs/msg/MapMetaData")(map_load_time=header.stamp, resolution=float(resolution_m),
                                          width=values.shape[1], height=values.shape[0], origin=_pose(origin))
    return _serialize(_t(OCCUPANCY_GRID)(header=header, info=info, data=values.reshape(-1)))


def loop_closure_markers(stamp_s: float, frame_id: str, starts_m: FloatArray, ends_m: FloatArray) -> bytes:
    """Accepted loop closures as one LINE_LIST marker (M segments start -> end)."""
    segments = np.stack([np.asarray(starts_m).reshape(-1, 3), np.asarray(ends_m).reshape(-1, 3)], axis=1)
    return _marker_array(stamp_s, frame_id, "loop_closures", "LINE_LIST", segments.reshape(-1, 3), (0.05, 0.0, 0.0),
                         (1.0, 0.3, 0.1))


def mesh_markers(stamp_s: float, frame_id: str, vertices_m: FloatArray, triangles: NDArray[np.int64]) -> bytes:
    """A triangle mesh as one TRIANGLE_LIST marker (three points a triangle: the marker has no indices)."""
    corners = np.asarray(vertices_m, dtype=np.float64)[np.asarray(triangles).reshape(-1)]
    return _marker_array(stamp_s, frame_id, "mesh", "TRIANGLE_LIST", corners, (1.0, 1.0, 1.0), (0.75, 0.75, 0.72))


def _marker_array(stamp_s: float, frame_id: str, ns: str, kind: str, points_m: FloatArray,
                  scale: tuple[float, float, float], rgb: tuple[float, float, float]) -> bytes:
    marker, point = _t("visualization_msgs/msg/Marker"), _t("geometry_msgs/msg/Point")
    pts = [point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in np.asarray(points_m).reshape(-1, 3)]
    m = marker(
        header=_header(stamp_s, frame_id), ns=ns, id=0, type=getattr(marker, kind), action=marker.ADD,
        pose=_pose(np.eye(4)), scale=_t("geometry_msgs/msg/Vector3")(x=scale[0], y=scale[1], z=scale[2]),
        color=_t("std_msgs/msg/ColorRGBA")(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0),
        lifetime=_t("builtin_interfaces/msg/Duration")(sec=0, nanosec=0), frame_locked=True, points=pts, colors=[],
        texture_resource="", texture=_t("sensor_msgs/msg/CompressedImage")(
            header=_header(stamp_s, frame_id), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=_t("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)
    return _serialize(_t(MARKER_ARRAY)(markers=[m]))
