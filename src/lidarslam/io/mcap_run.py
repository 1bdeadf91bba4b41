"""A finished run as one MCAP file that Foxglove opens: scans or keyframe clouds, ``/tf``, the trajectory, the map,
the loop closures.

Two encodings of the same topics, both written by ``foxglove-sdk``'s MCAP writer:

- ``"foxglove"`` (default): the Foxglove schemas in protobuf (``foxglove.LaserScan``, ``PointCloud``,
  ``FrameTransforms``, ``PosesInFrame``, ``Grid``, ``SceneUpdate``), the messages the live WebSocket stream sends
  (:mod:`lidarslam.service.foxglove_live`).
- ``"ros2"``: a ROS 2 bag (profile ``ros2``, CDR, ``ros2msg`` schemas) of the ROS types that fit
  (:mod:`lidarslam.io.ros2_messages`): ``rosbags`` and ``ros2 bag`` read it, Foxglove displays it as well.

Why two and not one file holding both: ``rosbags`` reads every schema of an MCAP file as ROS message text and
stops at the first protobuf one (``UnicodeDecodeError``), so a file with Foxglove protobuf channels is not a ROS 2
bag to it, whatever else it holds.

Topics: ``/scan`` (2D) or ``/points`` (3D keyframe clouds, sensor frame), ``/tf`` (map -> body per frame),
``/tf_static`` (body -> laser, 2D), ``/trajectory``, ``/map`` (occupancy grid, 2D), ``/map_points``,
``/loop_closures``, ``/mesh`` (3D with a mesh). The trajectory, maps, mesh and closures are the optimised end
result, logged once at the first frame's time so they show over the whole playback.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry.trajectory import Trajectory

FloatArray = NDArray[np.float64]
ENCODINGS = ("foxglove", "ros2")
TOPIC_SCAN, TOPIC_POINTS, TOPIC_TF, TOPIC_TF_STATIC = "/scan", "/points", "/tf", "/tf_static"
TOPIC_TRAJECTORY, TOPIC_GRID, TOPIC_MAP_POINTS, TOPIC_CLOSURES = "/trajectory", "/map", "/map_points", "/loop_closures"
TOPIC_MESH = "/mesh"
# logged once: in the ROS 2 encoding offered as transient local (latched), as rosbag2 records /tf_static and maps
LATCHED_TOPICS = frozenset({TOPIC_TF_STATIC, TOPIC_TRAJECTORY, TOPIC_GRID, TOPIC_MAP_POINTS, TOPIC_CLOSURES,
                            TOPIC_MESH})


@dataclass(frozen=True, eq=False)
class ScanRecord:
    """One 2D scan, beams evenly spaced: ranges (N,) metres (NaN: no return), in the laser frame.

    ``stamp_s``: when the scan's pose holds (lidarslam stamps a spinning scanner's scan at the end of its sweep);
    ``time_increment_s``: seconds between beams, as ``sensor_msgs/LaserScan.time_increment`` has it (0: unknown).
    The ROS 2 message is stamped at its first-measured beam, as that message defines it.
    """

    stamp_s: float
    ranges_m: FloatArray
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    time_increment_s: float = 0.0

    @property
    def first_beam_stamp_s(self) -> float:
        """The stamp of a ``sensor_msgs/LaserScan``: beam i measured ``i * time_increment`` after it."""
        return self.stamp_s - max(0.0, (len(self.ranges_m) - 1) * self.time_increment_s)


@dataclass(frozen=True, eq=False)
class GridRecord:
    """probabilities and observed (H, W), row = y; cell (0, 0)'s lower-left corner at origin_xy_m (map frame)."""

    probabilities: FloatArray
    observed: NDArray[np.bool_]
    resolution_m: float
    origin_xy_m: tuple[float, float]


@dataclass(frozen=True, eq=False)
class McapRun:
    """What a run's MCAP holds. trajectory: T_map_body per frame. scans (2D, at trajectory stamps) with
    T_body_laser; clouds: (stamp, (N, 3) sensor-frame points) per keyframe (3D); closures: (M, 3) start and end
    positions (map frame) of the accepted loop closures; mesh: a TSDF mesh (3D, ``map3d --mesh``)."""

    trajectory: Trajectory
    body_frame: str = "base_link"
    map_frame: str = "map"
    scans: Sequence[ScanRecord] = ()
    T_body_laser: FloatArray = field(default_factory=lambda: np.eye(4))
    clouds: Sequence[tuple[float, FloatArray]] = ()
    grid: GridRecord | None = None
    map_points_m: FloatArray | None = None
    closures: tuple[FloatArray, FloatArray] = field(default_factory=lambda: (np.zeros((0, 3)), np.zeros((0, 3))))
    mesh: tuple[FloatArray, NDArray[np.int64]] | None = None  # (V, 3) vertices (map frame), (F, 3) triangles


class _Sink:
    """One channel per topic in one foxglove-sdk context; ``log(topic, stamp_s, message, msgtype)``."""

    def __init__(self, ctx: Any, encoding: str) -> None:
        self.ctx, self.encoding = ctx, encoding
        self.channels: dict[str, Any] = {}

    def log(self, topic: str, stamp_s: float, message: Any, msgtype: str | None = None) -> None:
        import foxglove

        channel = self.channels.get(topic)
        if channel is None:
            if self.encoding == "ros2":
                from lidarslam.io.ros2_messages import message_definition, qos_metadata

                schema = foxglove.Schema(name=str(msgtype), encoding="ros2msg",
                                         data=message_definition(str(msgtype)).encode())
                channel = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self.ctx,
                                           metadata=qos_metadata(topic in LATCHED_TOPICS))
            else:
                from foxglove import channels

                kind = type(message).__name__
                channel = getattr(channels, f"{kind}Channel")(topic, context=self.ctx)
            self.channels[topic] = channel
        channel.log(message, log_time=max(0, round(stamp_s * 1e9)))


def write_mcap_run(path: str | Path, run: McapRun, *, encoding: str = "foxglove") -> None:
    """Write ``run`` to ``path`` (replaced whole, or left as it was when writing fails)."""
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    if encoding not in ENCODINGS:
        raise WriterError(f"{path}: MCAP encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if len(run.trajectory) == 0:
        raise WriterError(f"{path}: the run has no poses to write")
    p = Path(path)
    tmp = p.with_name(p.name + ".incomplete")
    ctx = foxglove.Context()
    options = MCAPWriteOptions(profile="ros2" if encoding == "ros2" else "")
    try:
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx, writer_options=options)
        try:
            _log_run(_Sink(ctx, encoding), run)
        finally:
            writer.close()
        os.replace(tmp, p)
    except (OSError, RuntimeError) as err:  # foxglove-sdk raises its own errors for files it cannot write
        tmp.unlink(missing_ok=True)
        raise WriterError(f"{p}: cannot write the MCAP file: {err}") from err


class _FoxgloveEncoder:
    """A run's messages in Foxglove's schemas, as (message, None): the sink names the channel by the type."""

    def __init__(self) -> None:
        from lidarslam.io import foxglove_messages

        self.fx = foxglove_messages

    def transform(self, t: float, parent: str, child: str, T: FloatArray) -> tuple[Any, None]:
        return self.fx.frame_transforms(t, parent, child, T), None

    def trajectory(self, t: float, frame: str, traj: Trajectory) -> tuple[Any, None]:
        return self.fx.poses_in_frame(t, frame, traj.poses), None

    def grid(self, t: float, frame: str, g: GridRecord) -> tuple[Any, None]:
        return self.fx.occupancy_grid(t, frame, g.probabilities, g.observed, g.resolution_m, g.origin_xy_m), None

    def points(self, t: float, frame: str, points_m: FloatArray) -> tuple[Any, None]:
        return self.fx.point_cloud(t, frame, points_m), None

    def closures(self, t: float, frame: str, starts: FloatArray, ends: FloatArray) -> tuple[Any, None]:
        return self.fx.loop_closure_lines(t, frame, starts, ends), None

    def mesh(self, t: float, frame: str, vertices: FloatArray, triangles: NDArray[np.int64]) -> tuple[Any, None]:
        return self.fx.triangle_mesh(t, frame, vertices, triangles), None

    def scan(self, s: ScanRecord) -> tuple[Any, None]:
        angle_max = s.angle_min_rad + s.angle_increment_rad * (len(s.ranges_m) - 1)
        return self.fx.laser_scan(s.stamp_s, "laser", np.eye(4), s.ranges_m, s.angle_min_rad, angle_max), None


class _Ros2Encoder:
    """A run's messages as serialised ROS 2 messages, as (CDR bytes, message type)."""

    def __init__(self) -> None:
        from lidarslam.io import ros2_messages

        self.ros = ros2_messages

    def transform(self, t: float, parent: str, child: str, T: FloatArray) -> tuple[bytes, str]:
        return self.ros.tf_message(t, [(parent, child, T)]), self.ros.TF_MESSAGE

    def trajectory(self, t: float, frame: str, traj: Trajectory) -> tuple[bytes, str]:
        return self.ros.path(t, frame, traj.stamps, traj.poses), self.ros.PATH

    def grid(self, t: float, frame: str, g: GridRecord) -> tuple[bytes, str]:
        msg = self.ros.occupancy_grid(t, frame, g.probabilities, g.observed, g.resolution_m, g.origin_xy_m)
        return msg, self.ros.OCCUPANCY_GRID

    def points(self, t: float, frame: str, points_m: FloatArray) -> tuple[bytes, str]:
        return self.ros.point_cloud2(t, frame, points_m), self.ros.POINT_CLOUD2

    def closures(self, t: float, frame: str, starts: FloatArray, ends: FloatArray) -> tuple[bytes, str]:
        return self.ros.loop_closure_markers(t, frame, starts, ends), self.ros.MARKER_ARRAY

    def mesh(self, t: float, frame: str, vertices: FloatArray, triangles: NDArray[np.int64]) -> tuple[bytes, str]:
        return self.ros.mesh_markers(t, frame, vertices, triangles), self.ros.MARKER_ARRAY

    def scan(self, s: ScanRecord) -> tuple[bytes, str]:
        msg = self.ros.laser_scan(s.first_beam_stamp_s, "laser", s.ranges_m, s.angle_min_rad, s.angle_increment_rad,
                                  s.range_min_m, s.range_max_m, time_increment_s=s.time_increment_s)
        return msg, self.ros.LASER_SCAN


def _log_run(sink: _Sink, run: McapRun) -> None:
    enc = _Ros2Encoder() if sink.encoding == "ros2" else _FoxgloveEncoder()
    traj, mf, bf = run.trajectory, run.map_frame, run.body_frame
    t0 = float(traj.stamps[0])
    if run.scans:
        sink.log(TOPIC_TF_STATIC, t0, *enc.transform(t0, bf, "laser", run.T_body_laser))
    # the end result first, at the first frame's time
    sink.log(TOPIC_TRAJECTORY, t0, *enc.trajectory(t0, mf, traj))
    if run.grid is not None:
        sink.log(TOPIC_GRID, t0, *enc.grid(t0, mf, run.grid))
    if run.map_points_m is not None:
        sink.log(TOPIC_MAP_POINTS, t0, *enc.points(t0, mf, run.map_points_m))
    starts, ends = run.closures
    sink.log(TOPIC_CLOSURES, t0, *enc.closures(t0, mf, starts, ends))
    if run.mesh is not None:
        sink.log(TOPIC_MESH, t0, *enc.mesh(t0, mf, *run.mesh))
    # then the frames in time: the body's pose, the scan or keyframe cloud
    for stamp, T in zip(traj.stamps, traj.poses, strict=True):
        t = float(stamp)
        sink.log(TOPIC_TF, t, *enc.transform(t, mf, bf, T))
    for s in run.scans:
        sink.log(TOPIC_SCAN, s.stamp_s, *enc.scan(s))
    for stamp, points in run.clouds:
        sink.log(TOPIC_POINTS, stamp, *enc.points(stamp, bf, points))


@dataclass(frozen=True)
class McapChannel:
    topic: str
    schema: str
    schema_encoding: str
    message_encoding: str
    messages: int


def describe_mcap(path: str | Path, *, validate: bool = False) -> tuple[str, list[McapChannel]]:
    """(profile, channels with their message counts) of an MCAP file, from its summary (the ``mcap`` reader).

    ``validate``: also read every message with the chunks' CRCs checked, and require the counts to match the
    summary's statistics."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    try:
        with p.open("rb") as f:
            reader = make_reader(f, validate_crcs=validate)
            profile = reader.get_header().profile
            summary = reader.get_summary()
            seen: dict[int, int] = {}
            if validate:
                for _, channel, _ in reader.iter_messages():
                    seen[channel.id] = seen.get(channel.id, 0) + 1
    except (OSError, McapError, ValueError) as err:
        raise ReaderError(f"{p}: not a readable MCAP file: {err}") from err
    except Exception as err:  # a corrupt chunk: zstandard's, lz4's or struct's errors
        raise ReaderError(f"{p}: a chunk cannot be read (corrupt file?): {err!r}") from err
    if summary is None or summary.statistics is None:
        raise ReaderError(f"{p}: the MCAP file has no summary (not finished?)")
    counts = summary.statistics.channel_message_counts
    if validate and seen != {cid: n for cid, n in counts.items() if n}:
        raise ReaderError(f"{p}: the messages read ({seen}) differ from the summary's counts ({dict(counts)})")
    out = []
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        out.append(McapChannel(ch.topic, schema.name if schema else "", schema.encoding if schema else "",
                               ch.message_encoding, int(counts.get(cid, 0))))
    return profile, out
