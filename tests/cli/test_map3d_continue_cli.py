"""``lidarslam map3d CAPTURE --continue DIR --out OUT``: a second synthetic session, started elsewhere in the room,
extends the first one's map, and a folder without map3d.npz is one line and exit 1, through the installed entry
point (a subprocess); a damaged map file, a capture of another place and options that do not go with ``--continue``
are one line and exit 1 too (in process: the same ``main``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.depth3d.mapfile import MAP3D_FILE, load_map3d
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.stray import write_stray
from lidarslam.io.tum import read_tum
from lidarslam.sim.depth_camera import BoxScene, box_room, render_depth, sweep_trajectory, synthetic_frames
from lidarslam.types.depth import DepthFrame

LIDARSLAM = Path(sys.executable).parent / "lidarslam"
SHAPE = (96, 128)
K = np.array([[0.8 * 128, 0.0, 64.0], [0.0, 0.8 * 128, 48.0], [0.0, 0.0, 1.0]])


def lidarslam(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(LIDARSLAM), *map(str, args)], capture_output=True, text=True, timeout=300)


def walked_back(n: int, *, seed: int, scene: BoxScene | None = None) -> list[DepthFrame]:
    """The first session's sweep walked the other way, from its end, stamps from 0 again."""
    rng = np.random.default_rng(seed)
    return [DepthFrame(render_depth(scene or box_room(), K, T, SHAPE, noise_m=0.002, rng=rng), K, k / 30.0, k,
                       np.full(SHAPE, 2, np.uint8), T) for k, T in enumerate(sweep_trajectory(n)[::-1])]  # fmt: skip


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Trajectory]:
    """(the first session's run folder, the second capture, its true poses in the map's frame)."""
    d = tmp_path_factory.mktemp("continue3d")
    first = synthetic_frames(40, shape=SHAPE, noise_m=0.002, seed=1)
    write_stray(d / "first", first, color_size=(1920, 1440))
    assert main(["map3d", str(d / "first"), "--out", str(d / "map"), "--json"]) == 0
    second = walked_back(30, seed=7)
    write_stray(d / "second", second, color_size=(1920, 1440))
    assert first[0].T_world_camera is not None
    T_map_world = se3_inverse(first[0].T_world_camera)
    truth = Trajectory(np.array([f.stamp for f in second]), np.stack([T_map_world @ f.T_world_camera for f in second]))
    return d / "map", d / "second", truth


def test_a_second_session_extends_the_map(sessions: tuple[Path, Path, Trajectory], tmp_path: Path) -> None:
    map_dir, second, truth = sessions
    out = tmp_path / "both"
    done = lidarslam("map3d", second, "--continue", map_dir, "--out", out)
    assert done.returncode == 0, done.stderr
    assert f"continued {map_dir}" in done.stdout and str(out) in done.stdout
    for name in ("trajectory.tum", "map.ply", "map3d.npz", "metrics.json", "config.json", "reference.tum"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    c = metrics["continued"]
    assert c["map"] == str(map_dir) and c["first_localized_frame"] <= 2 and c["session"] == 1
    saved, both = load_map3d(map_dir), load_map3d(out)
    assert both.sessions == 2 and len(both.keyframes) > len(saved.keyframes) == c["saved_keyframes"]
    est = read_tum(out / "trajectory.tum")
    assert len(est) == 30 - c["first_localized_frame"] and metrics["lost_frames"] == 0
    assert ate(est, truth, alignment="none").rmse_m < 0.03  # in the first session's frame, unaligned
    assert not (map_dir / "localization.json").exists() and load_map3d(map_dir).sessions == 1  # the map is left


def test_a_folder_without_its_map_file_is_one_line(sessions: tuple[Path, Path, Trajectory], tmp_path: Path) -> None:
    map_dir, second, _ = sessions
    bare = tmp_path / "old-run"
    bare.mkdir()
    for name in ("map.ply", "config.json", "trajectory.tum"):
        (bare / name).write_bytes((map_dir / name).read_bytes())
    done = lidarslam("map3d", second, "--continue", bare, "--out", tmp_path / "out")
    err = done.stderr.strip()
    assert done.returncode == 1 and "\n" not in err and err.startswith("error: ")
    assert str(bare / MAP3D_FILE) in err and "no such file" in err
    assert not (tmp_path / "out").exists()


def one_line_error(args: list[str | Path], capsys: pytest.CaptureFixture[str]) -> str:
    """``lidarslam ARGS`` in process: exit 1 and one line on stderr, returned."""
    assert main([str(a) for a in args]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    return err


def test_a_damaged_map_file_is_one_line(sessions: tuple[Path, Path, Trajectory], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    map_dir, second, _ = sessions
    (tmp_path / "cut").mkdir()
    data = (map_dir / MAP3D_FILE).read_bytes()
    (tmp_path / "cut" / MAP3D_FILE).write_bytes(data[: len(data) // 3])
    err = one_line_error(["map3d", second, "--continue", tmp_path / "cut", "--out", tmp_path / "out"], capsys)
    assert str(tmp_path / "cut" / MAP3D_FILE) in err and "truncated or corrupt" in err
    assert not (tmp_path / "out").exists()


def test_a_capture_of_another_place_is_refused(sessions: tuple[Path, Path, Trajectory], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    map_dir, _, _ = sessions
    # a bare hall 40 m across: its walls beyond the depth's range (the global step on another place costs 10-40 s
    # here; tests/depth3d/test_continue3d.py refuses one)
    hall = BoxScene(np.array([[-20.0, -20.0, -20.0], [20.0, 20.0, 20.0]]))
    write_stray(tmp_path / "hall", walked_back(4, seed=2, scene=hall), color_size=(1920, 1440))
    err = one_line_error(["map3d", tmp_path / "hall", "--continue", map_dir, "--out", tmp_path / "out",
                          "--localize-within", "2"], capsys)  # fmt: skip
    assert "not localized in the map within its first 2 frames" in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("extra", [["--map", "MAP"], ["--backend", "open3d-p2p"], ["--config", "MAP/config.json"]])
def test_options_that_do_not_go_with_continue_are_one_line(sessions: tuple[Path, Path, Trajectory], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str],
                                                           extra: list[str]) -> None:  # fmt: skip
    map_dir, second, _ = sessions
    args = [a.replace("MAP", str(map_dir)) for a in extra]
    err = one_line_error(["map3d", second, "--continue", map_dir, "--out", tmp_path / "out", *args], capsys)
    assert err.startswith(f"error: {extra[0]}")
