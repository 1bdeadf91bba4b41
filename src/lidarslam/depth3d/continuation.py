"""Continuing a saved 3D map with a new capture of the same place (issue 18): localize it, then map on.

Three steps, each one call: :func:`relocalization_map` makes the saved map (:mod:`lidarslam.depth3d.mapfile`)
ready for the global step (its merged, filtered map points, normals facing the keyframes' cameras, FPFH
features); :func:`localize_start` runs that step (:class:`lidarslam.depth3d.relocalize.Relocalizer`: FPFH +
RANSAC, the rival test, point-to-plane refinement) on the capture's first frames, one after the other, until one
is localized; :func:`continue_capture` maps the capture from that frame with :meth:`Mapper3D.continuing`, whose
graph starts with the saved keyframes and edges, so the new trajectory is in the saved map's frame, loops
between the sessions close, and the result is one map. The frames before the localized one are left out.

No files, no printing: the CLI (:mod:`lidarslam.cli.map3d`) reads and writes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import MapperConfig, PreprocessConfig
from lidarslam.depth3d.keyframes import global_map
from lidarslam.depth3d.mapfile import SavedMap3D
from lidarslam.depth3d.mapper import continue_mapper
from lidarslam.depth3d.pipeline import RunResult, run_capture
from lidarslam.depth3d.preprocess import RayCache, frame_points, frame_stride
from lidarslam.depth3d.relocalize import RelocalizationMap, RelocalizeConfig, Relocalizer
from lidarslam.errors import DepthError, ReaderError
from lidarslam.types.depth import Capture, LazyFrames

FloatArray = NDArray[np.float64]

LOCALIZE_WITHIN = 10  # frames the global step tries before a capture is refused


@dataclass(frozen=True, eq=False)
class SessionStart:
    """Where a new capture begins in a saved map: its first localized frame (index in the capture), that frame's
    T_map_camera (4, 4), the fit's inlier share, and why each earlier frame was not localized."""

    frame: int
    T_map_camera: FloatArray
    score: float
    not_localized: tuple[str, ...] = ()


def relocalization_map(saved: SavedMap3D, config: RelocalizeConfig | None = None) -> RelocalizationMap:
    """The saved map ready for the global step: its map points merged and filtered as ``map.ply`` is
    (:func:`lidarslam.depth3d.keyframes.global_map`), normals facing the nearest keyframe camera."""
    poses = saved.keyframe_poses()
    points = global_map(list(saved.keyframes), poses, saved.mapper_config().map)
    return RelocalizationMap(points, config, viewpoints=poses[:, :3, 3])


def localize_start(relocalization_map: RelocalizationMap, capture: Capture, preprocess: PreprocessConfig, *,
                   within: int = LOCALIZE_WITHIN) -> SessionStart:  # fmt: skip
    """The first of the capture's first ``within`` frames the global step localizes (no initial pose) and the
    next frame confirms (tracked from it by the same :class:`Relocalizer`; the capture's last frame needs none);
    a :class:`DepthError` naming the capture and the last frame's reason when none is. A frame that cannot be
    read counts as not localized. The confirmation: a synthetic corridor's frame was found in a room's map at
    0.71 of its points within 3 cm (0.6 pass), and its next frame did not track from there."""
    rays: RayCache = {}
    reasons: list[str] = []
    tried = min(within, len(capture.frames))

    def points(k: int) -> NDArray[np.float64] | None:
        try:
            frame = capture.frames[k]
        except ReaderError as err:
            reasons.append(f"frame {k}: {err}")
            return None
        return frame_points(frame, preprocess, frame_stride(frame, preprocess), rays)

    for k in range(tried):
        localizer = Relocalizer(relocalization_map)  # nothing carried over from a refuted fix
        if (pts := points(k)) is None:
            continue
        result = localizer.localize(pts)
        if result.pose is None:
            reasons.append(f"frame {k}: {result.reason}")
            continue
        if k + 1 == len(capture.frames):
            return SessionStart(k, result.pose, result.score, tuple(reasons))
        if (after := points(k + 1)) is None:
            continue
        check = localizer.localize(after)
        if check.status == "tracked":
            return SessionStart(k, result.pose, result.score, tuple(reasons))
        reasons.append(f"frame {k}: found (inliers {result.score:.2f}) but frame {k + 1} did not track from there "
                       f"({check.reason or check.status})")  # fmt: skip
    last = reasons[-1] if reasons else "no frames"
    raise DepthError(f"capture {capture.name}: not localized in the map within its first {tried} frames, so not "
                     f"continued ({last})")  # fmt: skip


def frames_from(capture: Capture, first: int) -> Capture:
    """The capture from frame ``first`` on (the reference and IMU kept whole: they are paired by stamp)."""
    frames = capture.frames
    tail = LazyFrames(len(frames) - first, lambda i: frames[first + i])
    return Capture(capture.name, tail, capture.reference, capture.imu, capture.format, capture.notes)


def continue_capture(saved: SavedMap3D, capture: Capture, start: SessionStart, config: MapperConfig | None = None, *,
                     use_imu: bool = True, on_frame: Callable[[int, int], None] | None = None,
                     on_bad_frame: Literal["skip", "fail"] = "skip",
                     warn: Callable[[str], None] | None = None) -> RunResult:  # fmt: skip
    """Map ``capture`` from ``start.frame`` on, going on with ``saved`` (config: the map's own by default); the
    result's mapper holds the whole map (saved and new keyframes, one graph, refined together by ``finish``) and
    the new frames' trajectory in the saved map's frame."""
    mapper = continue_mapper(saved, start.T_map_camera, config, imu=capture.imu if use_imu else None)
    return run_capture(frames_from(capture, start.frame), mapper=mapper, on_frame=on_frame,
                       on_bad_frame=on_bad_frame, warn=warn)  # fmt: skip
