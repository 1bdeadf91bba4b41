"""What the worker, the renderer and the API ask of a session's pipeline, whatever its kind.

:class:`Pipeline` is that contract; :class:`FramePipeline` does the part every kind shares (the frame count, the
skip marker, the stored encoding's check, the live map's bookkeeping), and each kind
(:mod:`lidarslam.service.scan_pipeline`, :mod:`lidarslam.service.depth_pipeline`) adds how its session
parameters are checked, how its core is built, how a stored frame becomes the core's input, and its map.
The registry of kinds is :mod:`lidarslam.service.pipelines`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ServiceError
from lidarslam.service.live_map import LiveMapTracker, MapDelta

log = logging.getLogger("lidarslam.worker")
SKIP_ENCODING = "skip"


class Pipeline(Protocol):
    """One session's mapping state: fed the stored frames in sequence order, it reaches the same state (the
    pipelines are deterministic) and pickles (the worker's checkpoint)."""

    kind: str
    frames: int
    detail: dict[str, Any] | None  # the newest frame's localization, in a session created in a map
    live: LiveMapTracker

    def prepare(self) -> None: ...

    def add(self, encoding: str, payload: bytes, *, seq: int | None = None) -> tuple[float, NDArray[np.float64] | None]:
        ...

    def take_map_delta(self) -> MapDelta | None: ...

    def trajectory(self) -> Any: ...

    def map_points(self) -> NDArray[np.float64]: ...


@runtime_checkable
class GridPipeline(Protocol):
    """A pipeline whose map is an occupancy grid too (``map.pgm``, ``map.png``, ``map.yaml``)."""

    def occupancy_grid(self) -> Any: ...


@runtime_checkable
class MeshPipeline(Protocol):
    """A pipeline that fuses a triangle mesh (``mesh.ply``)."""

    def mesh(self) -> Any: ...


class FramePipeline:
    """The part of every kind's pipeline that does not depend on the kind; ``add(encoding, payload)`` returns the
    frame's stamp and (4, 4) T_world_sensor.

    A kind sets ``KIND``, ``ENCODING`` (its stored frame layout), ``TRACKER`` (its live map), ``check_params``
    (its sensor parameters' check) and implements :meth:`_add_payload`; its constructor calls :meth:`_start` (the
    frame count, the live map) and builds ``self.core``."""

    KIND: ClassVar[str]
    ENCODING: ClassVar[str]
    TRACKER: ClassVar[type[LiveMapTracker]]
    core: Any
    live: LiveMapTracker
    # The sensor parameters of a new session, normalised (keyword arguments max_beams, max_pixels).
    check_params: ClassVar[Callable[..., dict[str, Any]]]

    def _start(self, params: dict[str, Any]) -> None:
        self.kind = self.KIND
        self.params = params
        self.frames = 0
        self.detail: dict[str, Any] | None = None
        self.live = self.TRACKER()

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("detail", None)
        self.__dict__.update(state)
        if "live" not in state:  # a checkpoint from before live maps: the next delta is the whole map
            self.live = self.TRACKER()
            self.live.recorded = self.live.recorded_frames(self.core)
            self.live.seqs = list(range(self.live.recorded))
            self.live.full_due = True

    def prepare(self) -> None:
        """Build now what the core would build on its next frame and is slow (a depth session in a map: its
        relocalization map, 12 s for stray-office-a's 480,000 points), so that it never counts against a
        frame's time budget (the worker calls this after building or restoring a pipeline)."""
        prepare = getattr(self.core, "prepare", None)
        if prepare is not None:
            prepare()

    # ---------------------------------------------------------------- frames
    def add(self, encoding: str, payload: bytes, *, seq: int | None = None) -> tuple[float, NDArray[np.float64] | None]:
        """Feed one stored frame (its sequence number ``seq``); returns (stamp, (4, 4) pose), the pose None for a
        frame not localized in a session's map (``detail`` says why). Raises LidarSlamError on an unusable frame.
        What the map gained waits in :meth:`take_map_delta`."""
        seq = self.frames if seq is None else seq
        self.detail = None
        try:
            stamp, pose = self._add(encoding, payload)
        except Exception:
            self._track(seq, None)
            raise
        self._track(seq, pose)
        return stamp, pose

    def _track(self, seq: int, pose: NDArray[np.float64] | None) -> None:
        try:
            self.live.after_frame(self.core, seq, pose)
        except Exception:  # the live map must never cost a frame its pose: send the whole map next time
            log.exception("live map of frame %d failed; the next update is a full one", seq)
            self.live.full_due = True

    def take_map_delta(self) -> MapDelta | None:
        """The map's change since the last call (None when no frame was added since, or it failed)."""
        try:
            return self.live.take(self.core)
        except Exception:
            log.exception("live map delta failed; clients keep the map they have")
            self.live.drop_pending()
            return None

    def _add(self, encoding: str, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        if encoding == SKIP_ENCODING:  # the client declared this seq lost: nothing reaches the pipeline
            raise ServiceError("skipped: the client declared this frame lost")
        self.frames += 1
        if encoding != self.ENCODING:
            raise ServiceError(f"{self.KIND} session got a frame encoded as {encoding!r}")
        return self._add_payload(payload)

    def _add_payload(self, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        raise NotImplementedError

    def _localization(self) -> None:
        """The newest frame's localization, when the session localizes in a map (its core says so)."""
        if hasattr(self.core, "detail"):
            self.detail = self.core.detail()

    # ---------------------------------------------------------------- outputs
    def trajectory(self) -> Any:
        """The current best trajectory (a ``Trajectory``; after loop closure where the pipeline has it)."""
        return self.core.trajectory()

    def map_points(self) -> NDArray[np.float64]:
        """The map as (N, 3) points, metres."""
        raise NotImplementedError
