"""A final refinement of all keyframes: dense GICP edges between every pair of overlapping keyframes, one pose graph.

Tracking registers each frame against the recent keyframes only, and the pose graph holds odometry edges between
consecutive keyframes and the few verified loops; the error of each step stays. Here, once the capture is mapped,
every keyframe is registered against each keyframe that sees the same place (camera centres within
``radius_m``, viewing directions within ``max_angle_deg``, the ``max_neighbours`` nearest), each registration's
small_gicp Hessian, scaled by its a-posteriori variance factor, is the information of its edge, and the graph of
all of them (robust Cauchy kernel, the first keyframe fixed) is optimised; then the pairs are registered again
from the refined poses, ``rounds`` times (multiway registration, as in Choi, Zhou & Koltun 2015 "Robust
reconstruction of indoor scenes", without their line processes). Frames move with their keyframe.

Clouds are prepared once, in each keyframe's own camera frame, so a round costs one GICP per pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.keyframe import Keyframe, is_rigid
from lidarslam.depth3d.pose_graph import solve_between
from lidarslam.depth3d.registration import Prepared, Registration, orthonormalized
from lidarslam.geometry.se3 import rotation_angle, se3_inverse
from lidarslam.posegraph import cauchy, gaussian_from_information


@dataclass(frozen=True)
class RefineConfig:
    """The final refinement (:mod:`lidarslam.depth3d.refine`): ``when`` "without-imu" (the default: only for a run
    that had no inertial samples), "always" or "never"; ``rounds = 0`` is off too.

    Measured (ATE against the reference, cm, off -> on): 7scenes-200 6.74 -> 6.1 (5.7 with 16 neighbours, 5.2
    with them and every source point, at twice the time), 7scenes-50 0.77 -> 0.9, stray-office-a without its
    imu.csv @60 Hz 12.75 -> 9.1 (@10 Hz 11.75 -> 12.0, Sim3 8.8 -> 6.9); the maps come out crisper (with the IMU:
    stray-office-a spread p50 1.98 -> 1.91 cm, ARKit's map 1.95). With the IMU the tracking's inertial
    information is worth more than the depth's self-consistency against ARKit: stray-office-a @60 Hz
    7.8 -> 11.2 cm (8.5 keeping the tracking's odometry edges in the graph), so not then.

    Along the translation directions a pair leaves free (``hold_ratio``: the eigenvalue of its Hessian's
    translation block below that share of the largest, as ``tracking.degenerate_ratio``) the pair edge pulls
    nothing and the tracking's step between consecutive keyframes holds at ``hold_sigma_m``
    (:func:`hold_free_directions`; 0: off). Without it the refinement undid the tracking's degenerate-direction
    hold: 3dscanner-corridor ATE 37.4 cm unrefined, 49.9 refined, 30.0 with the hold (Sim3 34.4 / 31.4 / 23.9;
    ratio 0.002 45.9, 0.01 42.2: noisy, every one below 49.9); checked on the others without an IMU:
    stray-office-a @60 Hz 9.61 -> 9.85 (0.002: 9.58, 0.01: 9.87), @10 Hz 11.74 -> 11.56, 7scenes-200 6.15 and
    7scenes-50 0.86 unchanged. Keeping all of the tracking's odometry edges instead (``keep_odometry``): corridor
    39.2, stray-office-a 10.4 / 12.9, 7scenes-200 6.17. ``hold_sigma_m`` 1 / 3 / 10 cm: corridor 30.0 / 30.7 / 28.3,
    stray-office-a @60 Hz 9.85 / 9.52 / -, @10 Hz 11.56 / 11.73 / -: the removal does the work.

    7scenes-200: refined from the ground truth's own keyframe poses the graph ends where it ends from ours (kf ATE
    6.00 cm both): its error is where the depth's pairs agree, not a local minimum of the tracking. Denser pair
    clouds (the 2 cm map points) bring both to 5.3 (6000 source points: 4.9), and the whole run 6.15 -> 5.5 / 5.1,
    but stray-office-a without IMU 9.6 -> 9.9, @10 Hz 11.7 -> 13.3 and the corridor 50 -> 82: not kept."""

    when: str = "without-imu"
    rounds: int = 2
    radius_m: float = 1.5
    max_angle_deg: float = 50.0
    max_neighbours: int = 8
    min_fitness: float = 0.5
    max_correction_m: float = 0.15
    max_correction_deg: float = 8.0
    cauchy_k: float = 1000.0
    max_correspondence_m: float = 0.1
    information_scale: float = 0.01
    max_source_points: int = 1500
    fallback_sigma_m: float = 0.01
    fallback_sigma_rad: float = 0.01
    keep_odometry: bool = False
    hold_ratio: float = 0.005
    hold_sigma_m: float = 0.01


@dataclass(frozen=True)
class PairEdge:
    """T_i_j (4, 4) of keyframe j in keyframe i's camera frame and its information (6, 6), rotation first."""

    i: int
    j: int
    T_i_j: NDArray[np.float64]
    information: NDArray[np.float64]


def overlapping_pairs(poses: NDArray[np.float64], config: RefineConfig) -> list[tuple[int, int]]:
    """(i, j), i < j: keyframes j among the ``max_neighbours`` nearest of i (by camera centre) within ``radius_m``,
    viewing within ``max_angle_deg``; consecutive keyframes always."""
    c = config
    centres = poses[:, :3, 3]
    views = poses[:, :3, 2]
    pairs = {(k, k + 1) for k in range(len(poses) - 1)}
    for i in range(len(poses)):
        dist = np.linalg.norm(centres - centres[i], axis=1)
        angle = np.degrees(np.arccos(np.clip(views @ views[i], -1.0, 1.0)))
        near = np.flatnonzero((dist <= c.radius_m) & (angle <= c.max_angle_deg) & (np.arange(len(poses)) != i))
        for j in near[np.argsort(dist[near], kind="stable")][: c.max_neighbours]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def pair_edge(registration: Registration, targets: Sequence[Prepared], sources: Sequence[Prepared],
              poses: NDArray[np.float64], i: int, j: int, config: RefineConfig) -> PairEdge | None:
    """GICP of keyframe j's points onto keyframe i's from their relative pose; None when it does not hold (too
    little overlap, a correction past the bounds, no Hessian)."""
    c = config
    T_init = se3_inverse(poses[i]) @ poses[j]
    res = registration.align(targets[i], sources[j], T_init, max_correspondence_m=c.max_correspondence_m)
    if res.hessian is None or res.cost is None or res.inliers <= 6 or not is_rigid(res.T_target_source):
        return None
    delta = se3_inverse(T_init) @ res.T_target_source
    if (res.fitness < c.min_fitness or np.linalg.norm(delta[:3, 3]) > c.max_correction_m
            or np.degrees(rotation_angle(delta[:3, :3])) > c.max_correction_deg):
        return None
    # the a-posteriori variance factor: the Hessian assumes unit-weight residuals (3 per matched point)
    variance = max(2.0 * res.cost / (3.0 * res.inliers), 1e-9)
    info = c.information_scale * 0.5 * (res.hessian + res.hessian.T) / variance
    return PairEdge(i, j, orthonormalized(res.T_target_source), info)


def optimize_pairs(poses: NDArray[np.float64], edges: Sequence[PairEdge], *, cauchy_k: float,
                   iterations: int = 30) -> NDArray[np.float64]:
    """The keyframe poses (K, 4, 4) T_world_camera after a GTSAM pose graph of ``edges`` (Cauchy kernel, the
    first keyframe fixed)."""
    factors = [(e.i, e.j, e.T_i_j, cauchy(gaussian_from_information(e.information), cauchy_k)) for e in edges]
    return np.stack([orthonormalized(T) for T in solve_between(poses, factors, iterations=iterations)])


def weak_translation_directions(information: NDArray[np.float64], ratio: float) -> NDArray[np.float64]:
    """(3, k) unit translation directions (camera axes) along which the translation block of ``information``
    (6, 6, rotation first) has an eigenvalue below ``ratio`` of its largest; (3, 0) for none or ``ratio`` 0."""
    if ratio <= 0:
        return np.zeros((3, 0))
    eigenvalues, vectors = np.linalg.eigh(0.5 * (information[3:, 3:] + information[3:, 3:].T))
    return vectors[:, eigenvalues < ratio * eigenvalues[-1]]


def hold_free_directions(edges: Sequence[PairEdge], tracked: NDArray[np.float64],
                         config: RefineConfig) -> list[PairEdge]:
    """The pair edges with nothing left along the translation directions each leaves free
    (:func:`weak_translation_directions` at ``hold_ratio``), and for a consecutive pair (k, k + 1) with such
    directions one more edge: the tracking's step between them (``tracked`` (K, 4, 4) T_world_camera) at
    ``hold_sigma_m`` along those directions only. The tracking held the prediction there
    (:func:`lidarslam.depth3d.tracking.hold_degenerate`); left in, the pairs' weak pull along a corridor's axis
    undid that (3dscanner-corridor: ATE 37 cm without the refinement, 50 with it)."""
    out = []
    for e in edges:
        weak = weak_translation_directions(e.information, config.hold_ratio)
        if weak.shape[1] == 0:
            out.append(e)
            continue
        Q = np.eye(6)
        Q[3:, 3:] -= weak @ weak.T
        out.append(PairEdge(e.i, e.j, e.T_i_j, Q @ e.information @ Q + 1e-6 * np.eye(6)))
        if e.j == e.i + 1:
            held = np.full((6, 6), 0.0)
            held[3:, 3:] = weak @ weak.T / config.hold_sigma_m**2
            out.append(PairEdge(e.i, e.j, se3_inverse(tracked[e.i]) @ tracked[e.j], held + 1e-6 * np.eye(6)))
    return out


REFINE_WHEN = ("without-imu", "always", "never")


def should_refine(config: RefineConfig, *, had_imu: bool) -> bool:
    """Whether :meth:`Mapper3D.finish` refines: by ``config.when`` and whether the run had inertial samples."""
    return config.when == "always" or (config.when == "without-imu" and not had_imu)


def pair_clouds(keyframes: Sequence[Keyframe], registration: Registration,
                config: RefineConfig) -> tuple[list[Prepared], list[Prepared]]:
    """(targets, sources): each keyframe's tracking points in its own camera frame, prepared once as a target and,
    thinned to at most ``max_source_points``, as a source."""
    targets = [registration.prepare(kf.points, as_target=True) for kf in keyframes]
    step = [max(1, int(np.ceil(len(kf.points) / max(config.max_source_points, 1)))) for kf in keyframes]
    sources = [registration.prepare(kf.points[::k], as_target=False) for kf, k in zip(keyframes, step, strict=True)]
    return targets, sources


def refine_keyframes(keyframes: Sequence[Keyframe], registration: Registration,
                     config: RefineConfig) -> tuple[NDArray[np.float64], int]:
    """(refined T_world_camera (K, 4, 4) of the keyframes, edges in the last round); the keyframes are not
    changed. Fewer than 3 keyframes, or no edge, leave the poses as they are."""
    poses = np.stack([kf.T_world_camera for kf in keyframes])
    if config.rounds <= 0 or len(keyframes) < 3:
        return poses, 0
    targets, sources = pair_clouds(keyframes, registration, config)
    count = 0
    tracked = poses.copy()
    for _ in range(config.rounds):
        pairs = overlapping_pairs(poses, config)
        edges = [e for i, j in pairs if (e := pair_edge(registration, targets, sources, poses, i, j, config))]
        count = len(edges)
        if not edges:
            break
        held = {(e.i, e.j) for e in edges}
        edges = hold_free_directions(edges, tracked, config)  # along a corridor's axis the tracking's steps hold
        weak = np.diag([1.0 / config.fallback_sigma_rad**2] * 3 + [1.0 / config.fallback_sigma_m**2] * 3)
        odometry = tracked if config.keep_odometry else poses  # the tracking's steps, or the current ones
        edges += [PairEdge(k, k + 1, se3_inverse(odometry[k]) @ odometry[k + 1], weak)  # keep the graph connected
                  for k in range(len(poses) - 1) if config.keep_odometry or (k, k + 1) not in held]
        poses = optimize_pairs(poses, edges, cauchy_k=config.cauchy_k)
    return poses, count
