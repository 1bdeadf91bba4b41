"""The feature matcher: known transforms on simulated scans, degeneracy, partial segments, bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from lidarslam.errors import MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d.feature_matcher import FeatureMatcherConfig, match_features, match_scans_features
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.scan2d.matcher import match
from lidarslam.sim import sensors, simulate_scan, worlds

OFFICE = worlds.office()
PATH = worlds.office_path(14)


def _pose_error(est: SE2, truth: SE2) -> tuple[float, float]:
    e = est.inverse() @ truth
    return math.hypot(e.x, e.y), abs(math.degrees(e.theta))


def _perturbed(truth: SE2, rng: np.random.Generator) -> SE2:
    return SE2(
        truth.x + rng.uniform(-0.1, 0.1), truth.y + rng.uniform(-0.1, 0.1),
        truth.theta + math.radians(rng.uniform(-5.0, 5.0)),
    )


@pytest.mark.parametrize("sensor", [sensors.SICK_LMS, sensors.HOKUYO_URG, sensors.RPLIDAR_A2], ids=lambda s: s.name)
def test_recovers_simulated_motion_from_a_bad_guess(sensor: object) -> None:
    rng = np.random.default_rng(7)
    scans = [simulate_scan(OFFICE, sensor, p, rng) for p in PATH[:8]]  # type: ignore[arg-type]
    errors = []
    for a, b in itertools.pairwise(scans):
        assert a.pose is not None and b.pose is not None
        truth = a.pose.inverse() @ b.pose
        res = match_scans_features(a, b, _perturbed(truth, rng))
        assert res.method == "features"
        assert 0.0 < res.score <= 1.0
        assert res.matched_ref.shape == res.matched_cur.shape and res.residuals.shape == (res.matched_ref.shape[0],)
        assert res.covariance.shape == (3, 3) and np.allclose(res.covariance, res.covariance.T)
        errors.append(_pose_error(res.T_ref_cur, truth))
    err = np.array(errors)
    assert np.median(err[:, 0]) < 0.02 and np.median(err[:, 1]) < 0.3
    assert np.all(err[:, 0] < 0.05) and np.all(err[:, 1] < 1.0), err


def test_features_only_stage_is_accurate_on_noise_free_scans() -> None:
    rng = np.random.default_rng(1)
    sick = sensors.SICK_LMS.with_(sigma_abs_m=0.0)
    a, b = (simulate_scan(OFFICE, sick, p, rng) for p in PATH[2:4])
    assert a.pose is not None and b.pose is not None
    truth = a.pose.inverse() @ b.pose
    res = match_scans_features(a, b, _perturbed(truth, rng), FeatureMatcherConfig(refine=None))
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 0.005 and r_err < 0.05
    assert res.converged and not res.degenerate
    assert res.details["matched_lines"] >= 3
    assert float(np.max(res.residuals)) < 0.01


def test_corridor_is_flagged_degenerate_along_its_axis() -> None:
    world = worlds.corridor()
    rng = np.random.default_rng(2)
    a = simulate_scan(world, sensors.SICK_LMS, SE2(0.0, 0.1, 0.05), rng)
    b = simulate_scan(world, sensors.SICK_LMS, SE2(0.5, 0.05, 0.08), rng)
    assert a.pose is not None and b.pose is not None
    truth = a.pose.inverse() @ b.pose
    guess = SE2(truth.x + 0.3, truth.y + 0.05, truth.theta + 0.02)
    res = match_scans_features(a, b, guess)
    assert res.degenerate
    weak = np.array(res.details["weak_direction"])  # type: ignore[arg-type]
    axis = np.array([math.cos(a.pose.theta), -math.sin(a.pose.theta)])  # corridor x axis in the ref frame
    assert abs(float(weak[:2] @ axis)) > 0.95
    # what the walls constrain is right; along the corridor the guess is kept, not a confident wrong pose
    e = res.T_ref_cur.inverse() @ truth
    lateral = abs(float(np.array([e.x, e.y]) @ np.array([-axis[1], axis[0]])))
    assert lateral < 0.02 and abs(math.degrees(e.theta)) < 0.3
    along_shift = float((res.T_ref_cur.translation - guess.translation) @ axis)
    assert abs(along_shift) < 0.05
    assert res.covariance[:2, :2] @ axis @ axis > 1e3


def _wall_set(segments: list[tuple[tuple[float, float], tuple[float, float]]]) -> FeatureSet:
    ends = np.array(segments, dtype=np.float64)
    d = ends[:, 1] - ends[:, 0]
    n = len(segments)
    return FeatureSet(
        line_endpoints=ends, line_angles=np.arctan2(d[:, 1], d[:, 0]), line_lengths=np.hypot(d[:, 0], d[:, 1]),
        line_rms=np.full(n, 0.005), line_counts=np.full(n, 40, dtype=np.intp), line_weights=np.ones(n),
    )


def test_segments_of_different_lengths_still_match() -> None:
    # the reference sees three long walls; the current scan only pieces of them, shifted along the walls
    ref = _wall_set([((4.0, -3.0), (4.0, 3.0)), ((4.0, 3.0), (-2.0, 3.0)), ((-2.0, -3.0), (4.0, -3.0))])
    truth = SE2(0.12, -0.08, math.radians(3.0))
    pieces_ref = _wall_set([((4.0, 1.5), (4.0, 2.6)), ((1.0, 3.0), (-1.5, 3.0)), ((2.5, -3.0), (3.2, -3.0))])
    cur = pieces_ref.transformed(truth.inverse())
    res = match_features(ref, cur, SE2.identity(), FeatureMatcherConfig(refine=None))
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 1e-6 and r_err < 1e-5
    assert res.details["matched_lines"] == 3
    # both endpoints of each segment are used: six line correspondences, all on the reference lines
    assert res.matched_cur.shape == (6, 2)
    assert float(np.max(res.residuals)) < 1e-6


def test_midpoint_would_not_suffice_both_endpoints_fix_rotation() -> None:
    # two walls only (an L): rotation about the corner is fixed by the endpoints' distances
    ref = _wall_set([((3.0, -2.0), (3.0, 2.0)), ((3.0, 2.0), (-1.0, 2.0))])
    truth = SE2(-0.05, 0.04, math.radians(-4.0))
    cur = _wall_set([((3.0, -1.0), (3.0, 1.5)), ((2.0, 2.0), (0.0, 2.0))]).transformed(truth.inverse())
    res = match_features(ref, cur, None, FeatureMatcherConfig(refine=None))
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 1e-6 and r_err < 1e-5 and not res.degenerate


def test_union_of_scans_as_reference_map() -> None:
    rng = np.random.default_rng(5)
    scans = [simulate_scan(OFFICE, sensors.SICK_LMS, p, rng) for p in PATH[4:7]]
    poses = [s.pose for s in scans]
    assert all(p is not None for p in poses)
    # a local map in the first scan's frame from the first two scans
    local = FeatureSet.concat(
        [extract_features(scans[0]), extract_features(scans[1]).transformed(poses[0].inverse() @ poses[1])]  # type: ignore[union-attr,operator]
    )
    truth = poses[0].inverse() @ poses[2]  # type: ignore[union-attr,operator]
    res = match_features(local, extract_features(scans[2]), _perturbed(truth, rng))
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 0.03 and r_err < 0.5


def test_registry_dispatches_to_the_feature_matcher() -> None:
    rng = np.random.default_rng(3)
    a, b = (simulate_scan(OFFICE, sensors.SICK_LMS, p, rng) for p in PATH[:2])
    assert a.pose is not None and b.pose is not None
    truth = a.pose.inverse() @ b.pose
    res = match(a, b, method="features", initial=truth)
    assert res.method == "features"
    assert _pose_error(res.T_ref_cur, truth)[0] < 0.03


def test_empty_or_featureless_input() -> None:
    walls = _wall_set([((3.0, -2.0), (3.0, 2.0)), ((3.0, 2.0), (-1.0, 2.0))])
    with pytest.raises(MatchError, match="reference set has no lines, corners or points"):
        match_features(FeatureSet(), walls)
    with pytest.raises(MatchError, match="current set has no lines, corners or points"):
        match_features(walls, FeatureSet())
    light = FeatureSet(**{**walls.__dict__, "line_weights": np.full(2, 0.01)})
    res = match_features(walls, light)
    assert not res.converged and res.degenerate and "min_weight" in str(res.details["reason"])
    far = walls.transformed(SE2(20.0, 0.0, 0.0))
    res = match_features(walls, far)
    assert not res.converged and res.degenerate and "matched" in str(res.details["reason"])


def test_scan_without_features_falls_back_to_its_points() -> None:
    # a round pillar room: no straight walls, but plenty of returns for the point refinement
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    r = 3.0 + 0.4 * np.sin(3.0 * angles)  # a smooth trefoil, no line anywhere
    from lidarslam.types import LaserScan

    a = LaserScan(ranges=r, angles=angles)
    fa = extract_features(a)
    truth = SE2(0.03, -0.02, math.radians(1.0))
    fb = FeatureSet(**{**fa.transformed(truth.inverse()).__dict__, "origin": SE2.identity()})
    light = FeatureMatcherConfig(min_weight=2.0)  # no feature is that heavy: points only
    res = match_features(fa, fb, SE2.identity(), light)
    assert "point refinement only" in str(res.details["reason"])
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 0.005 and r_err < 0.1


def test_single_wall_is_degenerate() -> None:
    ref = _wall_set([((3.0, -2.0), (3.0, 2.0))])
    cur = _wall_set([((3.0, -1.0), (3.0, 1.5))]).transformed(SE2(0.0, 0.0, 0.0))
    res = match_features(ref, cur, SE2(0.02, 0.3, 0.0), FeatureMatcherConfig(refine=None))
    assert res.degenerate
    assert "weak_direction" in res.details
    # the constrained directions are solved, the free one (along the wall, y) stays at the guess
    assert abs(res.T_ref_cur.x) < 1e-6 and res.T_ref_cur.y == pytest.approx(0.3, abs=1e-6)


def test_compiled_association_matches_the_numpy_definition() -> None:
    from lidarslam.scan2d import feature_matcher as fm

    rng = np.random.default_rng(11)
    a, b = (simulate_scan(OFFICE, sensors.HOKUYO_URG, p, rng) for p in PATH[5:7])
    ref, cur = extract_features(a), extract_features(b)
    assert a.pose is not None and b.pose is not None
    guess = _perturbed(a.pose.inverse() @ b.pose, rng)
    rp, cp, cfg = fm._prepare_ref(ref), fm._prepare_cur(cur), FeatureMatcherConfig()
    gates = (0.6, math.sin(math.radians(10.0)), 0.5, 0.05)
    assoc = fm._associate_and_linearise(rp, ref, cp, (guess.x, guess.y, guess.theta), gates, cfg)
    assert assoc is not None
    q = cur.transformed(guess).line_endpoints
    ci, ri, res = fm._associate_lines(rp, q, cp.inv_len, gates[0], gates[1], cfg.angle_cost_m)
    assert np.array_equal(assoc.line_cur, ci) and np.array_equal(assoc.line_ref[ci], ri)
    assert np.allclose(assoc.line_res[ci], res)
    # the weighted normal equations: H = J^T W J over both endpoints of every matched line and the corners
    assert np.allclose(assoc.H, assoc.H.T) and np.all(np.linalg.eigvalsh(assoc.H) >= -1e-9)


def test_reference_in_another_frame() -> None:
    # a reference set moved into a map frame: the projective refinement works in its sensor's frame
    rng = np.random.default_rng(12)
    a, b = (simulate_scan(OFFICE, sensors.SICK_LMS, p, rng) for p in PATH[8:10])
    assert a.pose is not None and b.pose is not None
    T_map_a = SE2(3.0, -1.0, 0.8)
    ref = extract_features(a).transformed(T_map_a)
    truth = T_map_a @ (a.pose.inverse() @ b.pose)
    res = match_features(ref, extract_features(b), _perturbed(truth, rng))
    assert "refine_iterations" in res.details
    t_err, r_err = _pose_error(res.T_ref_cur, truth)
    assert t_err < 0.01 and r_err < 0.2
    # the covariance is expressed in the map frame: symmetric, positive, small
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0.0) and res.covariance[0, 0] < 1e-3


def test_inlier_fraction_scores_poses_in_any_reference_frame() -> None:
    from lidarslam.scan2d.point_refine import inlier_fraction

    rng = np.random.default_rng(11)
    a, b = (simulate_scan(OFFICE, sensors.SICK_LMS, p, rng) for p in PATH[4:6])
    assert a.pose is not None and b.pose is not None
    truth = a.pose.inverse() @ b.pose
    fa, fb = extract_features(a), extract_features(b)

    def score(fs: FeatureSet, T: SE2) -> float:
        assert fs.origin is not None
        return inlier_fraction(fs.points, fs.normals, fs.bearings, fs.point_sigma, fs.origin, fb.points, fb.normals,
                               fb.point_sigma, T, 0.1)  # fmt: skip

    good = score(fa, truth)
    assert good > 0.8
    assert score(fa, truth @ SE2(0.4, -0.3, 0.0)) < 0.5 * good
    # the same reference moved into a map frame scores the same pose the same
    M = SE2(3.0, -1.0, 0.7)
    assert score(fa.transformed(M), M @ truth) == pytest.approx(good, abs=0.01)


def test_forced_fallback_keeps_the_best_supported_pose() -> None:
    rng = np.random.default_rng(12)
    a, b = (simulate_scan(OFFICE, sensors.HOKUYO_URG, p, rng) for p in PATH[6:8])
    assert a.pose is not None and b.pose is not None
    truth = a.pose.inverse() @ b.pose
    guess = truth @ SE2(0.08, -0.06, math.radians(4.0))
    plain = match_scans_features(a, b, guess, FeatureMatcherConfig(fallback_turns_deg=()))
    forced = match_scans_features(a, b, guess, FeatureMatcherConfig(fallback_below=1.01, confident_overlap=1.01))
    assert "support" not in plain.details
    assert float(forced.details["support"]) > 0.8  # type: ignore[arg-type]
    for res in (plain, forced):
        t_err, r_err = _pose_error(res.T_ref_cur, truth)
        assert t_err < 0.02 and r_err < 0.3


@pytest.mark.parametrize("T_map_ref", [SE2.identity(), SE2(3.0, -1.0, 0.8)], ids=["sensor frame", "map frame"])
def test_compiled_solver_matches_the_staged_python_one(T_map_ref: SE2) -> None:
    from lidarslam.scan2d import feature_matcher as fm

    rng = np.random.default_rng(5)
    a, b = (simulate_scan(OFFICE, sensors.HOKUYO_URG, p, rng) for p in PATH[3:5])
    assert a.pose is not None and b.pose is not None
    ref, cur = extract_features(a).transformed(T_map_ref), extract_features(b)
    truth = T_map_ref @ (a.pose.inverse() @ b.pose)
    cfg = FeatureMatcherConfig()
    radius = fm._scene_radius(cur)
    for guess in (_perturbed(truth, rng), truth @ SE2(0.3, -0.2, 0.2)):
        counts_c: dict[str, object] = {}
        counts_p: dict[str, object] = {}
        fast = fm._compiled_solver(ref, cur, radius, True, cfg, counts_c)(guess)
        slow = fm._python_solver(ref, cur, radius, True, cfg, counts_p)(guess)
        assert fast[0].as_vector() == pytest.approx(slow[0].as_vector(), abs=1e-9)
        assert fast[2:4] == slow[2:4] and counts_c == counts_p
        assert fast[1] is not None and slow[1] is not None
        assert np.array_equal(fast[1].line_ref, slow[1].line_ref)
        assert np.array_equal(fast[1].corner_ref, slow[1].corner_ref)
        rf, rs = fast[4], slow[4]
        assert rf is not None and rs is not None
        assert (rf.matched, rf.used, rf.iterations) == (rs.matched, rs.used, rs.iterations)
        assert np.allclose(rf.H, rs.H, rtol=1e-9)


def test_projective_association_matches_a_searchsorted_definition() -> None:
    from lidarslam.scan2d import _match_kernels as kernels

    rng = np.random.default_rng(9)
    a, b = (simulate_scan(OFFICE, sensors.RPLIDAR_A2, p, rng) for p in PATH[1:3])
    ref, cur = extract_features(a), extract_features(b)
    assert a.pose is not None and b.pose is not None
    T = _perturbed(a.pose.inverse() @ b.pose, rng)
    window, gate = 3, 0.5
    # numpy: the reference return at the nearest bearing, then the closest of its +-window neighbours
    q = T.apply(cur.points)
    j0 = np.searchsorted(ref.bearings, np.arctan2(q[:, 1], q[:, 0]))
    cand = np.clip(j0[:, None] + np.arange(-window, window)[None, :], 0, ref.points.shape[0] - 1)
    d2 = np.sum((q[:, None, :] - ref.points[cand]) ** 2, axis=2)
    given = cand[np.arange(q.shape[0]), np.argmin(d2, axis=1)].astype(np.intp)
    floor2 = 0.05**2
    args = (cur.points, cur.normals, cur.point_sigma**2 + floor2, ref.points, ref.normals, ref.point_sigma**2 + floor2)
    tail = (T.x, T.y, T.theta, gate, 1.0 / 1.5**2, 0.5, window)
    projective = kernels.point_normal_equations(*args, ref.bearings, np.zeros(0, dtype=np.intp), *tail)
    indexed = kernels.point_normal_equations(*args, np.zeros(0), given, *tail)
    assert projective[2] == indexed[2] > 0.5 * cur.points.shape[0]
    assert np.allclose(projective[0], indexed[0]) and np.allclose(projective[1], indexed[1])


def test_grid_scores_equal_one_pose_at_a_time() -> None:
    from lidarslam.scan2d.point_refine import inlier_scorer

    rng = np.random.default_rng(13)
    a, b = (simulate_scan(OFFICE, sensors.SICK_LMS, p, rng) for p in PATH[2:4])
    assert a.pose is not None and b.pose is not None
    M = SE2(1.0, 2.0, -0.4)
    fa, fb = extract_features(a).transformed(M), extract_features(b)
    assert fa.origin is not None
    scorer = inlier_scorer(fa.points, fa.normals, fa.bearings, fa.point_sigma, fa.origin, fb.points, fb.normals,
                           fb.point_sigma, 0.1)  # fmt: skip
    base = M @ a.pose.inverse() @ b.pose
    offsets = rng.uniform(-0.2, 0.2, (20, 3))
    one_by_one = [scorer(base @ SE2(*o)) for o in offsets]
    assert np.array_equal(scorer.grid(base, offsets), one_by_one)
    assert max(one_by_one) > 0.3
