"""A depth session in an earlier depth session's map: the map's bytes and the cores that use it.

``localize``: the map is what ``lidarslam map3d CAPTURE --map DIR`` reads from a run folder (``cli/localize3d.py``):
the point map (the session's ``map.ply``), the camera positions of its trajectory (they orient the map's normals)
and the mapper config whose preprocessing turns depth into points. Stored as ``points3d.npz`` bytes (no pickle):
``header`` (JSON ``{"format": "lidarslam.service.map3d", "version": 1, "config": {...}}``), ``points`` (N, 3) and
``viewpoints`` (K, 3) float64 metres.

``extend``: the map is the map session's keyframes and pose graph as ``lidarslam map3d`` saves them
(``map3d.npz``, :mod:`lidarslam.depth3d.mapfile`), continued as ``map3d --continue`` does
(:mod:`lidarslam.depth3d.continuation`): :class:`Extension3D`.

:class:`Relocalization3D` stands where ``Mapper3D`` stands in a plain depth session. The relocalization map (Open3D
clouds and FPFH features: not picklable, seconds to build) is built by :meth:`Relocalization3D.prepare` when the
worker builds or restores the pipeline, outside any frame's time budget (else on the first frame); the
relocalizer's tracking state pickles without it.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError
from lidarslam.service.codec import UploadError

POINTS3D_ENCODING = "points3d.npz"
MAP3D_ENCODING = "map3d.npz"  # lidarslam.depth3d.mapfile's SavedMap3D
MAP3D_FORMAT = "lidarslam.service.map3d"


def map3d_bytes(points: NDArray[np.float64], viewpoints: NDArray[np.float64], config: dict[str, Any]) -> bytes:
    header = {"format": MAP3D_FORMAT, "version": 1, "config": config}
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header)), points=np.asarray(points, dtype=np.float64).reshape(-1, 3),
             viewpoints=np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3))  # fmt: skip
    return buf.getvalue()


def load_map3d_bytes(payload: bytes) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    """(points, viewpoints, config dict) of :func:`map3d_bytes`' bytes; DepthError when they are not such a map."""
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
            header = json.loads(str(npz["header"]))
            points, viewpoints = npz["points"], npz["viewpoints"]
    except (OSError, ValueError, KeyError) as err:
        raise DepthError(f"not a stored 3D map ({err})") from err
    if header.get("format") != MAP3D_FORMAT or header.get("version") != 1:
        raise DepthError(f"not a stored 3D map of version 1 (header {header.get('format')!r} {header.get('version')})")
    return points, viewpoints, dict(header["config"])


def map3d_of(core: Any) -> bytes:
    """The 3D map a depth session's core holds now, to relocalize in; DepthError when it holds too few points."""
    from lidarslam.depth3d.config import config_to_dict
    from lidarslam.depth3d.relocalize import RelocalizeConfig

    if isinstance(core, Relocalization3D):
        return map3d_bytes(core.points, core.viewpoints, config_to_dict(core.config))
    if isinstance(core, Extension3D) and core.mapper is None:  # not yet mapping: the map it was created in
        poses = core.saved.keyframe_poses()
        return map3d_bytes(core.map_points(), poses[:, :3, 3], core.saved.config)
    if isinstance(core, Extension3D):
        core = core.mapper
    points = np.asarray(core.map_points(), dtype=np.float64).reshape(-1, 3)
    if len(points) < RelocalizeConfig().min_points:
        raise DepthError(f"{len(points)} map points")
    viewpoints = np.asarray(core.trajectory().poses, dtype=np.float64)[:, :3, 3]
    return map3d_bytes(points, viewpoints, config_to_dict(core.config))


@dataclass(frozen=True)
class _WholeMap:
    """The saved map as one keyframe at the map's origin (what the live map publishes of a keyframe)."""

    T_world_camera: NDArray[np.float64]
    map_points: NDArray[np.float64]


class Relocalization3D:
    """Depth frames relocalized in a saved 3D map, which is never changed: the core of a ``localize`` session.

    It answers what the service asks of a ``Mapper3D``: ``add_frame`` (T_map_camera, or None while not
    localized), ``add_imu`` (unused: relocalization takes no motion prior), ``trajectory``, ``map_points`` and, for
    the live map, ``keyframes``, ``loops``, ``stamps`` and ``config``; ``mesh`` is refused (no depth is fused).
    """

    def __init__(self, points: NDArray[np.float64], viewpoints: NDArray[np.float64], config: dict[str, Any]) -> None:
        from lidarslam.depth3d.config import config_from_dict
        from lidarslam.depth3d.relocalize import Relocalizer

        self.points, self.viewpoints = points, viewpoints
        self.config = config_from_dict(config)
        self.keyframes = (_WholeMap(np.eye(4), points),)
        self.loops = 0
        self.stamps: list[float] = []  # of the frames with a pose
        self._poses: list[NDArray[np.float64]] = []
        self.last: Any = None
        self.relocalizer: Any = Relocalizer(None)  # type: ignore[arg-type]  # its map: built on the first frame
        self._rays: dict[Any, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(relocalizer=replace(self.relocalizer, map=None), _rays={})  # Open3D objects do not pickle
        return state

    def prepare(self) -> None:
        """Build the relocalization map now (seconds: the FPFH features of the whole map)."""
        self._ready()

    def _ready(self) -> Any:
        if self.relocalizer.map is None:
            from lidarslam.depth3d.relocalize import RelocalizationMap

            self.relocalizer = replace(self.relocalizer, map=RelocalizationMap(self.points, viewpoints=self.viewpoints))
        return self.relocalizer

    def add_imu(self, samples: Any) -> None:
        """Relocalization uses no IMU prior: the samples are not needed."""

    def add_frame(self, frame: Any) -> NDArray[np.float64] | None:
        import open3d as o3d

        from lidarslam.depth3d.preprocess import frame_points, frame_stride

        pre = self.config.preprocess
        points = frame_points(frame, pre, frame_stride(frame, pre), self._rays)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # RANSAC's fallback warnings
            self.last = found = self._ready().localize(points)
        if found.pose is None:
            return None
        self.stamps.append(frame.stamp)
        self._poses.append(found.pose)
        return np.asarray(found.pose, dtype=np.float64)

    def detail(self) -> dict[str, Any]:
        found = self.last
        out: dict[str, Any] = {"status": found.status, "score": round(float(found.score), 4)}
        if found.reason:
            out["reason"] = found.reason
        return out

    def trajectory(self) -> Any:
        from lidarslam.geometry.trajectory import Trajectory

        if not self._poses:
            raise DepthError("no frame localized yet: the trajectory is empty")
        return Trajectory(np.array(self.stamps, dtype=np.float64), np.stack(self._poses))

    def map_points(self, *, filtered: bool = True) -> NDArray[np.float64]:
        """The saved map's points (N, 3), metres (filtered already when it was taken)."""
        return self.points

    def mesh(self) -> Any:
        raise UploadError("a session localizing in a map fuses no mesh: download the map session's mesh.ply", 404)


# -------------------------------------------------------------------- extend
def saved3d_bytes(core: Any) -> bytes:
    """The keyframes and pose graph of a depth session's core as ``map3d.npz`` bytes; DepthError when it has
    none (no keyframe yet, the seed mode), UploadError when it is a session that only localizes."""
    import tempfile
    from pathlib import Path


    if isinstance(core, Relocalization3D):
        raise UploadError("the map session only localizes in a map and keeps no keyframes to map on from: extend"
                          " the map it localizes in", 422, "map")  # fmt: skip
    if isinstance(core, Extension3D):
        saved = core.saved if core.mapper is None else core.mapper.saved_map()
    else:
        saved = core.saved_map()
    with tempfile.TemporaryDirectory() as tmp:
        return Path(saved.save(tmp)).read_bytes()


def load_saved3d_bytes(payload: bytes) -> Any:
    """The SavedMap3D of :func:`saved3d_bytes`' bytes (checked as ``load_map3d`` checks a file)."""
    import tempfile
    from pathlib import Path

    from lidarslam.depth3d.mapfile import MAP3D_FILE, load_map3d

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / MAP3D_FILE).write_bytes(payload)
        return load_map3d(tmp)


class Extension3D:
    """Depth frames that map on from a saved 3D map: the core of a depth ``extend`` session.

    Until a frame is localized in the map, the saved map is shown (``keyframes``, ``map_points``) and the frames
    have no pose. As ``map3d --continue``'s :func:`~lidarslam.depth3d.continuation.localize_start` (but on every
    frame until one is: a live capture is not refused): the relocalizer's global step finds a frame, and the fix
    counts once the next frame tracks from it (else the search goes on from that next frame, a fresh relocalizer);
    then :meth:`Mapper3D.continuing` starts at the found frame's pose with that frame, then the confirming one, and
    from then on this is that mapper: one map and one pose graph, the saved keyframes first. The found frame waits
    in ``_candidate`` (it gets no pose of its own in the session's poses; the trajectory holds it). IMU samples
    before the start are not kept (the first frames map without the inertial prior). ``loops`` is the mapper's + 1
    from the start, so the live map sends the whole map once.
    """

    def __init__(self, saved: Any, config: Any = None) -> None:
        self.saved = saved
        self.mapper_config = config or saved.mapper_config()
        self.mapper: Any = None
        self.relocalizer: Any = None  # until the start; its map is built by prepare() or on the first frame
        self._candidate: tuple[Any, NDArray[np.float64], float] | None = None  # (frame, T_map_camera, score)
        self._rays: dict[Any, Any] = {}
        self._outcome: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        if self.relocalizer is not None:
            state["relocalizer"] = replace(self.relocalizer, map=None)
        state["_rays"] = {}
        return state

    def prepare(self) -> None:
        if self.mapper is None:
            self._ready()

    def _ready(self) -> Any:
        from lidarslam.depth3d.continuation import relocalization_map
        from lidarslam.depth3d.relocalize import Relocalizer

        if self.relocalizer is None:
            self.relocalizer = Relocalizer(relocalization_map(self.saved))
        elif self.relocalizer.map is None:
            self.relocalizer = replace(self.relocalizer, map=relocalization_map(self.saved))
        return self.relocalizer

    # -- what the service asks of a Mapper3D
    @property
    def config(self) -> Any:
        return self.mapper.config if self.mapper is not None else self.mapper_config

    @property
    def keyframes(self) -> Any:
        return self.mapper.keyframes if self.mapper is not None else self.saved.keyframes

    @property
    def loops(self) -> int:
        return 0 if self.mapper is None else int(self.mapper.loops) + 1

    @property
    def stamps(self) -> list[float]:
        return [] if self.mapper is None else list(self.mapper.stamps)

    def add_imu(self, samples: Any) -> None:
        if self.mapper is not None:
            self.mapper.add_imu(samples)

    def add_frame(self, frame: Any) -> NDArray[np.float64] | None:
        if self.mapper is not None:
            self._outcome = None  # mapping as any session
            return np.asarray(self.mapper.add_frame(frame), dtype=np.float64)
        import open3d as o3d

        from lidarslam.depth3d.mapper import continue_mapper
        from lidarslam.depth3d.preprocess import frame_points, frame_stride
        from lidarslam.depth3d.relocalize import Relocalizer

        pre = self.mapper_config.preprocess
        points = frame_points(frame, pre, frame_stride(frame, pre), self._rays)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            relocalizer = self._ready()
            if self._candidate is not None:  # the last frame's fix: does this frame track from it?
                held, T_held, score = self._candidate
                self._candidate = None
                if relocalizer.localize(points).status == "tracked":
                    self._outcome = {"status": "global", "score": round(score, 4),
                                     "reason": "localized in the map (the frame before, confirmed by this one):"
                                     " mapping on from here"}  # fmt: skip
                    self.mapper = continue_mapper(self.saved, T_held, self.mapper_config)
                    self.relocalizer, self._rays = None, {}
                    self.mapper.add_frame(held)
                    return np.asarray(self.mapper.add_frame(frame), dtype=np.float64)
                relocalizer = self.relocalizer = Relocalizer(relocalizer.map)  # refuted: search again from here
            found = relocalizer.localize(points)
        if found.pose is None:
            self._outcome = {"status": "not localized", "score": round(float(found.score), 4),
                             "reason": found.reason or "not yet localized in the map"}  # fmt: skip
            return None
        self._candidate = (frame, found.pose, float(found.score))
        self._outcome = {"status": "not localized", "score": round(float(found.score), 4),
                         "reason": "a fix found, being confirmed by the next frame"}  # fmt: skip
        return None

    def detail(self) -> dict[str, Any] | None:
        return self._outcome

    def trajectory(self) -> Any:
        if self.mapper is None:
            raise DepthError("not localized in the map yet: the trajectory is empty")
        return self.mapper.trajectory()

    def map_points(self, *, filtered: bool = True) -> NDArray[np.float64]:
        if self.mapper is not None:
            return np.asarray(self.mapper.map_points(filtered=filtered), dtype=np.float64)
        from lidarslam.depth3d.keyframes import global_map

        saved = self.saved
        return global_map(list(saved.keyframes), saved.keyframe_poses(), saved.mapper_config().map, filtered=filtered)

    def mesh(self) -> Any:
        if self.mapper is None:
            raise UploadError("not localized in the map yet: no mesh of the map it goes on with", 409)
        return self.mapper.mesh()
