"""Segmentation of ordered scans: breakpoints, slope-difference corners, split and merge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.scan2d.segment import SegmentConfig, estimate_noise, fit_lines, prefix_moments, segment_points
from lidarslam.sim import World, box_segments, sensors, simulate_scan


def _long_pieces(points: np.ndarray, *, min_points: int = 8) -> list[tuple[int, int]]:
    seg = segment_points(points)
    return [(int(s), int(e)) for s, e in zip(seg.starts, seg.ends, strict=True) if e - s >= min_points]


def test_fit_lines_recovers_exact_line_and_residual() -> None:
    t = np.repeat(np.linspace(0.0, 2.0, 25), 2)
    pts = np.column_stack((1.0 + t * math.cos(0.3), -0.5 + t * math.sin(0.3)))
    side = np.tile([0.005, -0.005], 25)[:, None]  # every point 5 mm off the line, alternating sides
    pts += side * np.array([-math.sin(0.3), math.cos(0.3)])
    lines = fit_lines(prefix_moments(pts), np.array([0]), np.array([50]))
    assert lines.angle[0] == pytest.approx(0.3, abs=1e-9)
    assert lines.rms[0] == pytest.approx(0.005, abs=1e-6)
    assert int(lines.counts[0]) == 50


def test_corner_of_an_l_shape_cuts_two_pieces() -> None:
    # a wall along x = 3 then a wall along y = 2, sampled densely in beam order
    a = np.column_stack((np.full(60, 3.0), np.linspace(-2.0, 2.0, 60)))
    b = np.column_stack((np.linspace(3.0, -1.0, 61)[1:], np.full(60, 2.0)))
    pieces = _long_pieces(np.vstack((a, b)))
    assert len(pieces) == 2
    # the cut lies at the corner (point 59 is the corner, point 60 the first of the second wall)
    assert abs(pieces[0][1] - 59) <= 2 and abs(pieces[1][0] - 60) <= 2


def test_range_jump_is_a_breakpoint() -> None:
    # one wall at x = 2 in front of another at x = 4 (same direction): only a range jump separates them
    bearings = np.linspace(-0.6, 0.6, 121)
    r = np.where(bearings < 0.0, 2.0 / np.cos(bearings), 4.0 / np.cos(bearings))
    pts = np.column_stack((r * np.cos(bearings), r * np.sin(bearings)))
    seg = segment_points(pts, bearings=bearings)
    assert seg.clusters.max() >= 1
    long = [(s, e) for s, e in zip(seg.starts, seg.ends, strict=True) if e - s > 20]
    assert len(long) == 2
    assert long[0][1] <= 61 <= long[1][0] + 1


def test_noisy_room_gives_one_piece_per_visible_wall() -> None:
    rng = np.random.default_rng(3)
    room = World.from_parts([box_segments(0.0, 0.0, 8.0, 5.0)], name="room")
    for sensor in (sensors.SICK_LMS, sensors.HOKUYO_URG, sensors.RPLIDAR_A2):
        scan = simulate_scan(room, sensor, SE2(0.5, 0.3, 0.2), rng)
        seg = segment_points(scan.points(), bearings=scan.angles[scan.valid_mask()])
        counts = seg.ends - seg.starts
        long = int(np.count_nonzero(counts >= 30))
        # SICK and Hokuyo see 3 walls; the full-turn RPLIDAR sees 4, one possibly cut at the scan seam
        expected = {sensors.SICK_LMS.name: (3,), sensors.HOKUYO_URG.name: (3,), sensors.RPLIDAR_A2.name: (4, 5)}
        assert long in expected[sensor.name], (sensor.name, counts.tolist())
        # most points are on a long piece
        assert counts[counts >= 30].sum() > 0.9 * scan.valid_mask().sum()


def test_noise_estimate_follows_relative_noise() -> None:
    rng = np.random.default_rng(0)
    r = np.full(2000, 5.0) + rng.normal(0.0, 0.05, 2000)  # 1 % of 5 m
    sigma = estimate_noise(r, SegmentConfig())
    assert float(np.median(sigma)) == pytest.approx(0.05, rel=0.15)


def test_bad_input_raises_scan_error() -> None:
    with pytest.raises(ScanError, match="valid points"):
        segment_points(np.zeros((3, 2)))
    with pytest.raises(ScanError, match="NaN"):
        segment_points(np.array([[1.0, 0.0], [np.nan, 1.0], [1.0, 2.0], [1.0, 3.0], [1.0, 4.0], [1.0, 5.0]]))
    with pytest.raises(ScanError, match="shape"):
        segment_points(np.zeros((10, 3)))


def test_compiled_loops_match_their_numpy_definitions() -> None:
    from lidarslam.scan2d import _segment_kernels as kernels
    from lidarslam.scan2d.segment import breakpoint_mask, corner_points, slope_differences

    rng = np.random.default_rng(8)
    room = World.from_parts([box_segments(0.0, 0.0, 8.0, 5.0), box_segments(1.5, 0.5, 0.6, 0.6)], name="room")
    scan = simulate_scan(room, sensors.HOKUYO_URG, SE2(-1.0, -0.5, 0.3), rng)
    pts, bear = scan.points(), scan.angles[scan.valid_mask()]
    step, cfg = float(scan.angles[1] - scan.angles[0]), SegmentConfig()
    lam = math.radians(cfg.breakpoint_lambda_deg)
    ranges, sigma, breaks = kernels.noise_and_breaks(
        pts, bear, step, cfg.noise_floor_m, cfg.noise_rel_min, cfg.noise_rel_max, lam, cfg.max_gap_beams
    )
    assert np.allclose(sigma, estimate_noise(np.hypot(pts[:, 0], pts[:, 1]), cfg))
    assert np.array_equal(breaks, breakpoint_mask(pts, ranges, bear, sigma, step, cfg))
    assert breaks.sum() >= 2  # the box in the room leaves range jumps
    threshold = math.radians(cfg.corner_threshold_deg)
    corners, tangents = kernels.slopes_and_corners(
        pts, ranges, sigma, breaks, step, cfg.chord_min_m, cfg.chord_noise_factor, cfg.chord_max_points, threshold
    )
    cl = np.concatenate(([0], np.cumsum(breaks)))
    starts = np.flatnonzero(np.r_[True, np.diff(cl) > 0])
    ends = np.r_[starts[1:], pts.shape[0]]
    first, last = starts[cl], ends[cl] - 1
    turn, k, tangents_np = slope_differences(pts, ranges, sigma, first, last, step, cfg)
    assert np.array_equal(corners, corner_points(turn, k, threshold))
    assert np.allclose(tangents, tangents_np)


def test_full_turn_scan_starts_after_a_break() -> None:
    from lidarslam.scan2d.segment import _wrap_full_turn, breakpoint_mask

    rng = np.random.default_rng(9)
    room = World.from_parts([box_segments(0.0, 0.0, 8.0, 5.0), box_segments(-2.0, 1.0, 0.5, 0.5)], name="room")
    scan = simulate_scan(room, sensors.RPLIDAR_A2, SE2(0.5, 0.3, 0.2), rng)
    pts, bear = scan.points(), scan.angles[scan.valid_mask()]
    step, cfg = float(scan.angles[1] - scan.angles[0]), SegmentConfig()
    ranges = np.hypot(pts[:, 0], pts[:, 1])
    sigma = estimate_noise(ranges, cfg)
    breaks = breakpoint_mask(pts, ranges, bear, sigma, step, cfg)
    expected = _wrap_full_turn(pts, ranges, bear, sigma, breaks, step, cfg)[0]
    seg = segment_points(pts, cfg, bearings=bear, step=step)
    assert np.allclose(seg.points, expected)
    assert not np.allclose(seg.points[0], pts[0])  # the seam lies on a wall: the scan was rolled
