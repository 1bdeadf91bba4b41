"""CLI smoke matrix: lidarslam match, bench match, bench trapezoid."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

BENCH_KEYS = {"method", "pairs", "median_trans_err_m", "p90_trans_err_m", "median_rot_err_deg", "success_rate",
              "feature_err_mean_m", "feature_err_max_m", "median_ms", "p90_ms"}  # fmt: skip


@pytest.fixture(scope="module")
def office_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The same simulated SICK office log twice: once named like a corrected log (poses are a reference),
    once plain (poses count as odometry only)."""
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(6), np.random.default_rng(5),
                              with_odometry=False)  # fmt: skip
    d = tmp_path_factory.mktemp("logs")
    corrected, plain = d / "office-corrected.log", d / "office.log"
    write_carmen(corrected, scans)
    write_carmen(plain, scans)
    return corrected, plain


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("method", ["features", "icp", "plicp", "csm"])
def test_match_json_on_a_corrected_log(office_logs: tuple[Path, Path], method: str,
                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    code, out, err = run(["match", str(office_logs[0]), "--pair", "1", "2", "--method", method, "--json",
                          "--noise-xy", "0.05", "--noise-theta", "2"], capsys)  # fmt: skip
    assert code == 0, err
    obj = json.loads(out)
    for key in ("T_ref_cur", "covariance", "iterations", "converged", "degenerate", "ms", "reference"):
        assert key in obj
    assert obj["reference_kind"] == "corrected"
    assert np.asarray(obj["covariance"]).shape == (3, 3)
    assert obj["trans_err_m"] < 0.05 and obj["rot_err_deg"] < 1.0


def test_match_text_and_plot(office_logs: tuple[Path, Path], tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    png = tmp_path / "match.png"
    code, out, err = run(["match", str(office_logs[1]), "--pair", "0", "1", "--plot", str(png)], capsys)
    assert code == 0, err
    assert "T_ref_cur" in out and "odometry (not a ground truth)" in out
    assert png.exists() and png.stat().st_size > 10_000


def test_match_bad_pair_is_one_line_error(office_logs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["match", str(office_logs[1]), "--pair", "0", "99"], capsys)
    assert code == 1 and err.startswith("error: ") and "out of range" in err and err.count("\n") == 1


def test_bench_match_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["bench", "match", "sim:office", "--pairs", "3", "--methods", "features,icp", "--json"],
                         capsys)  # fmt: skip
    assert code == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["method"] for r in rows] == ["features", "icp"]
    for r in rows:
        assert set(r) >= BENCH_KEYS
        assert r["pairs"] == 3 and 0.0 <= r["success_rate"] <= 1.0


def test_bench_match_odometry_log_table_and_plot(office_logs: tuple[Path, Path], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    png = tmp_path / "bench.png"
    code, out, err = run(["bench", "match", str(office_logs[1]), "--pairs", "2", "--methods", "features",
                          "--plot", str(png)], capsys)  # fmt: skip
    assert code == 0, err
    assert "features" in out and "odometry" in out
    assert png.exists()
    code, out, _ = run(["bench", "match", str(office_logs[1]), "--pairs", "2", "--methods", "features", "--json"],
                       capsys)  # fmt: skip
    row = json.loads(out)
    assert row["median_trans_err_m"] is None and row["feature_err_mean_m"] is not None


def test_bench_trapezoid_json_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "trapezoid.png"
    code, out, err = run(["bench", "trapezoid", "--seed", "1", "--methods", "features", "--json", "--plot", str(png)],
                         capsys)  # fmt: skip
    assert code == 0, err
    assert png.exists()
    rows = {json.loads(line)["method"]: json.loads(line) for line in out.splitlines()}
    assert set(rows) == {"ground_truth", "features"}
    for r in rows.values():
        assert {"method", "mean_rel_err", "max_rel_err"} <= set(r)
        assert 0.0 <= r["mean_rel_err"] <= r["max_rel_err"]


def test_unknown_method_and_sim_world(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["bench", "match", "sim:office", "--methods", "ndt"], capsys)
    assert code == 1 and "unknown method" in err
    code, _, err = run(["bench", "match", "sim:moon"], capsys)
    assert code == 1 and err.startswith("error: ")


def test_corrupt_file_is_one_line_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "broken.log"
    bad.write_text("FLASER 361 1.0 2.0 nonsense\n", encoding="ascii")
    proc = subprocess.run([sys.executable, "-m", "lidarslam.cli.main", "match", str(bad), "--pair", "0", "1"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert "Traceback" not in proc.stderr and str(bad) in proc.stderr
