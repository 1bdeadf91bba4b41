"""Start-up: ``lidarslam --help`` (which loads every command module) imports typer and the CLI's own modules, not
the libraries the commands run; a command imports what it runs and nothing of the others. Importing the
benchmarks for ``match`` once cost every command, ``--help`` included, about a second (numba, scipy)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.io.carmen import write_carmen
from lidarslam.sim import sensors, simulate_sequence, worlds

# what the commands import when they run, and --help must not (each of these cost 0.1-1 s to import)
HEAVY = ("numpy", "scipy", "numba", "llvmlite", "open3d", "gtsam", "small_gicp", "matplotlib", "fastapi", "uvicorn",
         "sqlalchemy", "httpx", "rich", "rosbags", "PIL", "mcap", "foxglove", "laspy", "trimesh", "cv2")

PROBE = """
import contextlib, io, json, sys
from lidarslam.cli.main import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(sys.argv[1:])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def imported_by(args: list[str]) -> tuple[int, list[str]]:
    """(exit code, every module in sys.modules) after ``lidarslam ARGS`` in a fresh interpreter."""
    proc = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=300,
                          check=True)  # fmt: skip
    out = json.loads(proc.stdout.splitlines()[-1])
    return out["code"], out["modules"]


def packages(modules: list[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


@pytest.mark.parametrize("args", [["--help"], ["bench", "match", "--help"]])  # every command module is loaded
def test_help_imports_no_heavy_library(args: list[str]) -> None:
    code, modules = imported_by(args)
    assert code == 0
    assert sorted(packages(modules) & set(HEAVY)) == []
    ours = [m for m in modules if m.split(".")[0] == "lidarslam" and m.split(".")[1:2] not in ([], ["cli"])]
    assert ours == ["lidarslam.errors"], "beyond the CLI's modules --help imports only the exceptions"


def test_slam2d_imports_no_other_command_s_libraries(tmp_path: Path) -> None:
    log = tmp_path / "office.log"
    write_carmen(log, simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(8),
                                        np.random.default_rng(0)))  # fmt: skip
    code, modules = imported_by(["slam2d", str(log), "--out", str(tmp_path / "run"), "--json"])
    assert code == 0 and (tmp_path / "run" / "metrics.json").is_file()
    assert {"numba", "scipy", "lidarslam"} <= packages(modules)  # the probe does see what a command imports
    others = ("open3d", "small_gicp", "matplotlib", "fastapi", "uvicorn", "sqlalchemy", "httpx", "laspy", "trimesh")
    assert sorted(packages(modules) & set(others)) == []
    unrelated = ("eval", "viz", "service", "depth3d")  # the benchmarks and metrics, plots, the service, 3D
    assert [m for m in modules if m.startswith("lidarslam.") and m.split(".")[1] in unrelated] == []
