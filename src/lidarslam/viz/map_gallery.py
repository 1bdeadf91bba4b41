"""Occupancy maps of one log side by side (a reference map beside ours under each condition), small grey PNGs."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MapPanel:
    """One map of a gallery: ``grid`` has ``log_odds`` (H, W), ``resolution_m`` and ``origin`` (x, y) metres;
    ``end_points`` (N, 2) world metres, the beam end points, are drawn black over it when given (on sparse
    scans the ray-cast grid keeps few of a wall's cells occupied; the end points draw every wall, every copy)."""

    title: str
    grid: Any
    end_points: NDArray[np.float64] | None = None


OWN_EXTENT_FACTOR = 3.0  # a panel this many times the median panel's size is drawn on its own extent


def plot_map_gallery(
    path: str | Path, panels: Sequence[MapPanel], *, title: str = "", width_px: int = 800, columns: int = 2
) -> Path:
    """Write the panels as one greyscale PNG ``width_px`` wide, ``columns`` maps a row, all on one extent
    and scale (the union of the grids' extents, so the maps must share a frame to compare), but for a map
    more than ``OWN_EXTENT_FACTOR`` times the median one's size, drawn on its own and said so. Occupied is
    black (a block of cells shown as one pixel is black when any of its cells is), free white, unobserved
    mid grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    if not panels:
        raise ValueError("plot_map_gallery needs at least one panel")
    extents = [_extent(p.grid) for p in panels]
    # A map that ran away (many times the others' size) gets its own extent: on the shared one every other
    # map would shrink to a few pixels.
    size = np.array([max(e[1] - e[0], e[3] - e[2]) for e in extents])
    own = size > OWN_EXTENT_FACTOR * float(np.median(size))
    shared = [e for e, alone in zip(extents, own, strict=True) if not alone]
    x0, x1 = min(e[0] for e in shared), max(e[1] for e in shared)
    y0, y1 = min(e[2] for e in shared), max(e[3] for e in shared)
    cols = min(columns, len(panels))
    rows = math.ceil(len(panels) / cols)
    dpi, title_in, panel_title_in = 100, (0.3 if title else 0.05), 0.25
    panel_w = width_px / dpi / cols
    panel_h = panel_w * (y1 - y0) / max(x1 - x0, 1e-9)
    fig_h = title_in + rows * (panel_h + panel_title_in)
    fig = plt.figure(figsize=(width_px / dpi, fig_h), dpi=dpi)
    if title:
        fig.text(0.5, 1.0 - 0.5 * title_in / fig_h, title, ha="center", va="center", fontsize=9)
    for k, panel in enumerate(panels):
        row, col = divmod(k, cols)
        bottom = fig_h - title_in - (row + 1) * (panel_h + panel_title_in)
        ax = fig.add_axes((col / cols + 0.004, bottom / fig_h, 1.0 / cols - 0.008, panel_h / fig_h))
        # At most one block of cells per display pixel, a block black when any of its cells is: a wall one
        # cell thick stays visible in a shrunk map (resampling would drop whole rows and columns of cells).
        pixels = width_px * (1.0 / cols - 0.008)
        px0, px1, py0, py1 = _own_view(extents[k], (x1 - x0) / (y1 - y0)) if own[k] else (x0, x1, y0, y1)
        block = max(1, math.ceil((px1 - px0) / panel.grid.resolution_m / pixels))
        ax.imshow(_shown(panel, block), cmap="gray", origin="lower", vmin=0.0, vmax=1.0,
                  extent=_block_extent(panel.grid, block), interpolation="nearest")  # fmt: skip
        ax.set_xlim(px0, px1)
        ax.set_ylim(py0, py1)
        ax.set_facecolor((0.5, 0.5, 0.5))
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_linewidth(0.4)
        ax.set_title(panel.title + (f" (own scale: {size[k]:.0f} m across)" if own[k] else ""), fontsize=7, pad=3)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    buf.seek(0)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Grey levels only: one channel, a 16-level palette (a map is black, white and one grey).
    Image.open(buf).convert("L").quantize(16).save(out, optimize=True)
    return out


def _own_view(extent: tuple[float, float, float, float], aspect: float) -> tuple[float, float, float, float]:
    """``extent`` widened to the shared panels' width / height ``aspect``, about its centre."""
    x0, x1, y0, y1 = extent
    w, h = max(x1 - x0, (y1 - y0) * aspect), max(y1 - y0, (x1 - x0) / aspect)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - 0.5 * w, cx + 0.5 * w, cy - 0.5 * h, cy + 0.5 * h


def _shown(panel: MapPanel, block: int) -> np.ndarray:
    """Grey level per block of ``block`` × ``block`` cells: 0 where any cell is occupied or holds an end
    point, else 1 where any is free, else 0.5 (unobserved)."""
    log_odds = np.asarray(panel.grid.log_odds)
    h, w = log_odds.shape
    hb, wb = -(-h // block), -(-w // block)
    padded = np.zeros((hb * block, wb * block), dtype=np.float32)
    padded[:h, :w] = log_odds
    cells = padded.reshape(hb, block, wb, block)
    occupied = np.asarray((cells > 0.0).any(axis=(1, 3)))
    free = np.asarray((cells < 0.0).any(axis=(1, 3)))
    if panel.end_points is not None and len(panel.end_points):
        res, (x0, y0) = panel.grid.resolution_m, panel.grid.origin
        col = np.floor((panel.end_points[:, 0] - x0) / res).astype(np.int64) // block
        row = np.floor((panel.end_points[:, 1] - y0) / res).astype(np.int64) // block
        inside = (row >= 0) & (row < hb) & (col >= 0) & (col < wb)
        occupied[row[inside], col[inside]] = True
    return np.where(occupied, 0.0, np.where(free, 1.0, 0.5))


def _block_extent(grid: Any, block: int) -> tuple[float, float, float, float]:
    h, w = np.asarray(grid.log_odds).shape
    size = block * grid.resolution_m
    x0, y0 = grid.origin
    return (x0, x0 + -(-w // block) * size, y0, y0 + -(-h // block) * size)


def _extent(grid: Any) -> tuple[float, float, float, float]:
    h, w = np.asarray(grid.log_odds).shape
    x0, y0 = grid.origin
    return (x0, x0 + w * grid.resolution_m, y0, y0 + h * grid.resolution_m)
