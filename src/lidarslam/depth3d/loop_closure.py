"""Loop closure for the 3D mapper, with a bounded cost per frame.

A new keyframe queues the old keyframes near it that view the same place (:func:`loop_candidates`); the mapper
verifies one queued candidate per tracked frame (:meth:`LoopVerifier.verify`): a quick check first (a few ICP
iterations of a subsample of the keyframe's points), then full ICP from there, accepted when enough of the
keyframe matched with a small correction. Targets (the candidate and its neighbours, in the world) and
sources (camera frame) are prepared once and reused; the verifier holds native handles only and is rebuilt
from the keyframes after unpickling, so a resumed mapper verifies to the identical result.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import LoopConfig
from lidarslam.depth3d.pose_graph import Edge
from lidarslam.depth3d.registration import Prepared, Registration, RegistrationResult
from lidarslam.geometry.se3 import se3_inverse, transform_points_3d


class KeyframeLike(Protocol):
    T_world_camera: NDArray[np.float64]
    points: NDArray[np.float64]
    scale: float


def keyframe_target(registration: Registration, keyframes: Sequence[KeyframeLike], ids: Sequence[int],
                    voxel_m: float) -> Prepared:
    """The keyframes' points (camera frame each) in the world, merged per voxel of ``voxel_m`` times the smallest
    keyframe scale, with covariances and a KD-tree: a registration target."""
    pts = np.vstack([transform_points_3d(keyframes[i].T_world_camera, keyframes[i].points) for i in ids])
    scale = min(keyframes[i].scale for i in ids)
    return registration.preprocess(pts, voxel_m * scale, as_target=True)


def loop_candidates(keyframes: Sequence[KeyframeLike], config: LoopConfig) -> list[tuple[int, int]]:
    """(k, j) for the newest keyframe k and the (at most two) nearest old keyframes j, ``min_keyframe_gap`` back,
    within ``radius_m`` and viewing within ``max_angle_deg``; nearest first."""
    k = len(keyframes) - 1
    if not config.enabled or k < config.min_keyframe_gap:
        return []
    cur = keyframes[k].T_world_camera
    found = []
    for j in range(k - config.min_keyframe_gap + 1):
        old = keyframes[j].T_world_camera
        dist = float(np.linalg.norm(old[:3, 3] - cur[:3, 3]))
        view = np.degrees(np.arccos(np.clip(old[:3, 2] @ cur[:3, 2], -1, 1)))
        if dist <= config.radius_m and view <= config.max_angle_deg:
            found.append((dist, j))
    return [(k, j) for _, j in sorted(found)[:2]]


class LoopVerifier:
    """Verifies loop candidates with cached targets and sources (native handles: never pickled)."""

    def __init__(self, registration: Registration, config: LoopConfig, target_voxel_m: float) -> None:
        self.registration = registration
        self.config = config
        self.target_voxel_m = target_voxel_m
        self.targets: dict[int, Prepared] = {}  # world frame, per candidate place j
        self.sources: dict[tuple[int, int], Prepared] = {}  # (keyframe, stride), camera frame

    def poses_moved(self) -> None:
        """The graph moved the keyframes: world-frame targets are stale (camera-frame sources are not)."""
        self.targets.clear()

    def target(self, keyframes: Sequence[KeyframeLike], j: int, k: int) -> Prepared:
        """Keyframes j-2..j+2 (none newer than the loop gap allows) in the world, prepared once and reused
        by the next keyframes that see the same place."""
        if j not in self.targets:
            ids = [i for i in range(j - 2, j + 3) if 0 <= i <= k - self.config.min_keyframe_gap]
            self.targets[j] = keyframe_target(self.registration, keyframes, ids, self.target_voxel_m)
        return self.targets[j]

    def source(self, keyframes: Sequence[KeyframeLike], k: int, stride: int) -> Prepared:
        """Keyframe k's points (camera frame), every ``stride``-th, prepared once per keyframe."""
        for key in [key for key in self.sources if key[0] < k]:  # candidates are verified oldest k first
            del self.sources[key]
        if (k, stride) not in self.sources:
            pts = keyframes[k].points[::stride]
            self.sources[(k, stride)] = self.registration.prepare(pts, as_target=False)
        return self.sources[(k, stride)]

    def verify(self, keyframes: Sequence[KeyframeLike], k: int, j: int) -> Edge | None:
        """The loop edge j -> k if keyframe k matches the place of keyframe j, else None. The quick check
        (``coarse_iterations`` of ICP of every ``coarse_stride``-th point) must match ``coarse_min_fitness``
        (on stray-office-a every candidate fails it, at fitness 0.1-0.3, in 15-22 ms where full ICP took 80-90)."""
        c = self.config
        T_world_k = keyframes[k].T_world_camera
        target = self.target(keyframes, j, k)
        coarse = self.registration.align(target, self.source(keyframes, k, max(1, c.coarse_stride)), T_world_k,
                                         max_iterations=c.coarse_iterations)
        if not self._fits(coarse, T_world_k, c.coarse_min_fitness):
            return None
        res = self.registration.align(target, self.source(keyframes, k, 1), coarse.T_target_source)
        if not self._fits(res, T_world_k, c.min_fitness):
            return None
        T_j_k = se3_inverse(keyframes[j].T_world_camera) @ res.T_target_source
        return Edge(j, k, T_j_k, np.array([c.loop_sigma_rad] * 3 + [c.loop_sigma_m] * 3), loop=True)

    def _fits(self, res: RegistrationResult, T_world_k: NDArray[np.float64], min_fitness: float) -> bool:
        correction = se3_inverse(T_world_k) @ res.T_target_source
        small = np.linalg.norm(correction[:3, 3]) <= self.config.max_correction_m
        return bool(res.fitness >= min_fitness and small)
