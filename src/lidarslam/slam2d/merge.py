"""Two maps of one place made separately, joined into one: ``merge_maps(a, b) -> MergedMap``.

Each keyframe of ``b``, in order, is localized in ``a``'s map (:class:`lidarslam.slam2d.localize.Localizer`, no
initial pose; ``b``'s own keyframe poses serve as its odometry, so a fix is tracked on from keyframe to
keyframe). Every localized keyframe says where ``b``'s frame lies in ``a``'s; the transform most of them agree
on (within ``agree_m`` / ``agree_rad``) places ``b``, and too few agreeing keyframes refuse the merge: the maps
do not overlap, or not recognisably. The merged graph holds both maps' keyframes and edges (taken at their saved
poses, as :meth:`lidarslam.slam2d.pipeline.Slam2D.continuing` does), and an edge from each agreeing keyframe of
``b`` to the nearest keyframe of ``a`` by its fit there (kind "merge", under a Huber kernel); one optimisation,
after which any merge edge the graph disagrees with (chi² beyond ``max_chi2``) is dropped, worst first. The
result is ``a``'s frame; ``a``'s config.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.slam2d.graph import Edge, PoseGraph, information_from_covariance
from lidarslam.slam2d.localize import LocalizeConfig, Localizer
from lidarslam.slam2d.mapfile import MapKeyframe, SavedMap2D

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MergeConfig:
    """How ``b`` is placed in ``a`` and held there."""

    min_agreeing: int = 5  # localized keyframes of b that agree on its place in a, at least
    # placing b: every n-th of its keyframes goes to the localizer; every one, since the localizer joins consecutive
    # scans by registration while it searches (every 3rd: 1.2 m apart, the office test's overlap no longer placed)
    search_every: int = 1
    agree_m: float = 0.3
    agree_rad: float = math.radians(3.0)
    sigma_floor_xy_m: float = 0.02
    sigma_floor_theta_rad: float = 0.005
    huber_k: float = 1.345
    max_chi2: float = 16.0
    localize: LocalizeConfig | None = None


@dataclass(frozen=True)
class MergedMap:
    """The merged map (``a``'s frame), where ``b`` went, and what held it there."""

    saved: SavedMap2D
    T_a_b: SE2  # b's frame in a's, before the joint optimisation
    keyframes_a: int
    keyframes_b: int
    localized: int  # keyframes of b localized in a (global search and tracking) until enough agreed on T_a_b
    agreeing: int  # keyframes of b that fit a's map where T_a_b (corrected on the way) puts them
    merge_edges: int  # edges a -> b kept after the optimisation
    merge_edges_dropped: int


def merge_maps(a: SavedMap2D, b: SavedMap2D, config: MergeConfig | None = None) -> MergedMap:
    """Join ``b`` into ``a`` (see the module docstring); a SlamError when they cannot be joined."""
    cfg = config or MergeConfig()
    localizer = Localizer.in_map(a, cfg.localize)
    found = _place(localizer, b, cfg)
    if found is None:
        raise SlamError(f"the maps do not overlap: {cfg.min_agreeing} keyframes of the second map (of "
                        f"{len(b.keyframes)}) could not be localized in the first at one place")  # fmt: skip
    T_a_b, localized = found
    fixes = _fit_keyframes(localizer, b, T_a_b, cfg)
    agreeing = sorted(fixes)
    if len(agreeing) < cfg.min_agreeing:
        raise SlamError(f"the maps do not overlap enough: {len(agreeing)} keyframes of the second map fit the "
                        f"first where it was placed ({cfg.min_agreeing} needed)")  # fmt: skip
    graph = PoseGraph()
    n = len(a.keyframes)
    a_poses = a.keyframe_poses()
    b_poses = [T_a_b @ p for p in b.keyframe_poses()]
    for pose in [*a_poses, *b_poses]:
        graph.add_node(pose)
    for offset, saved, poses in ((0, a, a_poses), (n, b, b_poses)):
        for e in saved.edges:
            graph.add_edge(Edge(e.i + offset, e.j + offset, poses[e.i].between(poses[e.j]), e.information, e.kind,
                                e.robust_k))  # fmt: skip
    centres = np.array([(p.x, p.y) for p in a_poses])
    merge_edges = []
    for k in agreeing:
        pose, covariance = fixes[k]
        near = int(np.argmin(np.hypot(centres[:, 0] - pose.x, centres[:, 1] - pose.y)))
        R = np.eye(3)
        R[:2, :2] = a_poses[near].rotation.T
        info = information_from_covariance(R @ covariance @ R.T, cfg.sigma_floor_xy_m, cfg.sigma_floor_theta_rad)
        merge_edges.append(Edge(near, n + k, a_poses[near].between(pose), info, "merge", cfg.huber_k))
    for e in merge_edges:
        graph.add_edge(e)
    graph.optimize()
    dropped = 0
    while True:
        live = [e for e in graph.edges if e.kind == "merge"]
        worst = max(live, key=graph.chi2)
        if graph.chi2(worst) <= cfg.max_chi2 or len(live) <= cfg.min_agreeing:
            break
        graph.remove_edge(worst)
        dropped += 1
        graph.optimize()
    keyframes = tuple(
        MapKeyframe(kf.scan_index, kf.stamp, pose, kf.points, kf.normals, kf.full_points, kf.laser_origin)
        for kf, pose in zip([*a.keyframes, *b.keyframes], graph.poses, strict=True)
    )
    merged = SavedMap2D(a.config, keyframes, tuple(graph.edges))
    return MergedMap(merged, T_a_b, n, len(b.keyframes), localized, len(agreeing), len(merge_edges) - dropped,
                     dropped)  # fmt: skip


def _place(localizer: Localizer, b: SavedMap2D, cfg: MergeConfig) -> tuple[SE2, int] | None:
    """Where b's frame lies in a's: b's keyframes localized in order (its keyframe poses as the odometry) until
    ``min_agreeing`` fixes agree; (the median of those placements, keyframes localized), or None."""
    votes: list[SE2] = []
    for kf in b.keyframes[:: cfg.search_every]:
        pose = localizer.localize(kf.full_points, kf.pose).fixed
        if pose is None:
            continue
        votes.append(pose @ kf.pose.inverse())
        agree = [T for T in votes if _close(votes[-1], T, cfg)]
        if len(agree) >= cfg.min_agreeing:
            x, y = float(np.median([T.x for T in agree])), float(np.median([T.y for T in agree]))
            theta = math.atan2(float(np.median([math.sin(T.theta) for T in agree])),
                               float(np.median([math.cos(T.theta) for T in agree])))  # fmt: skip
            return SE2(x, y, theta), len(votes)
    return None


def _fit_keyframes(
    localizer: Localizer, b: SavedMap2D, T_a_b: SE2, cfg: MergeConfig
) -> dict[int, tuple[SE2, FloatArray]]:
    """{keyframe of b: (its pose in a, the fit's covariance)} for each keyframe of b that fits a's map from where
    the placement puts it, the placement corrected by each fit on the way (b drifts against a away from where it
    was placed)."""
    fixes: dict[int, tuple[SE2, FloatArray]] = {}
    for order in (range(len(b.keyframes)), range(len(b.keyframes) - 1, -1, -1)):
        T = T_a_b
        for k in order:
            kf = b.keyframes[k]
            fit = localizer.fit(kf.full_points, T @ kf.pose)
            if fit is None or fit[3] or not _close(T @ kf.pose, fit[0], cfg):
                continue
            T = fit[0] @ kf.pose.inverse()
            fixes.setdefault(k, (fit[0], np.asarray(fit[2], dtype=np.float64)))
    return fixes


def _close(T: SE2, other: SE2, cfg: MergeConfig) -> bool:
    d = T.between(other)
    return d.translation_norm <= cfg.agree_m and abs(d.theta) <= cfg.agree_rad
