"""Live sessions over the Foxglove WebSocket protocol (``foxglove-sdk``): ``lidarslam serve --foxglove-port N``.

A running Foxglove (or any client of the protocol) connects to ``ws://HOST:N`` and sees every session's map grow.
The bridge reads what the worker commits, as the browser's event stream does (``store.poses_after`` and
``store.map_updates_after``, woken by one ``store.session_versions`` query every ``poll_s``), so it needs no hook in
the worker or the pipelines and works with workers in other processes or on other machines.

Per session ``SID`` (frames ``SID/map`` and ``SID/sensor``; message time = the frame's stamp):

- ``/sessions/SID/tf`` (FrameTransforms) and ``/sessions/SID/pose`` (PoseInFrame): every processed frame;
- ``/sessions/SID/map`` (PointCloud): the whole map so far, sent with every map change (a new keyframe, a loop
  closure; a late client has it at the next change);
- ``/sessions/SID/path`` (PosesInFrame): the path so far, corrected after a loop closure, with every map change;
- ``/sessions/SID/grid`` (Grid, 2D sessions): the occupancy grid ray-cast from the keyframe scans, at most every
  :data:`GRID_EVERY_S` (and every five times as long as the last one took to build).

A client that subscribes to a topic gets the session's latest message on it at once (the last pose, the map and path,
the grid), so a Foxglove opened on a finished session shows its map. The messages are the ones an MCAP run holds
(:mod:`lidarslam.io.foxglove_messages`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove.websocket import ServerListener
from numpy.typing import NDArray
from sqlalchemy.exc import DBAPIError, OperationalError

from lidarslam.errors import ServiceError
from lidarslam.io import foxglove_messages as fx
from lidarslam.service import store
from lidarslam.service.db import Database
from lidarslam.service.live_map import unb64

log = logging.getLogger("lidarslam.service")
POLL_S = 0.02  # as the event stream's notifier
SESSIONS_EVERY_S = 1.0  # new sessions are looked for this often
GRID_EVERY_S = 1.0  # a 2D session's grid is ray-cast again at most this often
DEPTH_VOXEL_M = 0.03  # a 3D map is shown thinned to this voxel at least (a message per keyframe stays ~1 MB)
_PAGE = 500


@dataclass(eq=False)
class _Feed:
    """What the bridge holds of one session: how far it has read, the map folded so far, its channels."""

    sid: str
    kind: str
    after: int = -1
    map_after: int = -1
    version: Any = None
    points: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # one per voxel
    keys: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))  # their voxels, sorted
    pending: list[NDArray[np.float64]] = field(default_factory=list)  # points not yet thinned into ``points``
    voxel_m: float = 0.0
    poses: dict[int, NDArray[np.float64]] = field(default_factory=dict)  # seq -> T_map_sensor (4, 4)
    stamps: dict[int, float] = field(default_factory=dict)
    scans: list[dict[str, Any]] = field(default_factory=list)  # 2D keyframe scans: origin, ends (b64)
    grid_config: dict[str, float] | None = None
    grid_due: bool = False
    grid_at: float = 0.0
    grid_cost_s: float = 0.0  # how long the last grid took
    channels: dict[str, Any] = field(default_factory=dict)


class FoxgloveLive:
    """The bridge: ``start()`` opens the WebSocket server and the polling thread, ``stop()`` ends both."""

    def __init__(self, db: Database, *, host: str = "127.0.0.1", port: int = 8765, poll_s: float = POLL_S) -> None:
        self.db, self.host, self.requested_port, self.poll_s = db, host, port, poll_s
        self.feeds: dict[str, _Feed] = {}
        self._ctx: Any = None
        self._server: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sessions_at = 0.0
        self._resend: set[str] = set()  # topics a client just subscribed to (the server's thread adds them)
        self._resend_lock = threading.Lock()

    @property
    def port(self) -> int:
        return int(self._server.port) if self._server is not None else 0

    def start(self) -> FoxgloveLive:
        import foxglove

        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="lidarslam", host=self.host, port=self.requested_port,
                                                 context=self._ctx, server_listener=_Listener(self))
        except RuntimeError as err:  # foxglove-sdk's FoxgloveError: "Failed to bind port: ..."
            raise ServiceError(f"the Foxglove WebSocket server cannot listen on {self.host}:{self.requested_port}: "
                               f"{err}") from err
        self._thread = threading.Thread(target=self._run, daemon=True, name="foxglove-live")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._server is not None:
            self._server.stop()
            self._server = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except (OperationalError, DBAPIError) as err:
                log.debug("foxglove live: database unavailable: %s", err)
                self._stop.wait(1.0)
            except Exception:  # a bug here must not end the stream of every other session
                log.exception("foxglove live: poll failed")
                self._stop.wait(1.0)
            self._stop.wait(self.poll_s)

    # -- one round: new sessions, then what changed ----------------------------------------------------
    def subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic``: the next poll sends it the session's latest state on it."""
        with self._resend_lock:
            self._resend.add(topic)

    def poll(self) -> None:
        self._send_latest()
        now = time.monotonic()
        if now - self._sessions_at >= SESSIONS_EVERY_S:
            self._sessions_at = now
            known = {s["id"]: s["kind"] for s in store.list_sessions(self.db)}
            for sid, kind in known.items():
                if sid not in self.feeds:
                    self.feeds[sid] = self._open(sid, kind)
            for sid in [s for s in self.feeds if s not in known]:
                self._close(sid)
        if not self.feeds:
            return
        versions = store.session_versions(self.db, list(self.feeds))
        for sid, feed in list(self.feeds.items()):
            version = versions.get(sid)
            if version is None:
                self._close(sid)
            elif version != feed.version:
                feed.version = version
                self._read(feed)
            # a large grid takes seconds to ray-cast: at most a fifth of the time goes to it
            if feed.grid_due and time.monotonic() - feed.grid_at >= max(GRID_EVERY_S, 5.0 * feed.grid_cost_s):
                self._send_grid(feed)

    def _open(self, sid: str, kind: str) -> _Feed:
        """A session's feed with its channels, advertised from now on (a client subscribes before its frames)."""
        feed = _Feed(sid, kind)
        channels = [("tf", "FrameTransforms"), ("pose", "PoseInFrame"), ("path", "PosesInFrame"), ("map", "PointCloud")]
        for name, schema in channels + ([("grid", "Grid")] if kind == "lidar2d" else []):
            self._channel(feed, name, schema)
        return feed

    def _send_latest(self) -> None:
        """What a client that just subscribed would otherwise wait for until the session changes (forever, once it
        finished): the last pose, the map and path, the grid. Every subscriber of the topic gets it again."""
        with self._resend_lock:
            topics, self._resend = self._resend, set()
        for topic in topics:
            _, _, sid, name = [*topic.split("/"), "", "", "", ""][:4]
            feed = self.feeds.get(sid)
            if feed is None or not feed.stamps:
                continue
            if name in ("tf", "pose"):
                seq = max(feed.stamps)
                self._on_pose(feed, seq, feed.stamps[seq], feed.poses[seq])
            elif name in ("map", "path"):
                self._send_map(feed)
            elif name == "grid" and feed.scans:
                feed.grid_due, feed.grid_at = True, 0.0

    def _close(self, sid: str) -> None:
        feed = self.feeds.pop(sid, None)
        for channel in (feed.channels.values() if feed else ()):
            channel.close()

    def _read(self, feed: _Feed) -> None:
        while True:
            rows = store.poses_after(self.db, feed.sid, feed.after, _PAGE)
            for row in rows:
                feed.after = row["seq"]
                if row["pose"] is not None:
                    self._on_pose(feed, row["seq"], float(row["stamp"]), np.reshape(row["pose"], (4, 4)))
            if len(rows) < _PAGE:
                break
        changed = False
        for seq, body in store.map_updates_after(self.db, feed.sid, feed.map_after, _PAGE):
            feed.map_after = seq
            changed |= self._fold(feed, body)
        if changed:
            self._send_map(feed)

    def _channel(self, feed: _Feed, name: str, kind: str) -> Any:
        channel = feed.channels.get(name)
        if channel is None:
            from foxglove import channels

            channel = getattr(channels, f"{kind}Channel")(f"/sessions/{feed.sid}/{name}", context=self._ctx)
            feed.channels[name] = channel
        return channel

    def _on_pose(self, feed: _Feed, seq: int, stamp: float, T: NDArray[np.float64]) -> None:
        feed.poses[seq], feed.stamps[seq] = T, stamp
        ns = max(0, round(stamp * 1e9))
        mf, sf = f"{feed.sid}/map", f"{feed.sid}/sensor"
        self._channel(feed, "tf", "FrameTransforms").log(fx.frame_transforms(stamp, mf, sf, T), log_time=ns)
        self._channel(feed, "pose", "PoseInFrame").log(fx.pose_in_frame(stamp, mf, T), log_time=ns)

    def _fold(self, feed: _Feed, payload: bytes) -> bool:
        """Fold one stored map update into the feed; whether the map changed (most frames change the pose only)."""
        body = json.loads(payload)
        voxel = float(body.get("voxel_m") or 0.0)
        feed.voxel_m = voxel if feed.kind == "lidar2d" else max(voxel, DEPTH_VOXEL_M)
        if body["full"]:  # a loop closure moved the map: its corrected path, every keyframe scan again
            feed.points, feed.keys = np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
            feed.pending, feed.scans = [], []
            xyz = unb64(body.get("path", ""), 3)
            for i, seq in enumerate(body.get("path_seqs", [])):
                if seq in feed.poses:
                    feed.poses[seq] = feed.poses[seq].copy()
                    feed.poses[seq][:3, 3] = xyz[i]
        if "grid" in body:
            feed.grid_config = body["grid"]
            feed.scans.extend(body.get("scans", []))
            feed.grid_due = feed.grid_due or bool(body["full"] or body.get("scans"))
        if body["count"]:
            feed.pending.append(unb64(body["points"], 3).astype(np.float64))  # voxel keys in float64, as the worker
        return bool(body["full"] or body["count"])

    @staticmethod
    def _map_points(feed: _Feed) -> NDArray[np.float32]:
        """The map so far, one point per voxel: the first point of each voxel not yet held is appended (a cost that
        grows with the new points, not with the map)."""
        from lidarslam.depth3d.cloud import voxel_keys

        if feed.pending:
            new = np.vstack(feed.pending)
            feed.pending = []
            if feed.voxel_m <= 0:
                feed.points = np.vstack([feed.points, new.astype(np.float32)])
                return feed.points
            keys, first = np.unique(voxel_keys(new, feed.voxel_m), return_index=True)
            held = np.zeros(len(keys), dtype=bool)
            if len(feed.keys):
                at = np.minimum(np.searchsorted(feed.keys, keys), len(feed.keys) - 1)
                held = feed.keys[at] == keys
            feed.points = np.vstack([feed.points, new[first[~held]].astype(np.float32)])
            feed.keys = np.sort(np.concatenate([feed.keys, keys[~held]]))
        return feed.points

    def _send_map(self, feed: _Feed) -> None:
        seq = max(feed.stamps) if feed.stamps else -1
        stamp = feed.stamps.get(seq, 0.0)
        ns = max(0, round(stamp * 1e9))
        mf = f"{feed.sid}/map"
        cloud = self._channel(feed, "map", "PointCloud")
        if cloud.has_sinks():
            cloud.log(fx.point_cloud(stamp, mf, self._map_points(feed)), log_time=ns)
        path = self._channel(feed, "path", "PosesInFrame")
        if path.has_sinks():
            seqs = sorted(feed.poses)
            path.log(fx.poses_in_frame(stamp, mf, np.array([feed.poses[s] for s in seqs]).reshape(-1, 4, 4)),
                     log_time=ns)

    def _send_grid(self, feed: _Feed) -> None:
        from lidarslam.slam2d.config import GridConfig
        from lidarslam.slam2d.grid import build_occupancy_grid

        feed.grid_due, feed.grid_at = False, time.monotonic()
        channel = self._channel(feed, "grid", "Grid")
        if not feed.scans or feed.grid_config is None or not channel.has_sinks():
            return
        g = feed.grid_config  # the worker's grid config as the delta carries it (the rest: defaults)
        config = GridConfig(resolution_m=g["resolution_m"], log_odds_hit=g["log_odds_hit"],
                            log_odds_miss=g["log_odds_miss"], log_odds_min=g["log_odds_min"],
                            log_odds_max=g["log_odds_max"])
        origins = [np.asarray(s["origin"], dtype=np.float64) for s in feed.scans]
        clouds = [unb64(s["ends"], 2).astype(np.float64) for s in feed.scans]
        grid = build_occupancy_grid(origins, clouds, config)
        feed.grid_cost_s = time.monotonic() - feed.grid_at
        stamp = feed.stamps[max(feed.stamps)] if feed.stamps else 0.0
        channel.log(fx.occupancy_grid(stamp, f"{feed.sid}/map", grid.probabilities(), grid.observed(),
                                      grid.resolution_m, tuple(grid.origin)), log_time=max(0, round(stamp * 1e9)))


class _Listener(ServerListener):
    """foxglove-sdk's server listener: passes subscriptions on to the bridge (called on the server's thread)."""

    def __init__(self, bridge: FoxgloveLive) -> None:
        self.bridge = bridge

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.bridge.subscribed(str(channel.topic))
