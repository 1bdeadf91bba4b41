"""What the depth mappers share: the record of the frames given, the streamed inertial samples, the surface their
callers use.

:class:`lidarslam.depth3d.mapper.Mapper3D` (the default mode) and :class:`lidarslam.depth3d.seed.SeedMapper3D`
(the seed replica, kept for comparison) are both a :class:`DepthMapper`; :func:`lidarslam.depth3d.mapper.make_mapper`
picks one by ``config.mode``. State is numpy and plain python only (the service pickles mappers).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError
from lidarslam.types.depth import DepthFrame, ImuSamples

if TYPE_CHECKING:
    from lidarslam.depth3d.config import MapperConfig
    from lidarslam.depth3d.keyframe import Keyframe, MapperStats
    from lidarslam.depth3d.mapfile import SavedMap3D
    from lidarslam.depth3d.pose_graph import Edge
    from lidarslam.geometry.trajectory import Trajectory


class DepthMapper(ABC):
    """Depth frames in (``add_frame(frame) -> T_world_camera (4, 4)``), a trajectory and a map out.

    Every frame given is recorded: its stamp, its index, whether it was lost; ``skipped`` names the frames too
    sparse to register. ``keyframes``, ``edges``, ``loops``, ``refined_edges`` and ``session`` describe the map's
    keyframes and graph (empty and 0 where a mapper keeps none).
    """

    keyframes: list[Keyframe]
    edges: list[Edge]
    loops: int
    refined_edges: int
    session: int

    def __init__(self, config: MapperConfig, imu: ImuSamples | None) -> None:
        self.config = config
        self.imu = imu
        self.stamps: list[float] = []
        self.frame_indices: list[int] = []
        self.lost: list[bool] = []
        self.skipped: list[str] = []

    # -- streaming inertial data -----------------------------------------------------------------
    def add_imu(self, samples: ImuSamples) -> None:
        """Append inertial samples that arrived with a frame (feed them before that frame).

        The mapper reads the gyro and accelerometer from the last tracked frame to the new frame's stamp, so a
        frame's prior needs the samples up to the first one after its stamp; with those present the streamed
        run equals the run given all samples up front (``imu=``) to the bit. Samples older than the last one at or
        before the last tracked frame are dropped (no later frame reads them), so a checkpoint stays small.
        Samples at or before the newest one held are ignored (a re-sent overlap).
        """
        held = self.imu
        if held is None:
            held = ImuSamples(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), samples.R_camera_imu,
                              samples.accel_sign)
        elif self.stamps:
            held = held.since(self.stamps[self._last_tracked()])
        self.imu = held.appended(samples)

    # -- the frames' record ------------------------------------------------------------------------
    def _check_follows(self, frame: DepthFrame) -> None:
        """A frame must come after the last one (checked before any state changes)."""
        if self.stamps and frame.stamp <= self.stamps[-1]:
            raise DepthError(f"depth frame {frame.index}: stamp {frame.stamp} does not follow {self.stamps[-1]}")

    def _last_tracked(self) -> int:
        """The latest frame not lost (the first frame when all were)."""
        base = len(self.stamps) - 1
        while base > 0 and self.lost[base]:
            base -= 1
        return base

    # -- the surface -------------------------------------------------------------------------------
    @abstractmethod
    def add_frame(self, frame: DepthFrame) -> NDArray[np.float64]:
        """Track one frame and update the map; returns its estimated T_world_camera (4, 4)."""

    @abstractmethod
    def finish(self) -> int:
        """After the last frame: a final refinement where the mapper has one; the pair edges it used (0: none)."""

    @abstractmethod
    def saved_map(self) -> SavedMap3D:
        """The map of the run, to save and load back (:mod:`lidarslam.depth3d.mapfile`)."""

    @abstractmethod
    def trajectory(self) -> Trajectory:
        """T_world_camera of every tracked frame, at the frames' own stamps."""

    @abstractmethod
    def stats(self) -> MapperStats:
        """The run's counts."""

    @abstractmethod
    def map_points(self, *, filtered: bool = True,
                   keyframe_poses: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The global map (M, 3), metres."""

    @abstractmethod
    def mesh(self) -> Any:
        """A mesh (open3d TriangleMesh) of the map."""
