"""Edge lengths of a polygon measured from (merged) points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.segments import (
    EdgeLengthConfig,
    EdgeLengthResult,
    fit_line_tls,
    intersect_lines,
    measure_polygon_edges,
)

TRAPEZOID = np.array([(0.0, 0.0), (4.0, 0.0), (3.0, 2.0), (1.0, 2.0)])


def sample_edges(poly: np.ndarray, spacing: float, rng: np.random.Generator, sigma: float) -> np.ndarray:
    pts = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        n = int(np.linalg.norm(b - a) / spacing)
        s = rng.uniform(0.0, 1.0, n)
        p = a + s[:, None] * (b - a)
        normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        pts.append(p + rng.normal(0.0, sigma, n)[:, None] * normal)
    return np.concatenate(pts)


def test_tls_fit_recovers_a_line() -> None:
    rng = np.random.default_rng(1)
    t = rng.uniform(-2, 2, 400)
    d = np.array([math.cos(0.3), math.sin(0.3)])
    pts = np.array([1.0, -1.0]) + t[:, None] * d + rng.normal(0, 0.002, 400)[:, None] * np.array([-d[1], d[0]])
    fit = fit_line_tls(pts)
    assert abs(abs(fit.direction @ d) - 1.0) < 1e-5
    assert fit.rms_m == pytest.approx(0.002, rel=0.15)


def test_intersection_and_parallel_lines() -> None:
    a = fit_line_tls(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    b = fit_line_tls(np.array([[3.0, -1.0], [3.0, 1.0]]))
    c = fit_line_tls(np.array([[0.0, 1.0], [1.0, 1.0]]))
    hit = intersect_lines(a, b)
    assert hit is not None and np.allclose(hit, [3.0, 0.0])
    assert intersect_lines(a, c) is None


def test_exact_points_give_exact_lengths() -> None:
    pts = sample_edges(TRAPEZOID, 0.01, np.random.default_rng(2), 0.0)
    r = measure_polygon_edges(pts, TRAPEZOID)
    assert r.measured_count == 4
    assert np.allclose(r.measured_m, [4.0, math.hypot(1, 2), 2.0, math.hypot(1, 2)], atol=1e-9)
    assert r.max_rel_err < 1e-9


def test_noisy_points_and_a_stretched_edge() -> None:
    rng = np.random.default_rng(3)
    pts = sample_edges(TRAPEZOID, 0.005, rng, 0.005)
    r = measure_polygon_edges(pts, TRAPEZOID)
    assert r.mean_rel_err < 0.003
    # the same points, but the polygon we measure against is 3 % wider: the measurement follows the points
    wrong = TRAPEZOID * np.array([1.03, 1.0])
    r2 = measure_polygon_edges(pts, wrong)
    assert r2.rel_err[0] == pytest.approx(0.03 / 1.03, abs=0.003)


def test_misaligned_scan_shows_as_error() -> None:
    rng = np.random.default_rng(4)
    good = sample_edges(TRAPEZOID, 0.01, rng, 0.002)
    # a second scan that saw only edges 0 and 1, placed 5 cm off: those walls blur towards it, their
    # neighbours do not, so the lengths between the fitted lines' crossings change. (A shifted copy of the
    # whole polygon would not show: the lines fitted to both copies are their rigid average.)
    side = sample_edges(TRAPEZOID, 0.01, rng, 0.002)
    side = side[(side[:, 1] < 1e-9) | (side[:, 0] > 3.0 - 1e-9) & (side[:, 1] < 2.0 - 1e-9)]
    clean = measure_polygon_edges(good, TRAPEZOID)
    blurred = measure_polygon_edges(np.vstack((good, side + np.array([0.05, 0.0]))), TRAPEZOID)
    assert clean.mean_rel_err < 0.001
    assert blurred.mean_rel_err > 3 * clean.mean_rel_err and blurred.max_rel_err > 0.004


def test_the_guess_only_starts_the_assignment() -> None:
    rng = np.random.default_rng(6)
    pts = sample_edges(TRAPEZOID, 0.005, rng, 0.005)
    exact = measure_polygon_edges(pts, TRAPEZOID)
    # a rough guess, vertices up to 8 cm off: the passes converge to the same measurement
    guess = TRAPEZOID + rng.uniform(-0.08, 0.08, TRAPEZOID.shape)
    rough = measure_polygon_edges(pts, guess, true_lengths_m=exact.true_m)
    assert np.allclose(rough.measured_m, exact.measured_m, atol=1e-6)
    assert np.allclose(rough.true_m, exact.true_m)


def test_stray_returns_and_grazing_returns() -> None:
    rng = np.random.default_rng(7)
    pts = sample_edges(TRAPEZOID, 0.005, rng, 0.003)
    clean = measure_polygon_edges(pts, TRAPEZOID)
    # 3 % stray returns 4-10 cm off the walls (mixed pixels, clutter): the Huber weights keep the lines
    pick = rng.choice(pts.shape[0], pts.shape[0] // 33, replace=False)
    stray = pts[pick] + rng.uniform(0.04, 0.1, (pick.size, 1)) * rng.choice([-1.0, 1.0], (pick.size, 2))
    dirty = measure_polygon_edges(np.vstack((pts, stray)), TRAPEZOID)
    plain = measure_polygon_edges(np.vstack((pts, stray)), TRAPEZOID, EdgeLengthConfig(irls_iterations=0))
    def worst(r: EdgeLengthResult) -> float:
        return float(np.max(np.abs(r.measured_m - clean.measured_m)))

    assert worst(dirty) < 0.5 * worst(plain)
    # a sensor at (-1, -0.3) sees the bottom edge (y = 0) at grazing incidence beyond x = 0.7: left out
    bottom = pts[np.abs(pts[:, 1]) < 1e-2]
    ray = bottom - np.array([-1.0, -0.3])
    r = measure_polygon_edges(bottom, TRAPEZOID, ranges=np.hypot(*ray.T), directions=ray / np.hypot(*ray.T)[:, None])
    steep = np.abs(ray[:, 1]) / np.hypot(*ray.T) >= math.cos(math.radians(80.0))
    assert r.points_per_edge[0] <= int(np.count_nonzero(steep)) < bottom.shape[0]


def test_unseen_edge_is_nan_and_bad_input() -> None:
    pts = sample_edges(TRAPEZOID, 0.01, np.random.default_rng(5), 0.0)
    keep = pts[:, 1] > 1e-6  # drop the bottom edge
    r = measure_polygon_edges(pts[keep], TRAPEZOID)
    assert math.isnan(r.measured_m[0]) and math.isnan(r.measured_m[1]) and math.isnan(r.measured_m[3])
    assert r.measured_count == 1 and r.measured_m[2] == pytest.approx(2.0)
    with pytest.raises(EvalError):
        measure_polygon_edges(np.zeros((0, 2)), TRAPEZOID)
    with pytest.raises(EvalError):
        measure_polygon_edges(pts, TRAPEZOID[:2])
    with pytest.raises(EvalError):
        measure_polygon_edges(pts, TRAPEZOID, weights=np.ones(3))
    with pytest.raises(EvalError):
        measure_polygon_edges(pts, TRAPEZOID, ranges=np.ones(pts.shape[0]))
    with pytest.raises(EvalError):
        measure_polygon_edges(pts, TRAPEZOID, true_lengths_m=[1.0, 2.0])
