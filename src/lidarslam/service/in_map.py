"""A session in an existing map (``"map": SID`` at creation): the map taken once, and the cores that use it.

At creation the map session's newest checkpoint gives its map, stored as the new session's own copy
(``session_maps``): a 2D map as ``map2d.npz`` bytes (:mod:`lidarslam.slam2d.mapfile`, the versioned format
that loads back without pickle), a depth map as ``map3d.npz`` bytes (:mod:`lidarslam.service.in_map3d`); the
map session may go on, be changed or be deleted, the new session keeps the map it was created in. Modes:

- ``localize``: every frame is localized in the map (2D: :class:`lidarslam.slam2d.localize.Localizer`; depth:
  :class:`lidarslam.service.in_map3d.Relocalization3D`), which is never changed. :class:`Localization2D` stands
  where ``Slam2D`` stands in a plain session: the live map, the map downloads and the occupancy grid are the
  saved map's, the trajectory the localized frames'.
- ``extend``: the frames continue the map (2D: :class:`Extension2D` over
  ``lidarslam.slam2d.continuation.Continuation``; depth: :class:`lidarslam.service.in_map3d.Extension3D` over
  ``Mapper3D.continuing``): one map and one pose graph of the old keyframes and the new.

The cores pickle with the session's pipeline (the worker's checkpoints) without the localizer's likelihood
grid, which is rebuilt on first use after a load (as ``Slam2D`` does with its k-d trees).
"""

from __future__ import annotations

import pickle
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError, LidarSlamError, SlamError
from lidarslam.geometry import SE2
from lidarslam.service.codec import UploadError
from lidarslam.service.in_map3d import (
    MAP3D_ENCODING,
    POINTS3D_ENCODING,
    Extension3D,
    Relocalization3D,
    load_map3d_bytes,
    load_saved3d_bytes,
    map3d_of,
    saved3d_bytes,
)

MAP2D_ENCODING = "map2d.npz"


@dataclass(frozen=True)
class BaseMap:
    """The map a session was created in: its source session, the source's checkpoint seq it was taken at, and
    the map's bytes in ``encoding``."""

    session: str
    seq: int
    mode: str
    encoding: str
    payload: bytes


# -------------------------------------------------------------------- the map of a session
def map2d_bytes(saved: Any) -> bytes:
    """A SavedMap2D as the bytes of its ``map2d.npz``."""
    with tempfile.TemporaryDirectory() as tmp:
        return Path(saved.save(tmp)).read_bytes()


def load_map2d_bytes(payload: bytes) -> Any:
    """The SavedMap2D of :func:`map2d_bytes`' bytes (checked as ``load_map2d`` checks a file)."""
    from lidarslam.slam2d.mapfile import MAP2D_FILE, load_map2d

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / MAP2D_FILE).write_bytes(payload)
        return load_map2d(tmp)


def saved_map_of(core: Any) -> Any:
    """The 2D map a session's core holds now: a ``Slam2D``'s keyframes, or the map a session in a map uses."""

    if isinstance(core, Localization2D):
        return core.saved
    slam = core
    if isinstance(core, Extension2D):  # the map so far: the saved one until the run started
        slam = core.continuation.slam
        if slam is None:
            return core.view.saved
    if not slam.keyframes:
        raise SlamError("no keyframe yet")
    return slam.saved_map()


def take_base_map(map_sid: str, kind: str, mode: str, checkpoint: tuple[int, bytes] | None,
                  map_kind: str) -> BaseMap:  # fmt: skip
    """The map of session ``map_sid`` (kind ``map_kind``, its newest ``checkpoint``) for a new ``kind`` session in
    ``mode``; UploadError naming the field ``map`` when it holds none or is of another kind."""
    if map_kind != kind:
        raise UploadError(f"map session {map_sid} is a {map_kind} session: a {kind} session can only be created in a"
                          f" {kind} session's map", 422, "map")  # fmt: skip
    if checkpoint is None:
        raise UploadError(f"map session {map_sid} holds no map yet (no frame processed); create the session once it"
                          " has mapped", 409, "map")  # fmt: skip
    seq, state = checkpoint
    try:
        pipeline = pickle.loads(state)
        if kind == "depth" and mode == "extend":
            return BaseMap(map_sid, seq, mode, MAP3D_ENCODING, saved3d_bytes(pipeline.core))
        if kind == "depth":
            return BaseMap(map_sid, seq, mode, POINTS3D_ENCODING, map3d_of(pipeline.core))
        saved = saved_map_of(pipeline.core)
    except UploadError:
        raise
    except (SlamError, DepthError) as err:
        raise UploadError(f"map session {map_sid} holds no map yet ({err} after frame {seq}); create the session once"
                          " it has mapped", 409, "map") from err  # fmt: skip
    except Exception as err:  # a checkpoint of another code version
        raise UploadError(f"the map of session {map_sid} cannot be read ({type(err).__name__}: {err}); try again once"
                          " its worker has processed it", 409, "map") from err  # fmt: skip
    return BaseMap(map_sid, seq, mode, MAP2D_ENCODING, map2d_bytes(saved))


# -------------------------------------------------------------------- 2D: the saved map as a core sees it
@dataclass(frozen=True)
class _FixedGraph:
    """The saved map's keyframe poses, where a Slam2D has its pose graph (the live map reads ``poses``)."""

    poses: tuple[SE2, ...]


class SavedMapView:
    """A saved 2D map read as the service reads a ``Slam2D``'s map: ``keyframes``, ``graph.poses``,
    ``graph_version``, ``config``, ``point_map()``, ``occupancy_grid()``."""

    def __init__(self, saved: Any) -> None:
        self.saved = saved
        self.config = saved.slam2d_config()
        self.keyframes = saved.keyframes
        self.graph = _FixedGraph(tuple(saved.keyframe_poses()))
        self.graph_version = 0

    def point_map(self) -> NDArray[np.float64]:
        """(N, 2) world points of the saved map, thinned on its map voxel, metres."""
        from lidarslam.slam2d.localmap import PointMap

        parts = [(kf.pose, kf.points, kf.normals) for kf in self.keyframes]
        return PointMap.merge(parts, self.config.frontend.map_voxel_m).points

    def occupancy_grid(self) -> Any:
        """The saved map's occupancy grid (every keyframe scan at its pose)."""
        from lidarslam.slam2d.grid import build_occupancy_grid

        origins = [kf.pose.apply(kf.laser_origin[None, :])[0] for kf in self.keyframes]
        clouds = [kf.pose.apply(kf.full_points) for kf in self.keyframes]
        return build_occupancy_grid(origins, clouds, self.config.grid)


def _outcome(found: Any) -> dict[str, Any]:
    """A LocalizedScan as the poses' ``localization``: status, score, and why not localized."""
    out: dict[str, Any] = {"status": found.status, "score": round(float(found.score), 4)}
    if found.reason:
        out["reason"] = found.reason
    return out


# -------------------------------------------------------------------- 2D localization
class Localization2D(SavedMapView):
    """Scans localized in a saved map, which is never changed: the core of a ``localize`` session.

    Beside the map (:class:`SavedMapView`) it answers ``add_scan`` (the map pose, or None while not localized),
    ``trajectory``, ``scan_stamps`` and ``poses`` (of the localized scans); ``last`` is the newest scan's
    :class:`~lidarslam.slam2d.localize.LocalizedScan`.
    """

    def __init__(self, saved: Any) -> None:
        from lidarslam.slam2d.localize import Localizer

        super().__init__(saved)
        self.localizer = Localizer.in_map(saved)
        self.scan_stamps: list[float] = []  # of the scans with a pose
        self._poses: list[SE2] = []
        self.last: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["localizer"] = replace(self.localizer, _grid=None)  # rebuilt on first use: MBs for a large map
        return state

    def add_scan(self, scan: Any) -> SE2 | None:
        """The scan's pose in the map (``T_map_base``), or None while it is not localized. A spinning scanner's
        sweep is moved to its end by the motion localized so far, and stamped there, as the map's run took it."""
        from lidarslam.slam2d.deskew import SweepMotion

        fe = self.config.frontend
        # (a session pickled before it had one gets one)
        motion = self.__dict__.setdefault("motion", SweepMotion(enabled=fe.deskew_sweep))
        stamp, points = motion.points(scan, fe.min_range_m, fe.max_range_m)
        self.last = found = self.localizer.localize(points, scan.odom)
        motion.update(found.fixed, stamp)
        if found.pose is None:
            return None
        self.scan_stamps.append(stamp)
        self._poses.append(found.pose)
        return found.pose

    def detail(self) -> dict[str, Any]:
        """The newest scan's outcome as the poses' ``localization``."""
        return _outcome(self.last)

    def poses(self) -> list[SE2]:
        return list(self._poses)

    def trajectory(self) -> Any:
        from lidarslam.geometry.trajectory import Trajectory

        if not self._poses:
            raise SlamError("no scan localized yet: the trajectory is empty")
        return Trajectory.from_se2(np.array(self.scan_stamps), self._poses)


# -------------------------------------------------------------------- 2D extension
class Extension2D:
    """Scans that map on from a saved map: the core of an ``extend`` session
    (``lidarslam.slam2d.continuation.Continuation``).

    Until the scans are localized in the map it shows the saved map (:class:`SavedMapView`) and the frames have no
    pose; from then on it is the continuation's ``Slam2D``, which holds the saved keyframes first and this session's
    after them (one map, one pose graph). Its ``graph_version`` is the run's + 1 from the start, so the live map
    sends the whole map (and the path of the scans held back, placed on the map) once the run starts.
    """

    def __init__(self, saved: Any, config: Any) -> None:
        from lidarslam.slam2d.continuation import Continuation

        self.view = SavedMapView(saved)
        self.continuation = Continuation(saved, config)
        self._outcome: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        held = self.continuation._localizer  # while not localized: its likelihood grid is rebuilt on first use
        if held is not None:
            state["continuation"] = replace(self.continuation, _localizer=replace(held, _grid=None))
        return state

    @property
    def _map(self) -> Any:
        return self.continuation.slam if self.continuation.slam is not None else self.view

    @property
    def config(self) -> Any:
        return self.continuation.slam.config if self.continuation.slam is not None else self.view.config

    @property
    def keyframes(self) -> Any:
        return self._map.keyframes

    @property
    def graph(self) -> Any:
        return self._map.graph

    @property
    def graph_version(self) -> int:
        slam = self.continuation.slam
        return 0 if slam is None else int(slam.graph_version) + 1

    @property
    def scan_stamps(self) -> list[float]:
        slam = self.continuation.slam
        return [] if slam is None else list(slam.scan_stamps)

    def add_scan(self, scan: Any) -> SE2 | None:
        """The scan's pose in the (growing) map, or None while the session is not yet localized in it."""
        started = self.continuation.slam is not None
        pose = self.continuation.add_scan(scan)
        if started:
            self._outcome = None  # mapping as any session
        elif pose is None:
            self._outcome = {"status": "not localized", "score": 0.0, "reason": "not yet localized in the map"}
        else:
            self._outcome = {"status": "global", "score": None, "reason": "localized in the map: mapping on from here"}
        return pose

    def detail(self) -> dict[str, Any] | None:
        return self._outcome

    def poses(self) -> list[SE2]:
        slam = self.continuation.slam
        return [] if slam is None else list(slam.poses())

    def trajectory(self) -> Any:
        if self.continuation.slam is None:
            raise SlamError("not localized in the map yet: the trajectory is empty")
        return self.continuation.slam.trajectory()

    def point_map(self) -> NDArray[np.float64]:
        return np.asarray(self._map.point_map(), dtype=np.float64)

    def occupancy_grid(self) -> Any:
        return self._map.occupancy_grid()


def core_in_map(kind: str, base: BaseMap, config: dict[str, Any] | None) -> Any:
    """The core of a session created in ``base``: localization, or the map's continuation."""
    if base.mode == "localize" and config:
        raise UploadError("config: a session localizing in a map uses the map's config; leave config out", 422,
                          "config")  # fmt: skip
    want = {"lidar2d": MAP2D_ENCODING, "depth": POINTS3D_ENCODING if base.mode == "localize" else MAP3D_ENCODING}
    if base.encoding != want.get(kind):
        raise UploadError(f"the map of session {base.session} is no {kind} map to {base.mode} ({base.encoding})",
                          409, "map")  # fmt: skip
    try:
        if kind == "depth" and base.mode == "localize":
            return Relocalization3D(*load_map3d_bytes(base.payload))
        saved: Any = load_saved3d_bytes(base.payload) if kind == "depth" else load_map2d_bytes(base.payload)
    except LidarSlamError as err:
        raise UploadError(f"the map of session {base.session} cannot be read: {err}", 409, "map") from err
    if base.mode == "localize":
        return Localization2D(saved)
    # The session's config overrides the map's own, field by field (a ConfigError: 422 naming config).
    if kind == "depth":
        from lidarslam.depth3d.config import config_from_dict

        return Extension3D(saved, config_from_dict(_merged(saved.config, config)) if config else None)
    from lidarslam.slam2d.config import Slam2DConfig

    cfg = Slam2DConfig.from_dict(_merged(saved.config, config), source="session config") if config else None
    return Extension2D(saved, cfg)


def _merged(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out
