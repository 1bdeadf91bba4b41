"""Does the depth agree with a reference trajectory? The depth's own optimum, started at the reference.

ATE against a reference (ARKit's poses, a dataset's ground truth) mixes two things: how far the mapper is from the
best the depth allows, and how far that best is from the reference. Here the second is measured on its own, for
one capture: the mapper's keyframes are put at the reference's poses and refined there
(:func:`lidarslam.depth3d.refine.refine_keyframes`, the same pair edges, graph and holds as the mapper's final
refinement; the reference's steps hold along the directions a pair leaves free), and each pair of consecutive
keyframes is registered from the reference's relative pose. When the refinement started at the reference moves
several centimetres away from it, no depth-only mapper ends closer to that reference than about that: either the
depth (its calibration, its noise) or the reference is off by that much, and which one the depth cannot tell.
This is the check of Choi, Zhou & Koltun's multiway registration run backwards: from the reference's poses, not to
them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.keyframe import Keyframe
from lidarslam.depth3d.motion import se3_log
from lidarslam.depth3d.refine import RefineConfig, pair_clouds, pair_edge, refine_keyframes
from lidarslam.depth3d.registration import Registration
from lidarslam.errors import DepthError
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory


@dataclass(frozen=True)
class DepthReferenceAgreement:
    """How far the depth's own optimum lies from a reference, over a capture's keyframes.

    ``refined_ate_m`` / ``refined_sim3_ate_m``: keyframe ATE (SE(3) / Sim(3) alignment) against the reference of the
    refinement started at the reference's poses. ``consecutive_*``: consecutive keyframes registered from the
    reference's relative pose, the median distance (m) and angle (degrees) the registration moves from it, and the
    median of its move along the reference's step over the step's length (``along_step_excess``: +0.03 = the
    depth says steps are 3 % longer; over the ``along_steps`` steps of at least ``min_step_m``)."""

    keyframes: int
    refined_ate_m: float
    refined_sim3_ate_m: float
    consecutive_pairs: int
    consecutive_translation_m: float
    consecutive_rotation_deg: float
    along_step_excess: float
    along_steps: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in dataclasses.asdict(self).items()}


def depth_reference_agreement(keyframes: Sequence[Keyframe], reference_poses: NDArray[np.float64],
                              registration: Registration, config: RefineConfig, *,
                              min_step_m: float = 0.05) -> DepthReferenceAgreement:
    """The agreement of the keyframes' depth with ``reference_poses`` (K, 4, 4), one T_world_camera per keyframe
    (e.g. :func:`lidarslam.experiments.depth_run.reference_keyframe_poses`); ``along_step_excess`` over the reference's
    steps of at least ``min_step_m``. The keyframes are not changed."""
    if len(keyframes) < 3 or len(reference_poses) != len(keyframes):
        raise DepthError(f"the depth-reference check needs >= 3 keyframes and one reference pose each, got "
                         f"{len(keyframes)} and {len(reference_poses)}")
    ref = np.asarray(reference_poses, dtype=np.float64)
    at_reference = [dataclasses.replace(kf, T_world_camera=T.copy()) for kf, T in zip(keyframes, ref, strict=True)]
    refined, _ = refine_keyframes(at_reference, registration, dataclasses.replace(config, rounds=max(config.rounds, 1)))
    stamps = np.array([kf.stamp for kf in keyframes], dtype=np.float64)
    truth = Trajectory(stamps, ref)
    moved = [ate(Trajectory(stamps, refined), truth, alignment=a).rmse_m for a in ("se3", "sim3")]
    targets, sources = pair_clouds(keyframes, registration, config)
    translation, rotation, along = [], [], []
    for k in range(len(keyframes) - 1):
        edge = pair_edge(registration, targets, sources, ref, k, k + 1, config)
        if edge is None:
            continue
        T_ref = se3_inverse(ref[k]) @ ref[k + 1]
        residual = se3_log(se3_inverse(T_ref) @ edge.T_i_j)  # the registration's move, in keyframe k + 1's axes
        translation.append(float(np.linalg.norm(residual[3:])))
        rotation.append(float(np.degrees(np.linalg.norm(residual[:3]))))
        step = T_ref[:3, 3]
        length = float(np.linalg.norm(step))
        if length >= min_step_m:  # the move along the step, in keyframe k's axes
            along.append(float((edge.T_i_j[:3, 3] - step) @ step) / length**2)
    nan = float("nan")
    return DepthReferenceAgreement(
        keyframes=len(keyframes), refined_ate_m=moved[0], refined_sim3_ate_m=moved[1],
        consecutive_pairs=len(translation),
        consecutive_translation_m=float(np.median(translation)) if translation else nan,
        consecutive_rotation_deg=float(np.median(rotation)) if rotation else nan,
        along_step_excess=float(np.median(along)) if along else nan, along_steps=len(along))
