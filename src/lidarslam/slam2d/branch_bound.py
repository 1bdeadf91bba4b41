"""Wide-window correlative matching of a scan against a submap by branch and bound.

After Hess, Kohler, Rapp & Andor, "Real-Time Loop Closure in 2D LIDAR SLAM" (ICRA 2016), section V:
the submap becomes a likelihood grid; precomputed grids hold, for each cell, the maximum over a
2^h x 2^h block, so the score of a node at height h bounds every translation beneath it. The search
runs level by level in numpy (every surviving node of a level scored at once) with the minimum score,
raised by a greedy first descent, as the bound that prunes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from lidarslam.geometry import SE2
from lidarslam.slam2d._search_kernels import node_scores

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SearchResult:
    """Best pose of the query points in the submap frame, its score in [0, 1], and the best rival far from it."""

    T_map_query: SE2
    score: float
    rival_score: float
    nodes_scored: int
    # The best-scoring leaves far from the best pose, best first (only when the search is asked for them).
    rivals: tuple[tuple[SE2, float], ...] = ()


class LikelihoodGrid:
    """A Gaussian likelihood field of submap points (N, 2) with branch-and-bound precomputation grids."""

    def __init__(self, points: FloatArray, resolution_m: float, sigma_m: float, levels: int = 7) -> None:
        self.resolution = float(resolution_m)
        margin = 4.0 * sigma_m + resolution_m
        # The low side is padded by 2^levels zero cells so that every precomputed block that starts at a
        # clipped index 0 is all padding; one zero row/column at the high side catches the rest.
        lo = points.min(axis=0) - margin - (1 << levels) * self.resolution
        hi = points.max(axis=0) + margin
        self.origin = lo
        shape = np.ceil((hi - lo) / self.resolution).astype(int) + 1
        occ = np.zeros((int(shape[0]) + 1, int(shape[1]) + 1), dtype=bool)
        cells = np.floor((points - lo) / self.resolution).astype(int)
        occ[cells[:, 0], cells[:, 1]] = True
        dist = ndimage.distance_transform_edt(~occ) * self.resolution
        base = np.exp(-0.5 * (dist / sigma_m) ** 2).astype(np.float32)
        base[-1, :] = 0.0
        base[:, -1] = 0.0
        self.grids: list[NDArray[np.float32]] = [base]
        for h in range(1, levels + 1):
            prev = self.grids[-1]
            half = 1 << (h - 1)
            g = prev.copy()
            g[:-half, :] = np.maximum(g[:-half, :], prev[half:, :])
            g2 = g.copy()
            g2[:, :-half] = np.maximum(g2[:, :-half], g[:, half:])
            self.grids.append(g2)

    @property
    def levels(self) -> int:
        return len(self.grids) - 1

    def _score(
        self, level: int, cells: NDArray[np.int32], rot: NDArray[np.int64], off: NDArray[np.int64]
    ) -> FloatArray:
        """Mean grid value of rotation ``rot[k]``'s points shifted by ``off[k]`` (K nodes), cells (R, N, 2).

        Indices outside the grid are clipped onto its zero padding, so they score zero.
        """
        out = np.empty(rot.shape[0])
        node_scores(self.grids[level], cells, rot, off, out)
        return out

    def score(self, points: FloatArray, pose: SE2) -> float:
        """Mean likelihood in [0, 1] of ``points`` (N, 2, query frame) placed at ``pose`` (0 outside the grid)."""
        if points.shape[0] == 0:
            return 0.0
        world = pose.apply(points)
        cells = np.floor((world - self.origin) / self.resolution).astype(np.int64)
        base = self.grids[0]
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < base.shape[0]) & (cells[:, 1] >= 0) & (cells[:, 1] < base.shape[1])
        values = np.zeros(points.shape[0])
        values[inside] = base[cells[inside, 0], cells[inside, 1]]
        return float(values.mean())

    def score_smooth(self, points: FloatArray, pose: SE2) -> float:
        """As :meth:`score`, the grid interpolated bilinearly between cell centres (smooth in the pose)."""
        if points.shape[0] == 0:
            return 0.0
        u = (pose.apply(points) - self.origin) / self.resolution - 0.5
        return float(np.mean(self._bilinear(u[:, 0], u[:, 1])))

    def score_smooth_near(
        self, points: FloatArray, pose: SE2, offsets_m: FloatArray, dthetas_rad: FloatArray
    ) -> FloatArray:
        """:meth:`score_smooth` of ``points`` (N, 2, query frame) at every pose ``pose`` shifted by ``offsets_m``
        (K, 2, map frame) and turned by ``dthetas_rad`` (R,): (R, K) mean likelihoods."""
        out = np.empty((dthetas_rad.size, offsets_m.shape[0]))
        chunk = max(1, 2_000_000 // max(points.shape[0], 1))
        for r, dtheta in enumerate(dthetas_rad):
            turned = SE2(pose.x, pose.y, pose.theta + float(dtheta)).apply(points)
            for a in range(0, offsets_m.shape[0], chunk):
                b = min(a + chunk, offsets_m.shape[0])
                ux = (turned[None, :, 0] + offsets_m[a:b, None, 0] - self.origin[0]) / self.resolution - 0.5
                uy = (turned[None, :, 1] + offsets_m[a:b, None, 1] - self.origin[1]) / self.resolution - 0.5
                out[r, a:b] = self._bilinear(ux, uy).mean(axis=1)
        return out

    def _bilinear(self, ux: FloatArray, uy: FloatArray) -> FloatArray:
        """The base grid interpolated at continuous cell coordinates ``ux``, ``uy`` (any one shape; cell centres at
        integers), clamped onto the grid."""
        base = self.grids[0]
        ix = np.clip(np.floor(ux).astype(np.int64), 0, base.shape[0] - 2)
        iy = np.clip(np.floor(uy).astype(np.int64), 0, base.shape[1] - 2)
        fx, fy = np.clip(ux - ix, 0.0, 1.0), np.clip(uy - iy, 0.0, 1.0)
        lower = base[ix, iy] * (1.0 - fy) + base[ix, iy + 1] * fy
        upper = base[ix + 1, iy] * (1.0 - fy) + base[ix + 1, iy + 1] * fy
        return np.asarray(lower * (1.0 - fx) + upper * fx, dtype=np.float64)

    def search(
        self,
        points: FloatArray,
        initial: SE2,
        window_m: float,
        window_rad: float,
        *,
        min_score: float,
        angular_step_rad: float | None = None,
        rival_distance_m: float = 0.4,
        max_nodes: int = 20_000,
        rivals: int = 0,
        exact: bool = False,
    ) -> SearchResult | None:
        """Best pose of ``points`` (N, 2, query frame) within ``initial`` ± window, or None below ``min_score``;
        with ``rivals`` > 0 the result lists that many of the best leaves farther than ``rival_distance_m``.
        A level holding more than ``max_nodes`` nodes keeps only its best ``max_nodes``, which may drop the best
        pose's branch (mit-csail: a query scoring 0.96 at its true pose, found at 0.73 16 m off); ``exact``
        searches those later instead (see :meth:`_search_exact`)."""
        if points.shape[0] == 0:
            return None
        ranges = np.hypot(points[:, 0], points[:, 1])
        far = float(np.percentile(ranges, 90)) if ranges.size else 1.0
        step = angular_step_rad or max(math.acos(max(1.0 - self.resolution**2 / (2.0 * far**2), -1.0)), 0.0087)
        n_rot = math.ceil(window_rad / step)
        thetas = initial.theta + step * np.arange(-n_rot, n_rot + 1)
        c, s = np.cos(thetas), np.sin(thetas)
        rx = c[:, None] * points[None, :, 0] - s[:, None] * points[None, :, 1]
        ry = s[:, None] * points[None, :, 0] + c[:, None] * points[None, :, 1]
        cells = np.stack(
            (
                np.floor((rx + initial.x - self.origin[0]) / self.resolution),
                np.floor((ry + initial.y - self.origin[1]) / self.resolution),
            ),
            axis=-1,
        ).astype(np.int32)  # half the memory traffic of int64 in the scoring gathers
        w = math.ceil(window_m / self.resolution)
        top = min(self.levels, max(0, math.ceil(math.log2(2 * w + 1))))
        size = 1 << top
        starts = np.arange(-w, w + 1, size)
        gx, gy = np.meshgrid(starts, starts, indexing="ij")
        rot = np.repeat(np.arange(thetas.size), gx.size)
        off = np.tile(np.column_stack((gx.ravel(), gy.ravel())), (thetas.size, 1))
        nodes = 0
        lower = min_score
        # Greedy first descent from the best top node raises the bound before the breadth-first sweep.
        bounds = self._score(top, cells, rot, off)
        nodes += bounds.size
        best_top = int(np.argmax(bounds))
        g_rot, g_off = rot[best_top : best_top + 1], off[best_top : best_top + 1]
        greedy = float(bounds[best_top])
        for level in range(top - 1, -1, -1):
            g_rot, g_off = _children(g_rot, g_off, level, w)
            sc = self._score(level, cells, g_rot, g_off)
            nodes += sc.size
            k = int(np.argmax(sc))
            g_rot, g_off = g_rot[k : k + 1], g_off[k : k + 1]
            greedy = float(sc[k])
        lower = max(lower, 0.9 * greedy)
        if exact:
            return self._search_exact(initial, thetas, cells, step, far, top, w, rot, off, bounds, lower, nodes,
                                      min_score=min_score, rival_distance_m=rival_distance_m, chunk=max_nodes,
                                      rivals=rivals)  # fmt: skip
        keep = bounds >= lower
        rot, off, bounds = rot[keep], off[keep], bounds[keep]
        for level in range(top - 1, -1, -1):
            if rot.size == 0:
                break
            rot, off = _children(rot, off, level, w)
            bounds = self._score(level, cells, rot, off)
            nodes += bounds.size
            keep = bounds >= lower
            rot, off, bounds = rot[keep], off[keep], bounds[keep]
            if rot.size > max_nodes:
                order = np.argsort(-bounds, kind="stable")[:max_nodes]
                rot, off, bounds = rot[order], off[order], bounds[order]
        return self._leaves(initial, thetas, step, far, rot, off, bounds, nodes, min_score, rival_distance_m, rivals)

    def _leaves(
        self, initial: SE2, thetas: FloatArray, step: float, far: float, rot: NDArray[np.int64], off: NDArray[np.int64],
        bounds: FloatArray, nodes: int, min_score: float, rival_distance_m: float, rivals: int,
    ) -> SearchResult | None:  # fmt: skip
        """The result from the surviving leaves: the best, and the leaves far from it."""
        if rot.size == 0:
            return None
        k = int(np.argmax(bounds))
        best = float(bounds[k])
        if best < min_score:
            return None
        dx = (off[:, 0] - off[k, 0]) * self.resolution
        dy = (off[:, 1] - off[k, 1]) * self.resolution
        dth = np.angle(np.exp(1j * (rot - rot[k]) * step))  # wrapped: a window of a full turn meets itself at ±pi
        far_away = np.hypot(dx, dy) + far * np.abs(dth) > rival_distance_m
        return self._result(initial, thetas[rot], off, bounds, far_away, nodes, rivals)

    def _search_exact(
        self, initial: SE2, thetas: FloatArray, cells: NDArray[np.int32], step: float, far: float, top: int, w: int,
        rot: NDArray[np.int64], off: NDArray[np.int64], bounds: FloatArray, lower: float, nodes: int, *,
        min_score: float, rival_distance_m: float, chunk: int, rivals: int,
    ) -> SearchResult | None:  # fmt: skip
        """The sweep without a cap on the nodes kept: where a level holds more than ``chunk`` nodes, the best
        ``chunk`` of them are taken down to the leaves first and the rest put back for later; every leaf found
        raises the bound to 0.9 of the best one so far (the rivals' share, see ``search``). No node that could
        hold the best pose, or a leaf scoring 0.9 of it, is dropped."""
        pending = [(top, rot, off, bounds)]
        leaves: list[tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]] = []
        while pending:
            level, rot, off, bounds = pending.pop()
            keep = bounds >= lower
            rot, off, bounds = rot[keep], off[keep], bounds[keep]
            if rot.size == 0:
                continue
            if level == 0:
                leaves.append((rot, off, bounds))
                lower = max(lower, 0.9 * float(bounds.max()))
                continue
            if rot.size > chunk:
                order = np.argsort(-bounds, kind="stable")
                rest, order = order[chunk:], order[:chunk]
                pending.append((level, rot[rest], off[rest], bounds[rest]))
                rot, off, bounds = rot[order], off[order], bounds[order]
            rot, off = _children(rot, off, level - 1, w)
            bounds = self._score(level - 1, cells, rot, off)
            nodes += bounds.size
            pending.append((level - 1, rot, off, bounds))
        if not leaves:
            return None
        rot, off, bounds = (np.concatenate(parts) for parts in zip(*leaves, strict=True))
        keep = bounds >= lower
        rot, off, bounds = rot[keep], off[keep], bounds[keep]
        return self._leaves(initial, thetas, step, far, rot, off, bounds, nodes, min_score, rival_distance_m, rivals)

    def _result(
        self,
        initial: SE2,
        theta: FloatArray,
        off: NDArray[np.int64],
        bounds: FloatArray,
        far_away: NDArray[np.bool_],
        nodes: int,
        rivals: int,
    ) -> SearchResult:
        """The best leaf, the best score far from it, and the ``rivals`` best leaves far from it."""
        k = int(np.argmax(bounds))

        def pose(i: int) -> SE2:
            return SE2(
                initial.x + off[i, 0] * self.resolution, initial.y + off[i, 1] * self.resolution, float(theta[i])
            )

        rival = float(bounds[far_away].max()) if np.any(far_away) else 0.0
        distant = np.flatnonzero(far_away)
        listed = distant[np.argsort(-bounds[distant], kind="stable")[:rivals]] if rivals > 0 else distant[:0]
        listing = tuple((pose(int(i)), float(bounds[i])) for i in listed)
        return SearchResult(pose(k), float(bounds[k]), rival, nodes, listing)  # fmt: skip


def _children(
    rot: NDArray[np.int64], off: NDArray[np.int64], level: int, w: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The four children (at ``level``) of each node one level up, clipped to the window [-w, w]."""
    half = 1 << level
    steps = np.array([[0, 0], [half, 0], [0, half], [half, half]], dtype=np.int64)
    child_off = (off[:, None, :] + steps[None, :, :]).reshape(-1, 2)
    child_rot = np.repeat(rot, 4)
    inside = (child_off[:, 0] <= w) & (child_off[:, 1] <= w)
    return child_rot[inside], child_off[inside]
