"""The saved 3D map (map3d.npz): a round trip on a mapped synthetic sweep, one-line errors for every bad folder
or file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig, config_to_dict, for_backend
from lidarslam.depth3d.mapfile import MAP3D_FILE, MAP3D_FORMAT_VERSION, SavedMap3D, load_map3d
from lidarslam.depth3d.mapper import Mapper3D, make_mapper
from lidarslam.depth3d.pose_graph import Edge
from lidarslam.errors import DepthError
from lidarslam.sim.depth_camera import synthetic_frames
from map_archive_edits import Change, damaged, damages, drop, foreign, header, non_finite, rewritten, set_array


@pytest.fixture(scope="module")
def mapper() -> Mapper3D:
    mapper = Mapper3D(MapperConfig())
    for frame in synthetic_frames(24, noise_m=0.002, seed=1):
        mapper.add_frame(frame)
    mapper.finish()
    return mapper


@pytest.fixture(scope="module")
def with_loop(mapper: Mapper3D) -> SavedMap3D:
    """The run's map with one loop edge more (a short sweep closes none), so both edge kinds are saved."""
    saved = mapper.saved_map()
    loop = Edge(0, 5, saved.keyframes[5].T_world_camera.copy(), np.full(6, 0.02), loop=True)
    return dataclasses.replace(saved, edges=(*saved.edges, loop))


@pytest.fixture(scope="module")
def saved(with_loop: SavedMap3D, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("map") / "run"
    assert with_loop.save(folder) == folder / MAP3D_FILE
    return folder


def test_round_trip_keeps_every_keyframe_edge_and_the_config(mapper: Mapper3D, with_loop: SavedMap3D,
                                                             saved: Path) -> None:  # fmt: skip
    loaded = load_map3d(saved)
    assert loaded.version == MAP3D_FORMAT_VERSION and loaded.sessions == 1
    assert loaded.config == config_to_dict(mapper.config) and loaded.mapper_config() == mapper.config
    assert len(loaded.keyframes) == len(mapper.keyframes) > 5
    for mine, kf in zip(loaded.keyframes, mapper.keyframes, strict=True):
        assert (mine.frame_index, mine.stamp, mine.scale, mine.session) == (kf.frame_index, kf.stamp, kf.scale, 0)
        for name in ("T_world_camera", "points", "map_points", "depth", "K"):
            mine_a, kf_a = getattr(mine, name), getattr(kf, name)
            assert mine_a.dtype == kf_a.dtype and mine_a.shape == kf_a.shape
            np.testing.assert_array_equal(mine_a, kf_a)
    assert len(loaded.edges) == len(with_loop.edges) == len(mapper.edges) + 1
    assert [e.loop for e in loaded.edges] == [False] * len(mapper.edges) + [True]
    for mine_e, edge in zip(loaded.edges, with_loop.edges, strict=True):
        assert (mine_e.i, mine_e.j, mine_e.loop) == (edge.i, edge.j, edge.loop)
        np.testing.assert_array_equal(mine_e.T_i_j, edge.T_i_j)
        np.testing.assert_array_equal(mine_e.sigmas, edge.sigmas)


def test_the_saved_map_is_the_mappers_map(mapper: Mapper3D, saved: Path) -> None:
    loaded = load_map3d(saved)
    np.testing.assert_array_equal(loaded.keyframe_poses(), np.stack([kf.T_world_camera for kf in mapper.keyframes]))
    assert loaded.world_map_points().shape == (sum(len(kf.map_points) for kf in mapper.keyframes), 3)
    rebuilt = Mapper3D(loaded.mapper_config())
    rebuilt.keyframes = list(loaded.keyframes)
    np.testing.assert_array_equal(rebuilt.map_points(), mapper.map_points())


def test_a_mapper_without_keyframes_or_in_seed_mode_has_no_map() -> None:
    with pytest.raises(DepthError, match="no keyframes"):
        Mapper3D().saved_map()
    seed = make_mapper(for_backend("seed"))
    seed.add_frame(synthetic_frames(1)[0])
    with pytest.raises(DepthError, match="no keyframes"):
        seed.saved_map()


# ---------------------------------------------------------------- bad folders and files


def _kind(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[-1] = "teleport"
    return a


REWRITES: dict[str, tuple[Change, str]] = {
    "foreign npz": (foreign, "not a lidarslam 3D map"),
    "a 2D map": (header(format="lidarslam.map2d"), "not a lidarslam 3D map"),
    "header not json": (set_array("header", np.array("{nope")), "malformed field 'header'"),
    "newer version": (header(version=MAP3D_FORMAT_VERSION + 1), "newer than this lidarslam reads"),
    "older version": (header(version=0), "unknown map format version 0"),
    "version not int": (header(version="1"), "malformed field 'version'"),
    "no config": (set_array("header", np.array(json.dumps({"format": "lidarslam.map3d", "version": 1}))),
                  "missing field 'config'"),
    "bad config": (header(config={"keyframes": {"nope": 1}}), "malformed field 'config'"),
    "config not a mapping": (header(config=[1, 2]), "malformed field 'config'"),
    "missing poses": (drop("kf_pose"), "missing field 'kf_pose'"),
    "missing depth": (drop("kf_depth"), "missing field 'kf_depth'"),
    "missing edges": (drop("edge_sigmas"), "missing field 'edge_sigmas'"),
    "poses of the wrong shape": (set_array("kf_pose", lambda a: a[:, :3]),
                                 "malformed field 'kf_pose': expected floats"),
    "poses as text": (set_array("kf_pose", lambda a: a.astype(str)), "malformed field 'kf_pose'"),
    "non-finite points": (set_array("kf_map_points", non_finite), "malformed field 'kf_map_points'.*non-finite"),
    "bad offsets": (set_array("kf_points_offsets", lambda a: a[::-1].copy()), "malformed field 'kf_points_offsets'"),
    "depth cut short": (set_array("kf_depth", lambda a: a[:-5]), "malformed field 'kf_depth'"),
    "edge to no keyframe": (set_array("edge_ij", lambda a: a + 1000), "malformed field 'edge_ij'"),
    "zero sigma": (set_array("edge_sigmas", lambda a: a * 0), "malformed field 'edge_sigmas'"),
    "unknown edge kind": (set_array("edge_kind", _kind), "malformed field 'edge_kind'.*teleport"),
    "negative session": (set_array("kf_session", lambda a: a - 1), "malformed field 'kf_session'"),
    "no keyframes": (set_array("kf_frame_index", np.zeros(0, dtype=np.int64)), "holds no keyframes"),
}


def _assert_one_line_error(folder: Path, message: str, named: Path) -> None:
    with pytest.raises(DepthError, match=message) as info:
        load_map3d(folder)
    text = str(info.value)
    assert "\n" not in text and text.startswith(str(named))


@pytest.mark.parametrize("case", sorted(REWRITES))
def test_a_foreign_or_malformed_map_is_a_one_line_error(saved: Path, tmp_path: Path, case: str) -> None:
    change, message = REWRITES[case]
    folder = rewritten(saved, tmp_path / "bad", MAP3D_FILE, change)
    _assert_one_line_error(folder, message, folder / MAP3D_FILE)


DAMAGES = damages(b"ply\nformat ascii 1.0\n")


@pytest.mark.parametrize("case", sorted(DAMAGES))
def test_a_damaged_file_is_a_one_line_error(saved: Path, tmp_path: Path, case: str) -> None:
    damage, message = DAMAGES[case]
    folder = damaged(saved, tmp_path / "bad", MAP3D_FILE, damage)
    _assert_one_line_error(folder, message, folder / MAP3D_FILE)


def test_a_missing_folder_or_file_is_a_one_line_error(tmp_path: Path) -> None:
    _assert_one_line_error(tmp_path / "absent", "no such folder", tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    _assert_one_line_error(tmp_path / "file", "not a folder", tmp_path / "file")
    (tmp_path / "empty").mkdir()
    _assert_one_line_error(tmp_path / "empty", "no such file", tmp_path / "empty" / MAP3D_FILE)
