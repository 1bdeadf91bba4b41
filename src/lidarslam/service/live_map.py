"""Live map deltas: what each processed frame changed in a session's map, for the event stream.

After every frame the worker asks :class:`LiveMapTracker` what the map gained, and commits it (one
``map_updates`` row per commit group, in the same transaction as the poses) so the viewer appends it instead of
downloading the whole map again:

- **lidar2d**: a new keyframe brings its thinned map points (world, metres) and its full scan (the laser origin
  and the beam end points within ``grid.max_range_m``, world) that the viewer ray-casts into its own log-odds grid
  with the grid config sent along; non-keyframe scans change nothing but the pose.
- **depth**: a new keyframe brings its map points (voxel-downsampled, world); in the seed mode the rows appended
  to the seed map.
- **full refresh**: when a loop closure moves the poses (``Slam2D.graph_version``, ``Mapper3D.loops``) or the
  seed map is re-filtered, the whole map (point map, every keyframe scan) and the corrected path of every frame.

A client many updates behind gets them folded into one by :class:`MapSnapshot` (the event stream's side).

The tracker holds counters and the frame seqs only (it pickles with the pipeline, a few bytes per frame) and only
reads the core, so it cannot change the pipeline's results.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Points = NDArray[np.float32]


def b64(array: NDArray[Any]) -> str:
    """Little-endian float32 bytes of an array, base64 (the viewer reads them into a Float32Array)."""
    return base64.b64encode(np.ascontiguousarray(array, dtype="<f4").tobytes()).decode("ascii")


def unb64(text: str, columns: int) -> NDArray[np.float32]:
    """The inverse of :func:`b64`: (N, columns) float32."""
    return np.frombuffer(base64.b64decode(text), dtype="<f4").reshape(-1, columns)


@dataclass
class MapDelta:
    """The map's change over frames ``first_seq .. seq``.

    points: (N, 3) float32 world metres (the whole map when ``full``); scans: 2D keyframe scans as (origin (2,),
    ends (K, 2)) world metres; path_seqs/path_xyz: with ``full``, every frame's corrected position (M, 3).
    pose: the newest frame's (4, 4) T_world_sensor, row-major, or None when it failed.
    """

    first_seq: int
    seq: int
    full: bool = False
    points: Points = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    scans: list[tuple[Points, Points]] = field(default_factory=list)
    path_seqs: list[int] = field(default_factory=list)
    path_xyz: Points = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    pose: list[float] | None = None
    grid: dict[str, float] | None = None
    voxel_m: float | None = None  # the full map's thinning voxel (compacted snapshots thin on it)

    def to_json(self) -> bytes:
        """The event's body (``event: mapdelta``), documented in docs/PROTOCOL.md."""
        body: dict[str, Any] = {
            "seq": self.seq,
            "first_seq": self.first_seq,
            "full": self.full,
            "points": b64(self.points),
            "count": len(self.points),
            "pose": self.pose,
        }
        if self.voxel_m is not None:
            body["voxel_m"] = self.voxel_m
        if self.grid is not None:
            body["grid"] = self.grid
            body["scans"] = [{"origin": [float(o[0]), float(o[1])], "ends": b64(e)} for o, e in self.scans]
        if self.full:
            body["path_seqs"] = self.path_seqs
            body["path"] = b64(self.path_xyz)
        return json.dumps(body, separators=(",", ":")).encode()


def _xyz(points2: NDArray[np.float64]) -> Points:
    p = np.asarray(points2, dtype=np.float64).reshape(-1, 2)
    return np.column_stack((p, np.zeros(len(p)))).astype(np.float32)


def _clip(origin: NDArray[np.float64], ends: NDArray[np.float64], max_range_m: float) -> NDArray[np.float64]:
    d = np.hypot(*(ends - origin).T) if ends.size else np.zeros(0)
    return ends[d <= max_range_m]


class LiveMapTracker:
    """Follows a session's core frame by frame; :meth:`take` returns the delta since the last take. One subclass
    per kind of core (:class:`ScanLiveMap`, :class:`DepthLiveMap`) says what a frame adds to its map."""

    def __init__(self) -> None:
        self.keyframes = 0  # keyframes already published
        self.version = 0  # Slam2D.graph_version / Mapper3D.loops already published
        self.seed_rows = 0
        self.seed_last: list[float] | None = None
        self.recorded = 0  # frames the core holds a pose for
        self.seqs: list[int] = []  # their seqs, in order (the core's trajectory index -> seq)
        self.full_due = False
        self._first: int | None = None
        self._last = -1
        self._pose: list[float] | None = None
        self._points: list[Points] = []
        self._scans: list[tuple[Points, Points]] = []

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()  # taken before every checkpoint: nothing pending to pickle
        state.update(_first=None, _points=[], _scans=[], _pose=None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if type(self) is LiveMapTracker:  # pickled before the trackers were one class per kind: its kind's
            self.__class__ = TRACKERS[state["kind"]]
        self.__dict__.update(state)

    # ---------------------------------------------------------------- what a kind says
    def recorded_frames(self, core: Any) -> int:
        """How many frames the core holds a pose for."""
        raise NotImplementedError

    def _gain(self, core: Any) -> None:
        """Gather what the core's map gained with its newest frame (or set ``full_due``)."""
        raise NotImplementedError

    def _describe(self, core: Any, delta: MapDelta) -> None:
        """The delta's map description (its thinning voxel, a 2D map's grid)."""
        raise NotImplementedError

    def _full_map(self, core: Any, delta: MapDelta) -> NDArray[np.float32]:
        """Fill the delta with the whole map, note what was published; returns every frame's position (M, 3)."""
        raise NotImplementedError

    # ---------------------------------------------------------------- per frame
    def after_frame(self, core: Any, seq: int, pose: NDArray[np.float64] | None) -> None:
        """Record what the core gained with frame ``seq`` (call after every frame, also failed ones: pose None)."""
        if self._first is None:
            self._first = seq
        self._last = seq
        self._pose = None if pose is None else [float(v) for v in np.asarray(pose).reshape(-1)]
        recorded = self.recorded_frames(core)
        if recorded > self.recorded:
            self.seqs.extend([seq] * (recorded - self.recorded))
            self.recorded = recorded
        if self.full_due:
            return
        self._gain(core)

    # ---------------------------------------------------------------- publishing
    def take(self, core: Any) -> MapDelta | None:
        """The delta of the frames since the last take (None when there were none); resets the pending parts."""
        if self._first is None:
            return None
        delta = MapDelta(self._first, self._last, pose=self._pose)
        self._describe(core, delta)
        try:
            if self.full_due:
                self._fill_full(core, delta)
            else:
                if self._points:
                    delta.points = np.vstack(self._points)
                delta.scans = self._scans
        finally:
            self.drop_pending()
        return delta

    def drop_pending(self) -> None:
        """Forget the parts gathered since the last take (the frames were replayed, or the delta failed)."""
        self._first, self._pose, self._points, self._scans = None, None, [], []

    def _fill_full(self, core: Any, delta: MapDelta) -> None:
        delta.full = True
        xyz = self._full_map(core, delta)
        n = min(len(xyz), len(self.seqs))
        delta.path_seqs = self.seqs[len(self.seqs) - n :]
        delta.path_xyz = np.ascontiguousarray(xyz[len(xyz) - n :])
        self.full_due = False


class ScanLiveMap(LiveMapTracker):
    """The live map of a ``Slam2D`` core (or a 2D session in a map): keyframe points and scans, its grid."""

    def recorded_frames(self, core: Any) -> int:
        return len(core.scan_stamps)

    def _gain(self, core: Any) -> None:
        self._after_scan(core)

    def _after_scan(self, core: Any) -> None:
        if core.graph_version != self.version:  # a closure moved the keyframes
            self.full_due = True
            return
        for k in range(self.keyframes, len(core.keyframes)):
            self._points.append(_xyz(core.graph.poses[k].apply(core.keyframes[k].points)))
            self._scans.append(self._scan(core, k))
        self.keyframes = len(core.keyframes)

    @staticmethod
    def _scan(core: Any, k: int) -> tuple[Points, Points]:
        T, kf = core.graph.poses[k], core.keyframes[k]
        origin = T.apply(kf.laser_origin[None, :])[0]
        ends = _clip(origin, T.apply(kf.full_points), core.config.grid.max_range_m)
        return origin.astype(np.float32), ends.astype(np.float32)

    def _describe(self, core: Any, delta: MapDelta) -> None:
        delta.voxel_m = float(core.config.frontend.map_voxel_m)
        g = core.config.grid
        delta.grid = {
            "resolution_m": g.resolution_m,
            "log_odds_hit": g.log_odds_hit,
            "log_odds_miss": g.log_odds_miss,
            "log_odds_min": g.log_odds_min,
            "log_odds_max": g.log_odds_max,
        }

    def _full_map(self, core: Any, delta: MapDelta) -> NDArray[np.float32]:
        delta.points = _xyz(core.point_map()) if core.keyframes else np.zeros((0, 3), np.float32)
        delta.scans = [self._scan(core, k) for k in range(len(core.keyframes))]
        poses = core.poses()
        xyz = np.array([[T.x, T.y, 0.0] for T in poses], dtype=np.float32).reshape(-1, 3)
        self.keyframes, self.version = len(core.keyframes), core.graph_version
        return xyz


def _seed_mode(core: Any) -> bool:
    """A depth core in the seed mode (its map is the seed pipeline's, re-filtered its own way)."""
    return bool(getattr(core.config, "mode", "default") == "seed")


class DepthLiveMap(LiveMapTracker):
    """The live map of a ``Mapper3D`` core (or a depth session in a map): keyframe points, or the seed map's
    appended rows in the seed mode."""

    def recorded_frames(self, core: Any) -> int:
        return len(core.stamps)

    def _gain(self, core: Any) -> None:
        if _seed_mode(core):
            self._after_seed(core)
        else:
            self._after_depth(core)

    def _after_depth(self, core: Any) -> None:
        from lidarslam.geometry.se3 import transform_points_3d

        if core.loops != self.version:  # a loop closure optimised the keyframe poses
            self.full_due = True
            return
        for kf in core.keyframes[self.keyframes :]:
            self._points.append(transform_points_3d(kf.T_world_camera, kf.map_points).astype(np.float32))
        self.keyframes = len(core.keyframes)

    def _after_seed(self, core: Any) -> None:
        rows = len(core.seed_map)
        appended = rows >= self.seed_rows and (
            self.seed_rows == 0 or core.seed_map[self.seed_rows - 1].tolist() == self.seed_last
        )
        if not appended:  # the seed pipeline re-filtered its map
            self.full_due = True
            return
        self._points.append(np.asarray(core.seed_map[self.seed_rows :], dtype=np.float32))
        self.seed_rows = rows
        self.seed_last = core.seed_map[rows - 1].tolist() if rows else None

    def _describe(self, core: Any, delta: MapDelta) -> None:
        if not _seed_mode(core):  # the seed map is filtered its own way
            delta.voxel_m = float(core.config.map.voxel_m)

    def _full_map(self, core: Any, delta: MapDelta) -> NDArray[np.float32]:
        delta.points = np.asarray(core.map_points(filtered=False), dtype=np.float32).reshape(-1, 3)
        traj = core.trajectory()
        xyz = np.asarray(traj.poses, dtype=np.float32).reshape(-1, 4, 4)[:, :3, 3]
        if _seed_mode(core):
            self.seed_rows = len(core.seed_map)
            self.seed_last = core.seed_map[-1].tolist() if self.seed_rows else None
        else:
            self.keyframes, self.version = len(getattr(core, "keyframes", ())), getattr(core, "loops", 0)
        return xyz


TRACKERS: dict[str, type[LiveMapTracker]] = {"lidar2d": ScanLiveMap, "depth": DepthLiveMap}


# -------------------------------------------------------------------- compaction (the event stream's side)
class MapSnapshot:
    """Stored ``mapdelta`` bodies folded into one, for a client that is many updates behind.

    Fold the bodies in seq order with :meth:`add` (a ``full`` body drops what came before it, as a client does),
    then :meth:`to_json` gives one event body: the points of every folded body concatenated and averaged per voxel
    of the map's own thinning voxel (``voxel_m``; 3D voxel keys, so 2D points stay at z = 0), the 2D scans in
    order (the grid ray-casts them all), the newest pose. With ``full`` (the client holds nothing, or a full body
    was folded) it replaces the client's map and carries the path: the newest full body's corrected positions,
    and every other frame's own pose (position, float32), as a client of every update holds it.
    """

    def __init__(self, full: bool) -> None:
        self.full = full
        self.count = 0  # bodies folded
        self.first_seq: int | None = None
        self.seq = -1
        self.last: dict[str, Any] = {}
        self._points: list[Points] = []
        self._scans: list[Any] = []  # the bodies' scan objects, passed on verbatim
        self._path: dict[int, Points] = {}  # seq -> (3,) from the newest full body

    def add(self, payload: bytes) -> None:
        body = json.loads(payload)
        if body["full"]:
            self.full, self._points, self._scans, self.first_seq = True, [], [], None
            xyz = unb64(body.get("path", ""), 3)
            self._path = {int(s): xyz[i] for i, s in enumerate(body.get("path_seqs", []))}
        if self.first_seq is None:
            self.first_seq = int(body["first_seq"])
        self.seq, self.last, self.count = int(body["seq"]), body, self.count + 1
        if body["count"]:
            self._points.append(unb64(body["points"], 3))
        self._scans.extend(body.get("scans", []))

    def points(self) -> Points:
        """(N, 3) float32: the folded points, averaged per ``voxel_m`` voxel (concatenated when it is absent)."""
        from lidarslam.depth3d.cloud import voxel_downsample

        pts = np.vstack(self._points) if self._points else np.zeros((0, 3), np.float32)
        voxel = self.last.get("voxel_m")
        if voxel is None or len(pts) == 0:
            return pts
        return voxel_downsample(pts.astype(np.float64), float(voxel)).astype(np.float32)

    def to_json(self, poses: list[tuple[int, list[float]]]) -> bytes:
        """The compacted event body; ``poses``: (seq, 16 numbers row-major) of the processed frames that have a
        pose, in seq order (used with ``full`` only: the frames the full body corrected keep their correction)."""
        if self.first_seq is None:
            raise ValueError("no map update was folded")
        pts = self.points()
        body: dict[str, Any] = {
            "seq": self.seq,
            "first_seq": self.first_seq,
            "full": self.full,
            "points": b64(pts),
            "count": len(pts),
            "pose": self.last.get("pose"),
            "compacted": self.count,
        }
        for key in ("voxel_m", "grid"):
            if key in self.last:
                body[key] = self.last[key]
        if "grid" in self.last:
            body["scans"] = self._scans
        if self.full:
            path = dict(self._path)
            for seq, T in poses:
                if seq <= self.seq and seq not in self._path:
                    path[seq] = np.array([T[3], T[7], T[11]], dtype=np.float32)
            seqs = sorted(path)
            body["path_seqs"] = seqs
            xyz = np.array([path[s] for s in seqs], dtype=np.float32).reshape(-1, 3)
            body["path"] = b64(xyz)
        return json.dumps(body, separators=(",", ":")).encode()
