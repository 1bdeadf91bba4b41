"""``lidarslam eval ate|rpe|relations`` on synthetic TUM files with known errors: JSON, text, plots, bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from lidarslam.cli.main import main
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.tum import write_tum


def _T(t: tuple[float, float, float], rotvec_deg: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _chain(steps: list[np.ndarray], dt: float = 0.25) -> Trajectory:
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return Trajectory(dt * np.arange(len(poses)), np.stack(poses))


@pytest.fixture
def spatial(tmp_path: Path) -> tuple[Path, Path]:
    """A 3D reference and an estimate whose every step carries the body-frame error D (5 cm, 2.5 deg)."""
    steps = [_T((0.5, 0.0, 0.05), (1.0, -2.0, 12.0)) for _ in range(30)]
    D = _T((0.03, -0.04, 0.0), (0.0, 1.5, 2.0))
    ref, est = tmp_path / "ref.tum", tmp_path / "est.tum"
    write_tum(ref, _chain(steps))
    write_tum(est, _chain([s @ D for s in steps]))
    return est, ref


@pytest.fixture
def planar(tmp_path: Path) -> tuple[Path, Path, np.ndarray, list[SE2]]:
    """A planar reference, and an estimate with one pose 0.4 m off, moved as a whole by a rigid motion."""
    stamps = 0.1 * np.arange(40)
    truth = [SE2(2.0 * np.cos(0.15 * k), 1.5 * np.sin(0.15 * k), 0.15 * k + 1.57) for k in range(40)]
    est = list(truth)
    est[20] = SE2(truth[20].x + 0.4, truth[20].y, truth[20].theta)
    moved = [SE2(3.0, -1.0, 0.7) @ p for p in est]
    ref_path, est_path = tmp_path / "planar_ref.tum", tmp_path / "planar_est.tum"
    write_tum(ref_path, Trajectory.from_se2(stamps, truth))
    write_tum(est_path, Trajectory.from_se2(stamps, moved))
    return est_path, ref_path, stamps, truth


def test_rpe_json_reports_the_known_step_error(spatial: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    est, ref = spatial
    assert main(["eval", "rpe", str(est), str(ref), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["pairs"] == 30 and r["delta"] == 1 and r["unit"] == "frames" and r["all_pairs"] is False
    for key in ("trans_rmse_m", "trans_mean_m", "trans_median_m", "trans_max_m"):
        assert r[key] == pytest.approx(0.05, abs=2e-6)  # TUM files keep micrometres
    for key in ("rot_rmse_deg", "rot_mean_deg", "rot_median_deg", "rot_max_deg"):
        assert r[key] == pytest.approx(2.5, abs=1e-4)


def test_rpe_units_and_text(spatial: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    est, ref = spatial
    assert main(["eval", "rpe", str(est), str(ref), "--delta", "2.0", "--unit", "s", "--json"]) == 0
    by_time = json.loads(capsys.readouterr().out)
    # 31 poses 0.25 s apart: pairs (0, 8), (8, 16), (16, 24).
    assert by_time["unit"] == "s" and by_time["delta"] == 2.0 and by_time["pairs"] == 3
    assert main(["eval", "rpe", str(est), str(ref), "--delta", "1", "--unit", "m", "--all-pairs", "--json"]) == 0
    by_path = json.loads(capsys.readouterr().out)
    assert by_path["all_pairs"] is True and by_path["pairs"] == 29  # pose i with pose i + 2
    assert main(["eval", "rpe", str(est), str(ref), "--delta", "3"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("RPE over 3 frames (consecutive pairs, 10)") and "rotation rmse" in line


def test_rpe_plot(spatial: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    est, ref = spatial
    png = tmp_path / "rpe.png"
    assert main(["eval", "rpe", str(est), str(ref), "--delta", "2", "--plot", str(png)]) == 0
    assert capsys.readouterr().out.startswith("RPE over 2 frames (consecutive pairs, 15)")
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size == (1440, 840)


def test_ate_plot_and_unchanged_json(planar: tuple[Path, Path, np.ndarray, list[SE2]], tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    est, ref, _, _ = planar
    png = tmp_path / "ate.png"
    assert main(["eval", "ate", str(est), str(ref), "--json", "--plot", str(png)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"rmse_m", "mean_m", "median_m", "max_m", "pairs", "alignment", "alignment_reason"}
    assert result["pairs"] == 40 and result["alignment"] == "se2"
    assert result["alignment_reason"] == "both trajectories are planar"
    assert 0.3 < result["max_m"] < 0.4  # the SE(2) fit spreads the outlier's 0.4 m a little
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size == (1080, 1200)


def _helix(tmp_path: Path, T_est_ref: np.ndarray) -> tuple[Path, Path]:
    """A reference climbing a helix (0.3 m of height) and the same path seen from a tilted frame."""
    k = np.arange(60)
    poses = np.stack([_T((2.0 * np.cos(0.1 * i), 2.0 * np.sin(0.1 * i), 0.005 * i), (0.0, 0.0, 5.73 * i)) for i in k])
    ref, est = tmp_path / "helix_ref.tum", tmp_path / "helix_est.tum"
    write_tum(ref, Trajectory(0.1 * k, poses))
    write_tum(est, Trajectory(0.1 * k, T_est_ref @ poses))
    return est, ref


def test_ate_aligns_3d_motion_in_se3_unless_told(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    est, ref = _helix(tmp_path, _T((1.0, -2.0, 0.5), (20.0, -10.0, 30.0)))
    assert main(["eval", "ate", str(est), str(ref), "--json"]) == 0
    auto = json.loads(capsys.readouterr().out)
    assert auto["alignment"] == "se3" and auto["rmse_m"] < 1e-5
    assert auto["alignment_reason"].startswith("the reference moves in 3D (z spans 0.295 m")
    assert main(["eval", "ate", str(est), str(ref), "--alignment", "se2", "--json"]) == 0
    forced = json.loads(capsys.readouterr().out)
    assert forced["alignment"] == "se2" and forced["alignment_reason"] == "--align se2"
    assert forced["rmse_m"] > 0.05  # a tilted frame cannot be undone in the plane
    assert main(["eval", "ate", str(est), str(ref)]) == 0
    assert capsys.readouterr().out.startswith("ATE (se3 alignment: the reference moves in 3D (z spans 0.295 m)) rmse")


def test_ate_tilt_alone_is_3d_motion(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Level positions but a rolling body (a handheld sensor at one height) also count as 3D."""
    k = np.arange(20)
    poses = np.stack([_T((0.1 * i, 0.0, 0.0), (3.0 * np.sin(i), 0.0, 0.0)) for i in k])
    path = tmp_path / "roll.tum"
    write_tum(path, Trajectory(0.1 * k, poses))
    assert main(["eval", "ate", str(path), str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["alignment"] == "se3" and result["alignment_reason"] == "the reference moves in 3D (tilts up to 3°)"


def test_relations_plot(planar: tuple[Path, Path, np.ndarray, list[SE2]], tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
    est, _, stamps, truth = planar
    lines = []
    for i in range(0, 35, 2):
        r = truth[i].between(truth[i + 3])
        lines.append(f"{stamps[i]:.6f} {stamps[i + 3]:.6f} {r.x:.6f} {r.y:.6f} 0 0 0 {r.theta:.6f}")
    lines.append("500.0 501.0 1 0 0 0 0 0")  # matches no stamp: counted missing
    rel = tmp_path / "truth.relations"
    rel.write_text("\n".join(lines) + "\n")
    png = tmp_path / "relations.png"
    assert main(["eval", "relations", str(est), str(rel), "--json", "--plot", str(png)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["used"] == 18 and result["missing"] == 1
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size == (1440, 840)


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str], expected: str) -> None:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and expected in err, err


def test_bad_input_is_one_line_and_exit_1(spatial: tuple[Path, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    est, ref = spatial
    missing = str(tmp_path / "missing.tum")
    empty = tmp_path / "empty.tum"
    empty.write_text("# stamp tx ty tz qx qy qz qw\n")
    late = tmp_path / "late.tum"
    late.write_text("\n".join(f"{1000.0 + k} 0 0 0 0 0 0 1" for k in range(5)) + "\n")
    for command in ("ate", "rpe"):
        _one_line_error(["eval", command, missing, str(ref)], capsys, "missing.tum")
        _one_line_error(["eval", command, str(est), str(empty)], capsys, "no poses")
        _one_line_error(["eval", command, str(late), str(ref)], capsys, "no stamps agree")
    _one_line_error(["eval", "relations", missing, str(ref)], capsys, "missing.tum")
    _one_line_error(["eval", "relations", str(est), missing], capsys, "missing.tum")
    far = tmp_path / "far.relations"
    far.write_text("900 901 1 0 0 0 0 0\n")
    _one_line_error(["eval", "relations", str(est), str(far)], capsys, "none of the 1 relations")
    _one_line_error(["eval", "rpe", str(est), str(ref), "--unit", "deg"], capsys, "--unit must be")
    _one_line_error(["eval", "rpe", str(est), str(ref), "--delta", "99"], capsys, "no pose pair")
    _one_line_error(["eval", "ate", str(est), str(ref), "--align", "se3", "--plot", str(tmp_path / "no" / "a.png")],
                    capsys, "cannot write the plot")


def test_loading_the_commands_does_not_import_matplotlib() -> None:
    code = ("import sys; from lidarslam.cli.main import load_commands; load_commands(); "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
