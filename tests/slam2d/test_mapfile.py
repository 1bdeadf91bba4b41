"""The saved 2D map (map2d.npz): a round trip on a simulated run, one-line errors for every bad folder or
file, and the ``slam2d`` command writing a map that loads back with the graph's keyframe poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.main import main
from lidarslam.errors import SlamError
from lidarslam.io.carmen import write_carmen
from lidarslam.io.g2o import read_g2o
from lidarslam.io.tum import read_tum
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.mapfile import MAP2D_FILE, MAP2D_FORMAT_VERSION, load_map2d
from lidarslam.types import LaserScan
from map_archive_edits import Change, damaged, damages, drop, foreign, header, non_finite, rewritten, set_array


@pytest.fixture(scope="module")
def office_scans() -> list[LaserScan]:
    return simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(60), np.random.default_rng(4))


@pytest.fixture(scope="module")
def slam(office_scans: list[LaserScan]) -> Slam2D:
    slam = Slam2D(Slam2DConfig())
    for scan in office_scans:
        slam.add_scan(scan)
    slam.finish()
    return slam


@pytest.fixture(scope="module")
def saved(slam: Slam2D, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("map") / "run"
    assert slam.saved_map().save(folder) == folder / MAP2D_FILE
    return folder


def test_round_trip_keeps_every_keyframe_edge_and_the_config(slam: Slam2D, saved: Path) -> None:
    loaded = load_map2d(saved)
    assert loaded.version == MAP2D_FORMAT_VERSION
    assert loaded.config == slam.config.to_dict()
    assert loaded.slam2d_config() == slam.config
    assert len(loaded.keyframes) == len(slam.keyframes) > 3
    assert loaded.keyframe_poses() == slam.keyframe_poses()
    for mine, kf in zip(loaded.keyframes, slam.keyframes, strict=True):
        assert (mine.scan_index, mine.stamp) == (kf.scan_index, kf.stamp)
        np.testing.assert_array_equal(mine.points, kf.points)
        np.testing.assert_array_equal(mine.normals, kf.normals)
        np.testing.assert_array_equal(mine.full_points, kf.full_points)
        np.testing.assert_array_equal(mine.laser_origin, kf.laser_origin)
    edges = slam.graph_edges()
    assert len(loaded.edges) == len(edges)
    for mine, edge in zip(loaded.edges, edges, strict=True):
        assert (mine.i, mine.j, mine.T_i_j, mine.kind, mine.robust_k) == (edge.i, edge.j, edge.T_i_j, edge.kind,
                                                                          edge.robust_k)  # fmt: skip
        np.testing.assert_array_equal(mine.information, edge.information)


def test_world_points_are_the_keyframe_points_at_their_poses(slam: Slam2D, saved: Path) -> None:
    loaded = load_map2d(saved)
    points = loaded.world_points()
    assert points.shape == (sum(len(kf.points) for kf in slam.keyframes), 2)
    first = slam.keyframes[0]
    np.testing.assert_allclose(points[: len(first.points)], slam.keyframe_poses()[0].apply(first.points))
    # the point map (voxel-thinned) lies on the same walls
    gaps = np.min(np.linalg.norm(slam.point_map()[:, None, :] - points[None, ::7, :], axis=2), axis=1)
    assert np.median(gaps) < 0.2


def test_a_slam_without_keyframes_has_no_map() -> None:
    with pytest.raises(SlamError, match="no keyframes"):
        Slam2D().saved_map()


# ---------------------------------------------------------------- bad folders and files


REWRITES: dict[str, tuple[Change, str]] = {
    "foreign npz": (foreign, "not a lidarslam 2D map"),
    "foreign header": (header(format="someone.else"), "not a lidarslam 2D map"),
    "header not json": (set_array("header", np.array("{nope")), "malformed field 'header'"),
    "newer version": (header(version=MAP2D_FORMAT_VERSION + 1), "newer than this lidarslam reads"),
    "older version": (header(version=0), "unknown map format version 0"),
    "version not int": (header(version="1"), "malformed field 'version'"),
    "no config": (
        set_array("header", np.array(json.dumps({"format": "lidarslam.map2d", "version": 1}))),
        "missing field 'config'",
    ),
    "bad config": (header(config={"frontend": {"nope": 1}}), "malformed field 'config'.*unknown field"),
    "missing poses": (drop("kf_pose"), "missing field 'kf_pose'"),
    "missing edges": (drop("edge_information"), "missing field 'edge_information'"),
    "poses of the wrong shape": (
        set_array("kf_pose", lambda a: a[:, :2]),
        "malformed field 'kf_pose': expected floats of shape",
    ),
    "poses as text": (set_array("kf_pose", lambda a: a.astype(str)), "malformed field 'kf_pose'"),
    "non-finite points": (set_array("kf_points", non_finite), "malformed field 'kf_points'.*non-finite"),
    "bad offsets": (set_array("kf_points_offsets", lambda a: a[::-1].copy()), "malformed field 'kf_points_offsets'"),
    "edge to no keyframe": (set_array("edge_ij", lambda a: a + 1000), "malformed field 'edge_ij'"),
    "no keyframes": (set_array("kf_scan_index", np.zeros(0, dtype=np.int64)), "holds no keyframes"),
}


@pytest.mark.parametrize("case", sorted(REWRITES))
def test_a_foreign_or_malformed_map_is_a_one_line_error(saved: Path, tmp_path: Path, case: str) -> None:
    change, message = REWRITES[case]
    folder = rewritten(saved, tmp_path / "bad", MAP2D_FILE, change)
    _assert_one_line_error(folder, message, folder / MAP2D_FILE)


DAMAGES = damages(b"VERTEX_SE2 0 0 0 0\n")


@pytest.mark.parametrize("case", sorted(DAMAGES))
def test_a_damaged_file_is_a_one_line_error(saved: Path, tmp_path: Path, case: str) -> None:
    damage, message = DAMAGES[case]
    folder = damaged(saved, tmp_path / "bad", MAP2D_FILE, damage)
    _assert_one_line_error(folder, message, folder / MAP2D_FILE)


def test_a_missing_folder_or_file_is_a_one_line_error(tmp_path: Path) -> None:
    _assert_one_line_error(tmp_path / "absent", "no such folder", tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    _assert_one_line_error(tmp_path / "file", "not a folder", tmp_path / "file")
    (tmp_path / "empty").mkdir()
    _assert_one_line_error(tmp_path / "empty", "no such file", tmp_path / "empty" / MAP2D_FILE)


def _assert_one_line_error(folder: Path, message: str, names: Path) -> None:
    with pytest.raises(SlamError, match=message) as caught:
        load_map2d(folder)
    text = str(caught.value)
    assert "\n" not in text and text.startswith(str(names)), text


# ---------------------------------------------------------------- the command


def test_slam2d_writes_a_map_that_loads_back(office_scans: list[LaserScan], tmp_path: Path) -> None:
    log = tmp_path / "office.log"
    write_carmen(log, office_scans)
    out = tmp_path / "out"
    assert main(["slam2d", str(log), "--out", str(out), "--json"]) == 0
    assert (out / MAP2D_FILE).is_file()
    loaded = load_map2d(out)
    graph_poses, graph_edges = read_g2o(out / "graph.g2o")
    assert len(loaded.keyframes) == len(graph_poses) and len(loaded.edges) == len(graph_edges)
    for mine, theirs in zip(loaded.keyframe_poses(), graph_poses, strict=True):
        np.testing.assert_allclose(mine.as_vector(), theirs.as_vector(), atol=1e-8)
    trajectory = read_tum(out / "trajectory.tum").to_se2()  # every scan is used: scan index = row
    for kf in loaded.keyframes:
        np.testing.assert_allclose(kf.pose.as_vector(), trajectory[kf.scan_index].as_vector(), atol=1e-6)
    assert loaded.config == json.loads((out / "config.json").read_text())
