"""The map gallery: small grey PNGs in which a wall one cell thick survives the shrinking."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lidarslam.slam2d.grid import OccupancyGrid
from lidarslam.viz.map_gallery import MapPanel, plot_map_gallery


def _room(size_cells: int = 2000, wall_col: int = 1001) -> OccupancyGrid:
    """100 m of free floor (5 cm cells) crossed by one vertical wall one cell thick."""
    log_odds = np.full((size_cells // 4, size_cells), -1.0, dtype=np.float32)
    log_odds[:, wall_col] = 2.0
    log_odds[:, :50] = 0.0  # an unobserved strip
    return OccupancyGrid(log_odds, 0.05, (0.0, 0.0))


def test_the_gallery_is_one_grey_channel_of_the_requested_width_and_keeps_thin_walls(tmp_path: Path) -> None:
    grid = _room()
    out = plot_map_gallery(tmp_path / "g.png", [MapPanel("a", grid), MapPanel("b", grid), MapPanel("c", grid)],
                           title="room", width_px=600)  # fmt: skip
    img = Image.open(out)
    assert img.mode in ("L", "P") and img.width == 600
    assert out.stat().st_size < 150_000
    grey = np.asarray(img.convert("L"), dtype=float)
    # 2000 cells over ~300 pixels: the wall must still show as a dark column in both panels of the top row
    dark_cols = np.nonzero((grey < 60).mean(axis=0) > 0.1)[0]
    assert np.any(dark_cols < 300) and np.any(dark_cols >= 300)
    assert np.any(np.abs(grey - 127) < 20)  # unobserved cells are mid grey


def test_end_points_are_drawn_black(tmp_path: Path) -> None:
    free = OccupancyGrid(np.full((200, 400), -1.0, dtype=np.float32), 0.05, (0.0, 0.0))
    points = np.column_stack((np.full(500, 10.0), np.linspace(0.0, 9.9, 500)))  # a wall at x = 10 m
    plain = np.asarray(Image.open(plot_map_gallery(tmp_path / "a.png", [MapPanel("", free)])).convert("L"))
    drawn = np.asarray(Image.open(plot_map_gallery(tmp_path / "b.png", [MapPanel("", free, points)])).convert("L"))
    assert (drawn < 60).sum() > (plain < 60).sum() + 100


def test_no_panel_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one panel"):
        plot_map_gallery(tmp_path / "x.png", [])


def test_a_map_that_ran_away_gets_its_own_extent_and_the_others_keep_theirs(tmp_path: Path) -> None:
    small = OccupancyGrid(np.full((100, 200), -1.0, dtype=np.float32), 0.05, (0.0, 0.0))  # 10 m x 5 m, all free
    huge = OccupancyGrid(np.full((100, 200), -1.0, dtype=np.float32), 1.0, (-50.0, -20.0))  # 200 m x 100 m
    panels = [MapPanel("ref", small), MapPanel("a", small), MapPanel("b", small), MapPanel("c", huge)]
    grey = np.asarray(Image.open(plot_map_gallery(tmp_path / "g.png", panels, width_px=400)).convert("L"), float)
    top_left = grey[: grey.shape[0] // 2, :200]
    assert (top_left > 200).mean() > 0.5  # the small map fills its panel (on the huge one's extent: ~0.3 %)
