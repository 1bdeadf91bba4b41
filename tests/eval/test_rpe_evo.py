"""RPE as evo_rpe computes it, on synthetic trajectories whose relative errors are known exactly."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidarslam.errors import EvalError
from lidarslam.eval.trajectory import rpe, rpe_pairs
from lidarslam.geometry import se3_inverse
from lidarslam.geometry.trajectory import Trajectory


def _T(t: tuple[float, float, float] = (0.0, 0.0, 0.0), rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
       ) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _chain(steps: list[np.ndarray], stamps: np.ndarray | None = None) -> Trajectory:
    """Poses T_0 = I, T_k = T_{k-1} @ steps[k-1]; stamps 0.25 s apart unless given."""
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    s = 0.25 * np.arange(len(poses)) if stamps is None else stamps
    return Trajectory(s, np.stack(poses))


def _curvy_reference(n: int = 21) -> Trajectory:
    return _chain([_T((0.5, 0.0, 0.02), (1.0, -2.0, 10.0)) for _ in range(n - 1)])


def test_identical_trajectories_have_zero_error() -> None:
    ref = _curvy_reference()
    r = rpe(ref, ref)
    assert r.pairs == 20 and r.trans_max_m < 1e-12 and r.rot_max_deg < 1e-6


def test_a_constant_motion_error_per_step_is_measured_exactly() -> None:
    # Each estimated step is the true step followed by the same body-frame error D, so E = D for delta 1.
    steps = [_T((0.5, 0.0, 0.02), (1.0, -2.0, 10.0)) for _ in range(20)]
    D = _T((0.03, -0.04, 0.0), (0.0, 1.5, 2.0))
    ref, est = _chain(steps), _chain([s @ D for s in steps])
    r = rpe(est, ref, delta=1)
    assert r.pairs == 20
    assert r.trans_rmse_m == pytest.approx(0.05, abs=1e-12)
    assert r.trans_mean_m == pytest.approx(0.05, abs=1e-12) and r.trans_max_m == pytest.approx(0.05, abs=1e-12)
    assert r.rot_mean_deg == pytest.approx(2.5, abs=1e-9) and r.rot_median_deg == pytest.approx(2.5, abs=1e-9)
    assert r.trans_std_m < 1e-12


def test_two_frame_delta_on_a_straight_line_doubles_a_lateral_error() -> None:
    step, D = _T((1.0, 0.0, 0.0)), _T((0.0, 0.1, 0.0))
    ref, est = _chain([step] * 20), _chain([step @ D] * 20)
    consecutive = rpe(est, ref, delta=2)
    assert consecutive.pairs == 10 and consecutive.trans_rmse_m == pytest.approx(0.2, abs=1e-12)
    assert consecutive.est_pair_index.tolist() == [[k, k + 2] for k in range(0, 20, 2)]
    every = rpe(est, ref, delta=2, all_pairs=True)
    assert every.pairs == 19 and every.trans_mean_m == pytest.approx(0.2, abs=1e-12)


def test_one_displaced_pose_spoils_its_two_pairs() -> None:
    ref = _chain([_T((1.0, 0.0, 0.0))] * 10)
    poses = ref.poses.copy()
    poses[5, 1, 3] += 0.3
    r = rpe(Trajectory(ref.stamps, poses), ref)
    assert r.pairs == 10
    assert r.trans_errors_m[[4, 5]] == pytest.approx([0.3, 0.3])
    assert np.count_nonzero(r.trans_errors_m > 1e-12) == 2
    assert r.trans_rmse_m == pytest.approx(np.sqrt(2 * 0.09 / 10))
    assert r.trans_mean_m == pytest.approx(0.06) and r.trans_median_m == pytest.approx(0.0, abs=1e-12)
    assert r.trans_max_m == pytest.approx(0.3) and r.rot_max_deg < 1e-6


def test_rpe_ignores_a_rigid_motion_of_the_whole_estimate() -> None:
    steps = [_T((0.5, 0.0, 0.02), (1.0, -2.0, 10.0)) for _ in range(20)]
    D = _T((0.0, 0.02, 0.0), (0.5, 0.0, 0.0))
    ref, est = _chain(steps), _chain([s @ D for s in steps])
    moved = est.transformed(_T((5.0, -3.0, 1.0), (10.0, 20.0, 70.0)))
    a, b = rpe(est, ref, delta=3), rpe(moved, ref, delta=3)
    assert b.trans_rmse_m == pytest.approx(a.trans_rmse_m, abs=1e-9)
    assert b.rot_rmse_deg == pytest.approx(a.rot_rmse_deg, abs=1e-7)


def test_matches_the_textbook_loop_on_a_random_trajectory() -> None:
    rng = np.random.default_rng(3)
    steps = [_T(tuple(rng.normal(0, 0.3, 3)), tuple(rng.normal(0, 8.0, 3))) for _ in range(40)]
    ref = _chain(steps)
    est = _chain([s @ _T(tuple(rng.normal(0, 0.02, 3)), tuple(rng.normal(0, 0.5, 3))) for s in steps])
    r = rpe(est, ref, delta=4)
    trans, rot = [], []
    for i, j in r.est_pair_index:
        E = se3_inverse(se3_inverse(ref.poses[i]) @ ref.poses[j]) @ (se3_inverse(est.poses[i]) @ est.poses[j])
        trans.append(np.linalg.norm(E[:3, 3]))
        rot.append(np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())))
    assert r.est_pair_index[:, 0].tolist() == list(range(0, 37, 4))
    assert r.trans_errors_m == pytest.approx(trans, abs=1e-12)
    assert r.rot_errors_deg == pytest.approx(rot, abs=1e-9)


def test_metre_delta_accumulates_the_estimated_path_like_evo() -> None:
    ref = _chain([_T((0.5, 0.0, 0.0))] * 20)
    pairs = rpe_pairs(ref.poses, ref.stamps, delta=1.0, unit="m")
    assert pairs.tolist() == [[k, k + 2] for k in range(0, 19, 2)]
    every = rpe_pairs(ref.poses, ref.stamps, delta=1.0, unit="m", all_pairs=True)
    assert every.tolist() == [[k, k + 2] for k in range(19)]
    r = rpe(ref, ref, delta=1.0, unit="m")
    assert r.pairs == 10 and r.summary()["unit"] == "m"


def test_metre_delta_all_pairs_takes_the_first_pose_of_a_standstill() -> None:
    positions = [0.0, 0.5, 1.0, 1.0, 1.0, 1.5, 2.0]
    poses = np.stack([_T((x, 0.0, 0.0)) for x in positions])
    pairs = rpe_pairs(poses, np.arange(7.0), delta=1.0, unit="m", all_pairs=True)
    assert pairs.tolist() == [[0, 2], [1, 5], [2, 6], [3, 6], [4, 6]]


def test_second_delta_uses_the_stamps() -> None:
    stamps = np.array([0.0, 0.25, 0.5, 1.0, 1.25, 1.5, 2.0, 2.5])
    ref = _chain([_T((1.0, 0.0, 0.0))] * 7, stamps=stamps)
    assert rpe_pairs(ref.poses, ref.stamps, delta=0.5, unit="s").tolist() == [[0, 2], [2, 3], [3, 5], [5, 6], [6, 7]]
    every = rpe_pairs(ref.poses, ref.stamps, delta=0.5, unit="s", all_pairs=True)
    # Poses 1 and 4 have no pose 0.5 s later within the 10 % tolerance (the nearest are 0.25 s off): dropped.
    assert every.tolist() == [[0, 2], [2, 3], [3, 5], [5, 6], [6, 7]]


def test_summary_keys_and_frame_delta_type() -> None:
    ref = _curvy_reference()
    s = rpe(ref, ref, delta=2).summary()
    for key in ("trans_rmse_m", "trans_mean_m", "trans_median_m", "trans_max_m", "rot_rmse_deg", "rot_mean_deg",
                "rot_median_deg", "rot_max_deg", "pairs"):
        assert key in s
    assert s["delta"] == 2 and isinstance(s["delta"], int) and s["unit"] == "frames"


@pytest.mark.parametrize(
    ("delta", "unit", "message"),
    [(0, "frames", "positive"), (-1.0, "m", "positive"), (1.5, "frames", "whole number"),
     (25, "frames", "no pose pair"), (100.0, "m", "no pose pair"), (1, "deg", "unit must be")],
)
def test_bad_deltas_are_errors(delta: float, unit: str, message: str) -> None:
    ref = _curvy_reference()
    with pytest.raises(EvalError, match=message):
        rpe(ref, ref, delta=delta, unit=unit)  # type: ignore[arg-type]


def test_rpe_needs_common_stamps() -> None:
    ref = _curvy_reference()
    with pytest.raises(EvalError, match="no stamps agree"):
        rpe(Trajectory(ref.stamps + 50.0, ref.poses), ref)
