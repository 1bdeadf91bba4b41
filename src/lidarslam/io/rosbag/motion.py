"""The motion a depth bag records beside its images: IMU samples and reference poses, moved into the depth
camera's frame by the bag's static tf tree (``/tf_static``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import GeometryError, ReaderError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.rosbag.topics import IMU, POSE_TYPES, TF_MESSAGE, Topics, header_stamp, topic_messages
from lidarslam.types.depth import ImuSamples

#: child frame -> (parent frame, T_parent_child (4, 4)), the static tf tree
Tree = dict[str, tuple[str, NDArray[np.float64]]]


def choose_imu_topic(topics: Topics, imu_topic: str | None, depth_topic: str,
                      p: Path) -> tuple[str | None, str | None]:
    """(the IMU topic or None, a note when several are left unchosen: RealSense's separate gyro and accel)."""
    if imu_topic is not None:
        if topics.types.get(imu_topic) != IMU:
            raise ReaderError(f"{p}: {imu_topic!r} is not an {IMU} topic (those: {', '.join(topics.with_type(IMU))})")
        return imu_topic, None
    imus = topics.with_type(IMU)
    if len(imus) <= 1:
        return (imus[0] if imus else None), None

    def shared(t: str) -> int:  # namespace levels in common with the depth topic (/camera/imu for /camera/depth/..)
        a, b = t.split("/")[:-1], depth_topic.split("/")[:-1]
        return next((k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b)))

    best = max(shared(t) for t in imus)
    near = [t for t in imus if shared(t) == best]
    if len(near) > 1:
        return None, f"no IMU: several IMU topics ({', '.join(imus)}); choose one with imu_topic="
    return near[0], None


def static_tree(reader: Any, topics: Topics, p: Path) -> Tree:
    """child frame -> (parent frame, T_parent_child (4, 4)) from every ``/tf_static`` message."""
    from lidarslam.geometry.se3 import matrix_from_quaternion

    tree: Tree = {}
    if topics.types.get("/tf_static") != TF_MESSAGE:
        return tree
    for _, msg in topic_messages(reader, topics, "/tf_static", p):
        for tf in msg.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            T = matrix_from_quaternion([tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w])
            tree[str(tf.child_frame_id).lstrip("/")] = (str(tf.header.frame_id).lstrip("/"), T)
    return tree


def _T_root(tree: Tree, frame: str) -> tuple[str, NDArray[np.float64]]:
    T = np.eye(4)
    seen = {frame}
    while frame in tree:
        frame, T_parent_child = tree[frame][0], tree[frame][1]
        T = T_parent_child @ T
        if frame in seen:
            break  # a cycle in a broken tf tree: stop rather than loop
        seen.add(frame)
    return frame, T


def _T_between(tree: Tree, target: str, source: str) -> NDArray[np.float64] | None:
    """T_target_source from the static tf tree; None when the two frames are not linked."""
    if target == source:
        return np.eye(4)
    (root_t, T_rt), (root_s, T_rs) = _T_root(tree, target), _T_root(tree, source)
    if not target or not source or root_t != root_s:
        return None
    return np.asarray(np.linalg.inv(T_rt) @ T_rs, dtype=np.float64)


def imu_samples(reader: Any, topics: Topics, topic: str, camera_frame: str, tree: Tree,
         p: Path) -> tuple[ImuSamples | None, str]:
    """The samples and a note; None when the topic is empty or has no gyro (covariance[0] = -1, REP 145)."""
    stamps: list[float] = []
    accel, gyro, dropped = [], [], []
    imu_frame = ""
    has_gyro = has_accel = False
    for i, (t, msg) in enumerate(topic_messages(reader, topics, topic, p)):
        stamp = header_stamp(msg.header, t)
        if stamps and stamp <= stamps[-1]:  # a re-sent or reordered sample: the integration needs increasing times
            dropped.append(i)
            continue
        has_gyro |= float(msg.angular_velocity_covariance[0]) != -1.0
        has_accel |= float(msg.linear_acceleration_covariance[0]) != -1.0
        stamps.append(stamp)
        a, g = msg.linear_acceleration, msg.angular_velocity
        accel.append((a.x, a.y, a.z))
        gyro.append((g.x, g.y, g.z))
        if not np.all(np.isfinite([stamp, *accel[-1], *gyro[-1]])):
            raise ReaderError(f"{p}: message {i} on {topic}: NaN or inf in the IMU sample")
        imu_frame = imu_frame or str(msg.header.frame_id).lstrip("/")
    if not has_gyro:
        why = "holds no messages" if not stamps else "has no gyro (angular_velocity_covariance[0] = -1)"
        return None, f"IMU {topic} {why}: not used"
    table = np.column_stack([stamps, accel, gyro])
    T = _T_between(tree, camera_frame, imu_frame)
    if imu_frame == camera_frame:
        how = f"R_camera_imu identity ({topic} and the depth images share frame {camera_frame!r})"
    elif T is not None:
        how = f"R_camera_imu from /tf_static ({imu_frame!r} -> {camera_frame!r})"
    else:
        how = f"R_camera_imu assumed identity: /tf_static does not link {imu_frame!r} to {camera_frame!r}"
    R = np.eye(3) if T is None else T[:3, :3].copy()
    imu = ImuSamples(table[:, 0].copy(), table[:, 1:4].copy(), table[:, 4:7].copy(), R, accel_sign=1.0)
    sign = ("ROS accelerometer convention (REP 145: accel_sign +1)" if has_accel else
            "no accelerometer (linear_acceleration_covariance[0] = -1: map with motion.use_accel = false)")
    note = f"IMU {topic}: {len(stamps)} samples, {sign}; {how}"
    if dropped:
        note += f"; {len(dropped)} samples not after the one before dropped (first: message {dropped[0]})"
    return imu, note


def choose_pose_topic(topics: Topics, pose_topic: str | None, p: Path) -> tuple[str | None, str | None]:
    """(the reference topic or None, a note when several are left unchosen)."""
    if pose_topic is not None:
        if topics.types.get(pose_topic) not in POSE_TYPES:
            raise ReaderError(f"{p}: {pose_topic!r} is not a {' or '.join(POSE_TYPES)} topic")
        return pose_topic, None
    found = sorted(t for t, typ in topics.types.items() if typ in POSE_TYPES)
    if len(found) > 1:
        return None, f"no reference: several pose topics ({', '.join(found)}); choose one with pose_topic="
    return (found[0] if found else None), None


def reference_poses(reader: Any, topics: Topics, topic: str, camera_frame: str, tree: Tree,
               p: Path) -> tuple[Trajectory, str]:
    """The poses of an Odometry / PoseStamped topic at their header stamps, moved from the message's child frame
    to the depth camera by /tf_static when it links them (``T_world_camera = T_world_body @ T_body_camera``)."""
    from lidarslam.geometry.se3 import matrix_from_quaternion

    stamps: list[float] = []
    poses: list[NDArray[np.float64]] = []
    body = ""
    for i, (t, msg) in enumerate(topic_messages(reader, topics, topic, p)):
        odometry = hasattr(msg, "child_frame_id")
        pose = msg.pose.pose if odometry else msg.pose
        body = body or (str(msg.child_frame_id).lstrip("/") if odometry else "")
        pos, q = pose.position, pose.orientation
        try:
            T = matrix_from_quaternion([pos.x, pos.y, pos.z], [q.x, q.y, q.z, q.w])
        except GeometryError as err:
            raise ReaderError(f"{p}: message {i} on {topic}: {err}") from err
        stamps.append(header_stamp(msg.header, t))
        if not np.all(np.isfinite(T)):
            raise ReaderError(f"{p}: message {i} on {topic}: NaN or inf in the pose")
        if i and stamps[-1] <= stamps[-2]:
            raise ReaderError(f"{p}: message {i} on {topic}: stamp {stamps[-1]:.9f} does not increase")
        poses.append(T)
    if not poses:
        raise ReaderError(f"{p}: {topic} holds no messages")
    T_body_camera = _T_between(tree, body, camera_frame) if body else None
    if body == camera_frame:
        how = f"poses of the depth camera's frame {camera_frame!r}"
    elif T_body_camera is not None:
        poses = [T @ T_body_camera for T in poses]
        how = f"{body!r} moved to {camera_frame!r} by /tf_static"
    else:
        why = f"/tf_static does not link {body!r} to {camera_frame!r}" if body else "PoseStamped names no body frame"
        how = f"taken as the camera's poses ({why})"
    return Trajectory(np.array(stamps), np.stack(poses)), f"reference {topic}: {len(poses)} poses, {how}"
