"""Edge lengths of a polygon measured from (merged) points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.segments import fit_line_tls, intersect_lines, measure_polygon_edges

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


def test_misaligned_copy_shows_as_error() -> None:
    rng = np.random.default_rng(4)
    good = sample_edges(TRAPEZOID, 0.01, rng, 0.002)
    c, s = math.cos(0.03), math.sin(0.03)
    rotated = sample_edges(TRAPEZOID, 0.01, rng, 0.002) @ np.array([[c, s], [-s, c]]) + np.array([0.05, 0.0])
    clean = measure_polygon_edges(good, TRAPEZOID)
    blurred = measure_polygon_edges(np.vstack((good, rotated)), TRAPEZOID)
    assert blurred.mean_rel_err > 3 * clean.mean_rel_err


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
