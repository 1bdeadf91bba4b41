"""Foxglove schema messages (``foxglove-sdk``) from numpy arrays: what an MCAP run and the live WebSocket stream send.

Each builder takes arrays with units and frames named and returns one ``foxglove.messages`` object (protobuf on
the wire); :mod:`lidarslam.io.mcap_run` writes them into a file, :mod:`lidarslam.service.foxglove_live` streams
them. Poses are 4x4 ``T_parent_child`` matrices (planar ones lifted to z = 0).

Schemas: https://docs.foxglove.dev/docs/visualization/message-schemas/introduction
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    Grid,
    LaserScan,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    TriangleListPrimitive,
    Vector2,
    Vector3,
)
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]


def timestamp(stamp_s: float) -> Timestamp:
    """Seconds (>= 0) as a protobuf timestamp."""
    ns = max(0, round(stamp_s * 1e9))
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def quaternion_xyzw(T: FloatArray) -> FloatArray:
    """The rotation of a 4x4 transform as a unit quaternion (x, y, z, w)."""
    return np.asarray(Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat(), dtype=np.float64)


def _parts(T: FloatArray) -> tuple[Vector3, Quaternion]:
    t = np.asarray(T, dtype=np.float64)[:3, 3]
    q = quaternion_xyzw(T)
    return (Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose(T: FloatArray) -> Pose:
    position, orientation = _parts(T)
    return Pose(position=position, orientation=orientation)


def frame_transforms(stamp_s: float, parent: str, child: str, T_parent_child: FloatArray) -> FrameTransforms:
    """``/tf``: one transform, parent -> child."""
    translation, rotation = _parts(T_parent_child)
    return FrameTransforms(transforms=[FrameTransform(
        timestamp=timestamp(stamp_s), parent_frame_id=parent, child_frame_id=child,
        translation=translation, rotation=rotation)])


def pose_in_frame(stamp_s: float, frame_id: str, T_frame_body: FloatArray) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(stamp_s), frame_id=frame_id, pose=pose(T_frame_body))


def poses_in_frame(stamp_s: float, frame_id: str, T_frame_body: FloatArray) -> PosesInFrame:
    """The trajectory: (N, 4, 4) poses of the body in ``frame_id``."""
    return PosesInFrame(timestamp=timestamp(stamp_s), frame_id=frame_id, poses=[pose(T) for T in T_frame_body])


def laser_scan(stamp_s: float, frame_id: str, T_frame_laser: FloatArray, ranges_m: FloatArray,
               angle_min_rad: float, angle_max_rad: float) -> LaserScan:
    """A scan with evenly spaced beams from ``angle_min_rad`` to ``angle_max_rad``; invalid ranges as NaN."""
    return LaserScan(timestamp=timestamp(stamp_s), frame_id=frame_id, pose=pose(T_frame_laser),
                     start_angle=float(angle_min_rad), end_angle=float(angle_max_rad),
                     ranges=[float(r) for r in ranges_m], intensities=[])


XYZ_FIELDS = [PackedElementField(name=n, offset=4 * k, type=PackedElementFieldNumericType.Float32)
              for k, n in enumerate("xyz")]


def point_cloud(stamp_s: float, frame_id: str, points_m: ArrayLike) -> PointCloud:
    """(N, 3) points in ``frame_id`` (or (N, 2), lifted to z = 0) as float32 x, y, z."""
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim == 2 and p.shape[1] == 2:
        p = np.column_stack((p, np.zeros(len(p))))
    data = np.ascontiguousarray(p.reshape(-1, 3), dtype="<f4").tobytes()
    return PointCloud(timestamp=timestamp(stamp_s), frame_id=frame_id, pose=pose(np.eye(4)), point_stride=12,
                      fields=XYZ_FIELDS, data=data)


def occupancy_values(probabilities: FloatArray, observed: NDArray[np.bool_]) -> NDArray[np.int8]:
    """(H, W) occupancy in percent as ROS's OccupancyGrid holds it: 0..100, -1 where never observed."""
    values = np.round(np.clip(np.asarray(probabilities, dtype=np.float64), 0.0, 1.0) * 100.0).astype(np.int8)
    values[~np.asarray(observed, dtype=bool)] = -1
    return values


def occupancy_grid(stamp_s: float, frame_id: str, probabilities: FloatArray, observed: NDArray[np.bool_],
                   resolution_m: float, origin_xy_m: Sequence[float]) -> Grid:
    """An occupancy grid, row = y index, column = x index, cell (0, 0)'s lower-left corner at ``origin_xy_m``;
    one int8 field ``occupancy`` (:func:`occupancy_values`)."""
    values = occupancy_values(probabilities, observed)
    cols = values.shape[1]
    origin = np.eye(4)
    origin[:2, 3] = origin_xy_m
    return Grid(timestamp=timestamp(stamp_s), frame_id=frame_id, pose=pose(origin), column_count=cols,
                cell_size=Vector2(x=float(resolution_m), y=float(resolution_m)), row_stride=cols, cell_stride=1,
                fields=[PackedElementField(name="occupancy", offset=0, type=PackedElementFieldNumericType.Int8)],
                data=np.ascontiguousarray(values).tobytes())


def loop_closure_lines(stamp_s: float, frame_id: str, starts_m: FloatArray, ends_m: FloatArray,
                       entity_id: str = "loop_closures") -> SceneUpdate:
    """Accepted loop closures as one entity of line segments (M, 3) start -> end, in ``frame_id``."""
    points = [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
              for a, b in zip(np.asarray(starts_m).reshape(-1, 3), np.asarray(ends_m).reshape(-1, 3), strict=True)
              for p in (a, b)]
    line = LinePrimitive(type=LinePrimitiveLineType.LineList, pose=pose(np.eye(4)), thickness=3.0,
                         scale_invariant=True, points=points, color=Color(r=1.0, g=0.3, b=0.1, a=1.0))
    entity = SceneEntity(timestamp=timestamp(stamp_s), frame_id=frame_id, id=entity_id, frame_locked=True,
                         lines=[line] if points else [])
    return SceneUpdate(entities=[entity])


def triangle_mesh(stamp_s: float, frame_id: str, vertices_m: FloatArray, triangles: NDArray[np.int64],
                  entity_id: str = "mesh") -> SceneUpdate:
    """A triangle mesh (V, 3) vertices, (F, 3) vertex indices, in ``frame_id``, as one grey scene entity."""
    points = [Point3(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in np.asarray(vertices_m).reshape(-1, 3)]
    tri = TriangleListPrimitive(pose=pose(np.eye(4)), points=points, color=Color(r=0.75, g=0.75, b=0.72, a=1.0),
                                indices=[int(i) for i in np.asarray(triangles).reshape(-1)])
    return SceneUpdate(entities=[SceneEntity(timestamp=timestamp(stamp_s), frame_id=frame_id, id=entity_id,
                                             frame_locked=True, triangles=[tri])])
