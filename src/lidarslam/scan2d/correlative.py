"""Real-time correlative scan matching (CSM).

Olson, "Real-Time Correlative Scan Matching", ICRA 2009.

The reference is rasterised once into a likelihood field
(:mod:`lidarslam.scan2d.likelihood_field`), densified along its scan-order segments so that
sparse far returns do not leave holes in a wall. A pose (x, y, theta) scores the sum of the
field's log-likelihoods under the transformed current points.

The search is exhaustive over a window around the initial guess, made fast by Olson's
multi-resolution trick: a max-pooled table whose cell ``c`` is the maximum of the fine table
over the ``w x w`` fine cells from ``c`` bounds the score of every translation in a ``w``-wide
block from above. All rotations are scored at once on the widest level that fits the window
(4 cells, then 16, 64, ... for loop-closure windows); blocks are then split best bound first
(branch and bound) down to single fine poses, so the answer is the exact maximum over the
fine grid of the window. A parabolic fit through the neighbouring fine scores refines each
axis below one cell, then a few Gauss-Newton steps on the bilinearly interpolated likelihood
(as in Hector SLAM, and as Cartographer polishes its correlative search) finish the pose,
confined to one cell and one rotation step of the search's answer.

The covariance follows Olson: the score distribution ``p ∝ exp(score)`` over the 5 x 5 x 5
fine poses around the maximum gives a mean and covariance, plus the grid's own quantisation.
The principal axes of the score's curvature at the peak are then probed 10 cm out: when the
score barely drops along one of them compared with the others (a corridor's axis), the match
is flagged ``degenerate`` and the covariance gets the variance of a uniform spread over the
window along that direction.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import ConfigError, MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d._peak import parabola_peak, peak_axes, weighted_covariance
from lidarslam.scan2d._pointops import check_points, rotate
from lidarslam.scan2d.likelihood_field import LikelihoodField, densify_polyline, thin_to_cells
from lidarslam.scan2d.result import MatchResult


@dataclass(frozen=True)
class CorrelativeConfig:
    """CSM settings (metres, radians)."""

    #: fine table cell, metres
    resolution_m: float = 0.03
    #: a reference too large for this many fine cells gets proportionally larger cells (and blur)
    max_table_cells: int = 4_000_000
    #: standard deviation of the likelihood blur around each reference point, metres
    sigma_m: float = 0.04
    #: beyond this many sigmas a point is an outlier and costs a constant
    floor_sigmas: float = 3.0
    #: a coarse block spans this many fine cells per axis
    coarse_factor: int = 4
    #: each further level (used when the window is wider than a block) is this many times wider
    level_factor: int = 4
    max_levels: int = 5
    #: half-widths of the default search window around the initial guess
    window_xy_m: float = 0.25
    window_theta_rad: float = math.radians(7.0)
    #: rotation step; None picks Olson's rule: a current point at the ``reach_percentile`` range
    #: moves one fine cell per step (the parabolic refinement recovers the rest)
    angular_step_rad: float | None = None
    reach_percentile: float = 75.0
    max_angular_step_rad: float = math.radians(0.5)
    min_angular_step_rad: float = math.radians(0.05)
    #: Newton iterations on the bicubic likelihood after the search (0: parabolic fit only)
    refine_iterations: int = 4
    #: search with one current point per fine cell (points sharing a cell score alike)
    thin_to_cells: bool = True
    #: fill reference segments between scan-order neighbours closer than this, metres
    max_segment_m: float = 0.5
    #: a current point within this of the reference after alignment counts as matched (residuals)
    inlier_distance_m: float = 0.1
    #: probe the score this far from the peak along each principal axis (rotation as an arc at the
    #: points' rms range), metres; degenerate when the smallest drop is below ``degenerate_flatness``
    #: of the largest (a corridor's axis barely changes the score)
    flatness_probe_m: float = 0.1
    degenerate_flatness: float = 0.05
    #: cap on the gathered table lookups per vectorised batch (memory)
    max_batch_lookups: int = 2_000_000

    def __post_init__(self) -> None:
        if self.resolution_m <= 0.0 or self.sigma_m <= 0.0:
            raise ConfigError(
                f"CorrelativeConfig needs positive resolution_m and sigma_m, got {self.resolution_m}, {self.sigma_m}"
            )
        if self.coarse_factor < 1:
            raise ConfigError(f"CorrelativeConfig.coarse_factor must be >= 1, got {self.coarse_factor}")
        if self.window_xy_m < 0.0 or self.window_theta_rad < 0.0:
            raise ConfigError("CorrelativeConfig search windows must be >= 0")
        if not 0.0 < self.min_angular_step_rad <= self.max_angular_step_rad:
            raise ConfigError("CorrelativeConfig needs 0 < min_angular_step_rad <= max_angular_step_rad")


@dataclass(frozen=True)
class _Peak:
    """The branch and bound's best fine pose, ``peak`` = (rotation, x cell, y cell) offsets from ``T0``, and what
    it was searched with: the search points ``cur`` (thinned) and ``full``, the rotations, the windows."""

    cur: NDArray[np.float64]
    full: NDArray[np.float64]
    T0: SE2
    thetas: NDArray[np.float64]
    dtheta: float
    peak: tuple[int, int, int]
    best_score: float
    blocks: int
    wxy: float
    wth: float
    expanded: int


class CorrelativeMatcher:
    """Olson's correlative matcher against one reference; the tables are built once.

    ref_pts: (N, 2) metres in the reference frame (a scan or a local submap).
    ordered: True when ``ref_pts`` are in scan order (segments are densified).
    Reuse one matcher for many current scans, or with a big window for loop-closure checks.
    """

    method = "csm"

    def __init__(self, ref_pts: ArrayLike, config: CorrelativeConfig | None = None, *, ordered: bool = True) -> None:
        self.config = cfg = config or CorrelativeConfig()
        self.ref = check_points(ref_pts, "csm reference", 3)
        # a reference spanning a large area (a big hall, 50 m returns) gets coarser cells rather
        # than a table that costs more to build than the search
        extent = np.ptp(self.ref, axis=0) + 2.0 * cfg.floor_sigmas * cfg.sigma_m
        cells = float(np.prod(extent / cfg.resolution_m))
        self.resolution_m = cfg.resolution_m * max(1.0, math.sqrt(cells / cfg.max_table_cells))
        sigma = cfg.sigma_m * self.resolution_m / cfg.resolution_m
        dense = densify_polyline(self.ref, self.resolution_m, cfg.max_segment_m) if ordered else self.ref
        self.field = LikelihoodField(dense, self.resolution_m, sigma, cfg.floor_sigmas)
        self.field.table(cfg.coarse_factor)
        self._tree: cKDTree | None = None

    def match(
        self,
        cur_pts: ArrayLike,
        initial: SE2 | None = None,
        *,
        window_xy_m: float | None = None,
        window_theta_rad: float | None = None,
    ) -> MatchResult:
        """Best ``T_ref_cur`` for ``cur_pts`` (M, 2) within the window around ``initial``.

        window_xy_m: half-width of the translation window per axis, metres; window_theta_rad:
        half-width of the rotation window, radians (defaults from the config).
        """
        found = self._search(cur_pts, initial, window_xy_m, window_theta_rad)
        return self._finish(found)

    def best_pose(
        self,
        cur_pts: ArrayLike,
        initial: SE2 | None = None,
        *,
        window_xy_m: float | None = None,
        window_theta_rad: float | None = None,
    ) -> tuple[SE2, float]:
        """:meth:`match`'s ``T_ref_cur`` and ``score`` alone, without its covariance, degeneracy test and
        inlier sets (for a caller that only takes the pose as a guess)."""
        found = self._search(cur_pts, initial, window_xy_m, window_theta_rad)
        T, _, _, _ = self._peak_pose(found)
        return T, self._likelihood_score(found.cur, T)

    def _search(
        self, cur_pts: ArrayLike, initial: SE2 | None, window_xy_m: float | None, window_theta_rad: float | None
    ) -> _Peak:
        """The branch and bound of :meth:`match`: the best fine pose of the window and what it was found with."""
        cfg = self.config
        full = check_points(cur_pts, "csm current", 3)
        cur = thin_to_cells(full, self.resolution_m) if cfg.thin_to_cells else full
        T0 = initial or SE2.identity()
        wxy = cfg.window_xy_m if window_xy_m is None else float(window_xy_m)
        wth = cfg.window_theta_rad if window_theta_rad is None else float(window_theta_rad)
        if not (math.isfinite(wxy) and math.isfinite(wth) and wxy >= 0.0 and wth >= 0.0):
            raise MatchError(f"csm search window must be finite and >= 0, got xy {wxy} m, theta {wth} rad")
        res = self.resolution_m
        dtheta = self._angular_step(cur)
        n_theta = math.ceil(wth / dtheta - 1e-9)
        thetas = np.asarray(T0.theta + dtheta * np.arange(-n_theta, n_theta + 1), dtype=np.float64)
        n_xy = math.ceil(wxy / res - 1e-9)
        t0 = T0.translation
        ix, iy = self.field.cells(cur, thetas, t0)
        m = cur.shape[0]

        # the top level bounds every (rotation, block of fine translations) from above
        widths = self._widths(2 * n_xy + 1)
        top = widths[-1]
        starts = -n_xy + top * np.arange(math.ceil((2 * n_xy + 1) / top))
        chunk = max(1, cfg.max_batch_lookups // (m * starts.size**2))
        table = self.field.table(top)
        bounds = np.concatenate(
            [
                self.field.scores(table, ix[i : i + chunk], iy[i : i + chunk], starts, starts)
                for i in range(0, thetas.size, chunk)
            ]
        )
        peak, best_score, expanded = self._branch_and_bound(bounds, starts, widths, ix, iy, n_xy)
        return _Peak(cur, full, T0, thetas, dtheta, peak, best_score, int(bounds.size), wxy, wth, expanded)

    def _widths(self, span: int) -> list[int]:
        """Block widths in fine cells, finest first: 1, k, k·f, ... while a block fits in the window."""
        cfg = self.config
        widths = [1]
        w = cfg.coarse_factor
        while w > widths[-1] and w <= span and len(widths) <= cfg.max_levels:
            widths.append(w)
            w *= cfg.level_factor
        return widths

    def _branch_and_bound(
        self,
        bounds: NDArray[np.float64],
        starts: NDArray[np.int_],
        widths: list[int],
        ix: NDArray[np.intp],
        iy: NDArray[np.intp],
        n_xy: int,
    ) -> tuple[tuple[int, int, int], float, int]:
        """Best-first search from the top-level blocks down to single fine poses.

        A node is (level, rotation, first x offset, first y offset); its key is an upper bound of
        every fine pose inside it. The first fine pose popped therefore beats every bound left:
        it is the exact optimum over the window. Returns ((rotation, x, y) indices, score, expanded).
        """
        level = len(widths) - 1
        t_all, a_all, c_all = np.unravel_index(np.arange(bounds.size), bounds.shape)
        heap: list[tuple[float, int, int, int, int]] = list(
            zip(
                (-bounds.ravel()).tolist(),
                itertools.repeat(level),
                t_all.tolist(),
                starts[a_all].tolist(),
                starts[c_all].tolist(),
                strict=False,
            )
        )
        heapq.heapify(heap)
        expanded = 0
        while True:
            if heap[0][1] == 0:
                key, _, t, a0, c0 = heap[0]
                return (t, a0, c0), -key, expanded
            # expand the best nodes of one level together (one vectorised lookup, less Python)
            lvl = heap[0][1]
            batch = [heapq.heappop(heap)]
            while heap and len(batch) < 16 and heap[0][1] == lvl:
                batch.append(heapq.heappop(heap))
            expanded += len(batch)
            child = widths[lvl - 1]
            offsets = np.arange(0, widths[lvl], child)
            t_idx = np.array([node[2] for node in batch])
            off_a = np.array([node[3] for node in batch])[:, None] + offsets
            off_c = np.array([node[4] for node in batch])[:, None] + offsets
            scores = self.field.scores(self.field.table(child), ix[t_idx], iy[t_idx], off_a, off_c)
            # offsets past the window edge hold no pose
            scores[(off_a > n_xy)[:, :, None] | (off_c > n_xy)[:, None, :]] = -np.inf
            if lvl == 1:
                # fine poses score exactly: only the best of each block can be the answer
                b = np.arange(len(batch))
                ja, jc = np.divmod(scores.reshape(len(batch), -1).argmax(axis=1), offsets.size)
                child_level = 0
            else:
                b, ja, jc = np.nonzero(np.isfinite(scores))
                child_level = lvl - 1
            nodes = zip(
                (-scores[b, ja, jc]).tolist(),
                itertools.repeat(child_level),
                t_idx[b].tolist(),
                off_a[b, ja].tolist(),
                off_c[b, jc].tolist(),
                strict=False,
            )
            for node in nodes:
                heapq.heappush(heap, node)

    def _refine(self, cur: NDArray[np.float64], T: SE2, dtheta: float) -> tuple[SE2, int]:
        """Newton steps on the bicubically interpolated log-likelihood, from the grid's peak.

        Near a wall L = -d²/2σ², whose Hessian is ``∇L ∇Lᵀ / (-2 L)``: that makes a Gauss-Newton
        Hessian from first derivatives only. A step is kept only if it raises the interpolated
        sum, and the pose may move at most one cell / one rotation step from the search's answer,
        so the refinement polishes it without leaving its basin (as Cartographer refines its
        correlative search on a bicubic grid).
        """
        cfg = self.config
        start = T
        floor = self.field.floor
        best = float(self.field.interpolate(T.apply(cur), with_gradient=False)[0].sum())
        done = 0
        for _ in range(cfg.refine_iterations):
            done += 1
            rotated = rotate(cur, T.theta)
            value, grad = self.field.interpolate(rotated + T.translation)
            on_wall = value > floor + 1e-6  # points at the floor carry no gradient
            g = grad[on_wall]
            r = rotated[on_wall]
            J = np.column_stack((g[:, 0], g[:, 1], -g[:, 0] * r[:, 1] + g[:, 1] * r[:, 0]))
            weight = 1.0 / np.maximum(-2.0 * value[on_wall], 1e-3)
            H = (J * weight[:, None]).T @ J + np.eye(3) * 1e-9
            step = np.linalg.solve(H, J.sum(axis=0))
            gain = 0.0
            for _ in range(3):  # backtrack: L is only near-quadratic (a max of paraboloids)
                candidate = SE2(T.x + step[0], T.y + step[1], T.theta + step[2])
                inside = max(abs(candidate.x - start.x), abs(candidate.y - start.y)) <= self.resolution_m
                if inside and abs(start.between(candidate).theta) <= dtheta:
                    score = float(self.field.interpolate(candidate.apply(cur), with_gradient=False)[0].sum())
                    if score > best:
                        gain, best, T = score - best, score, candidate
                        break
                step = 0.5 * step
            if gain < 1e-2:  # no step, or a negligible one (log-likelihood units)
                break
        return T, done

    def _flatness(
        self, cur: NDArray[np.float64], T: SE2, axes: NDArray[np.float64], reach: float
    ) -> tuple[float, NDArray[np.float64]]:
        """Smallest over largest score drop a ``flatness_probe_m`` step away along each axis, and that axis.

        axes: (3, 3) unit columns in (x, y, theta); a column's metric length counts the rotation
        as an arc at ``reach`` metres, so every probe moves the points by about the same distance.
        """
        d = self.config.flatness_probe_m
        metric = np.array([1.0, 1.0, reach])
        centre = self._table_score(cur, T)
        drops = np.empty(3)
        for k in range(3):
            step = d * axes[:, k] / max(float(np.linalg.norm(axes[:, k] * metric)), 1e-12)
            plus = self._table_score(cur, SE2(T.x + step[0], T.y + step[1], T.theta + step[2]))
            minus = self._table_score(cur, SE2(T.x - step[0], T.y - step[1], T.theta - step[2]))
            drops[k] = centre - 0.5 * (plus + minus)
        if not drops.max() > 0.0:
            return 0.0, axes[:, 0]
        weakest = int(np.argmin(drops))
        return float(max(drops[weakest], 0.0) / drops.max()), axes[:, weakest]

    def _table_score(self, cur: NDArray[np.float64], T: SE2) -> float:
        """Sum of fine-table log-likelihoods of ``cur`` at pose ``T``."""
        ix, iy = self.field.cells(cur, np.array([T.theta]), T.translation)
        return float(self.field.values_at(ix[0], iy[0]).sum())

    def _angular_step(self, cur: NDArray[np.float64]) -> float:
        cfg = self.config
        if cfg.angular_step_rad is not None:
            return float(cfg.angular_step_rad)
        reach = float(np.percentile(np.hypot(cur[:, 0], cur[:, 1]), cfg.reach_percentile))
        step = self.resolution_m / max(reach, 1e-6)
        return float(np.clip(step, cfg.min_angular_step_rad, cfg.max_angular_step_rad))

    def _peak_pose(self, found: _Peak) -> tuple[SE2, NDArray[np.float64], NDArray[np.float64], int]:
        """(pose, local, local_thetas, refined): the best fine pose moved below a cell by a parabola through the
        (5, 5, 5) fine scores ``local`` around it (rotations ``local_thetas``), then refined if configured."""
        cfg = self.config
        cur, T0, thetas, dtheta = found.cur, found.T0, found.thetas, found.dtheta
        bt, ba, bc = found.peak
        # the 5 x 5 x 5 fine poses around the best one
        steps = np.arange(-2, 3)
        local_thetas = np.asarray(thetas[bt] + dtheta * steps, dtype=np.float64)
        lix, liy = self.field.cells(cur, local_thetas, T0.translation)
        local = self.field.scores(self.field.table(1), lix, liy, ba + steps, bc + steps)
        T = self._subcell_pose(local, T0, float(thetas[bt]), dtheta, ba, bc)
        refined = 0
        if cfg.refine_iterations > 0:
            T, refined = self._refine(cur, T, dtheta)
        return T, local, local_thetas, refined

    def _finish(self, found: _Peak) -> MatchResult:
        """Sub-cell refinement, Olson's covariance, the degeneracy test and the result."""
        cfg = self.config
        res = self.resolution_m
        cur, full, T0, thetas, dtheta = found.cur, found.full, found.T0, found.thetas, found.dtheta
        best_score, blocks, wxy, wth, expanded = found.best_score, found.blocks, found.wxy, found.wth, found.expanded
        bt, ba, bc = found.peak
        steps = np.arange(-2, 3)
        T, local, local_thetas, refined = self._peak_pose(found)
        covariance = self._olson_covariance(local, local_thetas, T0, ba + steps, bc + steps, dtheta)
        covariance, flatness, degenerate = self._degeneracy(cur, T, local, covariance, dtheta, wxy, wth)
        score = self._likelihood_score(cur, T)
        n_xy = math.ceil(wxy / res - 1e-9)
        at_edge = bool((n_xy > 0 and max(abs(ba), abs(bc)) >= n_xy) or (thetas.size > 1 and bt in (0, thetas.size - 1)))
        if self._tree is None:
            self._tree = cKDTree(self.ref)
        dist, idx = self._tree.query(T.apply(full), k=1, distance_upper_bound=cfg.inlier_distance_m, workers=1)
        hit = np.isfinite(dist)
        return MatchResult(
            T_ref_cur=T,
            covariance=np.asarray(0.5 * (covariance + covariance.T), dtype=np.float64),
            iterations=1,
            # an optimum on the window's edge may have a better one just outside it
            converged=bool(np.isfinite(best_score) and not at_edge and score > 0.0),
            method=self.method,
            degenerate=bool(degenerate),
            score=score,
            matched_ref=self.ref[idx[hit]],
            matched_cur=full[hit],
            residuals=dist[hit],
            details={
                "log_likelihood": best_score,
                "search_points": int(cur.shape[0]),
                "resolution_m": res,
                "refine_iterations": refined,
                "angular_step_rad": dtheta,
                "rotations": int(thetas.size),
                "blocks": blocks,
                "blocks_expanded": expanded,
                "window_xy_m": wxy,
                "window_theta_rad": wth,
                "flatness": flatness,
                "at_window_edge": at_edge,
            },
        )

    def _subcell_pose(
        self, local: NDArray[np.float64], T0: SE2, theta_peak: float, dtheta: float, ba: int, bc: int
    ) -> SE2:
        """The best fine pose (rotation ``theta_peak``, cell offsets ``ba``, ``bc`` from ``T0``) moved below one
        cell and one rotation step by a parabola through its neighbours on each axis; ``local``: the (5, 5, 5)
        fine scores around it (rotation, x, y)."""
        res = self.resolution_m
        t0 = T0.translation
        centre = local[2, 2, 2]
        delta = [
            parabola_peak(local[1, 2, 2], centre, local[3, 2, 2]),
            parabola_peak(local[2, 1, 2], centre, local[2, 3, 2]),
            parabola_peak(local[2, 2, 1], centre, local[2, 2, 3]),
        ]
        theta = float(theta_peak + delta[0] * dtheta)
        return SE2(float(t0[0] + (ba + delta[1]) * res), float(t0[1] + (bc + delta[2]) * res), theta)

    def _olson_covariance(
        self, local: NDArray[np.float64], local_thetas: NDArray[np.float64], T0: SE2, cells_x: NDArray[np.int_],
        cells_y: NDArray[np.int_], dtheta: float,
    ) -> NDArray[np.float64]:
        """Olson's covariance from the score distribution over the fine poses around the peak (rotations
        ``local_thetas``, cell offsets ``cells_x`` x ``cells_y`` from ``T0``), plus the grid's own spread."""
        res = self.resolution_m
        t0 = T0.translation
        grid_t, grid_x, grid_y = np.meshgrid(local_thetas, t0[0] + cells_x * res, t0[1] + cells_y * res, indexing="ij")
        poses = np.column_stack((grid_x.ravel(), grid_y.ravel(), grid_t.ravel()))
        return np.asarray(
            weighted_covariance(poses, local.ravel()) + np.diag([res**2, res**2, dtheta**2]) / 12.0, dtype=np.float64
        )

    def _degeneracy(
        self, cur: NDArray[np.float64], T: SE2, local: NDArray[np.float64], covariance: NDArray[np.float64],
        dtheta: float, wxy: float, wth: float,
    ) -> tuple[NDArray[np.float64], float, bool]:
        """(covariance, flatness, degenerate): the curvature of the score at the peak; a direction along which
        it is nearly flat (a corridor's axis) is not constrained, whatever the noise made the maximum, and
        gets the variance of a uniform spread over the window (``wxy``, ``wth`` half-widths) along it."""
        reach = float(np.sqrt(np.mean(np.sum(cur**2, axis=1))))
        flatness, weakest = self._flatness(cur, T, peak_axes(local, self.resolution_m, dtheta, reach), reach)
        degenerate = flatness < self.config.degenerate_flatness
        if degenerate:
            half = np.array([wxy, wxy, wth])
            extent = 1.0 / max(float(np.linalg.norm(weakest / np.maximum(half, 1e-9))), 1e-9)
            covariance = covariance + (extent**2 / 3.0) * np.outer(weakest, weakest)
        return covariance, flatness, degenerate

    def _likelihood_score(self, cur: NDArray[np.float64], T: SE2) -> float:
        """Normalised likelihood of the current points at ``T`` (interpolated, so that the cell size does not
        cap it): 1 when every point lies on the reference."""
        values = np.minimum(self.field.interpolate(T.apply(cur), with_gradient=False)[0], 0.0)
        base = math.exp(self.field.floor)
        return float(np.clip(np.mean((np.exp(values) - base) / (1.0 - base)), 0.0, 1.0))


def correlative_match_points(
    ref_pts: ArrayLike,
    cur_pts: ArrayLike,
    initial: SE2 | None = None,
    *,
    window_xy_m: float | None = None,
    window_theta_rad: float | None = None,
    config: CorrelativeConfig | None = None,
    ordered: bool = True,
) -> MatchResult:
    """Correlative scan matching of ``cur_pts`` (M, 2) onto ``ref_pts`` (N, 2), metres.

    Searches ``initial`` ± ``window_xy_m`` per axis and ± ``window_theta_rad`` (config defaults
    when None). Returns a :class:`MatchResult` with ``method="csm"`` and ``score`` the normalised
    likelihood in [0, 1] (1: every current point on a reference point).
    """
    matcher = CorrelativeMatcher(ref_pts, config, ordered=ordered)
    return matcher.match(cur_pts, initial, window_xy_m=window_xy_m, window_theta_rad=window_theta_rad)
