"""lidarslam bench trapezoid --refine: both protocols, the JSON keys of the pairwise rows unchanged."""

from __future__ import annotations

import json

import pytest

from lidarslam.cli.main import main


def test_bench_trapezoid_refine_json(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["bench", "trapezoid", "--seed", "0", "--methods", "features", "--refine", "--json"])
    out = capsys.readouterr().out
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]
    assert [(r["method"], r["protocol"]) for r in rows] == [
        ("ground_truth", "pairwise"), ("features", "pairwise"), ("features", "pose_graph"),
    ]  # fmt: skip
    for r in rows:
        assert {"method", "mean_rel_err", "max_rel_err", "median_ms", "total_ms", "seed"} <= set(r)
        assert 0.0 <= r["mean_rel_err"] <= r["max_rel_err"]
    assert rows[2]["total_ms"] > rows[1]["total_ms"]
    code = main(["bench", "trapezoid", "--seed", "0", "--methods", "features", "--refine", "--refine-by", "virtual"])
    text = capsys.readouterr().out
    assert code == 0 and "pairwise" in text and "virtual scan" in text
    code = main(["bench", "trapezoid", "--methods", "features", "--refine", "--refine-by", "magic"])
    assert code == 1 and "--refine-by" in capsys.readouterr().err
