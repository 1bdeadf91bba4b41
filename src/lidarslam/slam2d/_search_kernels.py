"""Branch and bound's node scores (numba), cached on disk after the first run: the mean of a likelihood grid under
each node's shifted points, summed as numpy sums so that every score is numpy's to the last bit."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@numba.njit(cache=True, fastmath=False, nogil=True)
def _block_sum(values: NDArray[np.float32], lo: int, n: int) -> np.float32:  # pragma: no cover - compiled
    """numpy's ``pairwise_sum`` of at most 128 float32 values: in order below 8, else 8 accumulators."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(lo, lo + n):
            res += values[i]
        return res
    r0, r1, r2, r3 = values[lo], values[lo + 1], values[lo + 2], values[lo + 3]
    r4, r5, r6, r7 = values[lo + 4], values[lo + 5], values[lo + 6], values[lo + 7]
    i = 8
    whole = n - n % 8
    while i < whole:
        r0 += values[lo + i]
        r1 += values[lo + i + 1]
        r2 += values[lo + i + 2]
        r3 += values[lo + i + 3]
        r4 += values[lo + i + 4]
        r5 += values[lo + i + 5]
        r6 += values[lo + i + 6]
        r7 += values[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += values[lo + i]
        i += 1
    return res


@numba.njit(cache=True, fastmath=False, nogil=True)
def _pairwise_sum(  # pragma: no cover - compiled
    values: NDArray[np.float32], n: int, los: NDArray[np.int64], ns: NDArray[np.int64], stage: NDArray[np.int64],
    left: NDArray[np.float32],
) -> np.float32:
    """numpy's pairwise summation of ``values[:n]`` in float32, step for step (blocks of up to 128 values summed
    by :func:`_block_sum`, longer runs halved at a multiple of 8), so a mean taken here equals numpy's to the
    last bit. numpy recurses; this walks the same tree with a stack (numba cannot cache a recursive function):
    ``los``, ``ns``, ``stage``, ``left``, each (64,), are its workspace."""
    if n <= 128:
        return _block_sum(values, 0, n)
    los[0], ns[0], stage[0], top = 0, n, 0, 0
    ret = np.float32(0.0)
    while top >= 0:
        lo, m = los[top], ns[top]
        half = m // 2
        half -= half % 8
        if m <= 128:
            ret = _block_sum(values, lo, m)
            top -= 1
        elif stage[top] == 0:
            stage[top] = 1
            top += 1
            los[top], ns[top], stage[top] = lo, half, 0
        elif stage[top] == 1:
            left[top] = ret
            stage[top] = 2
            top += 1
            los[top], ns[top], stage[top] = lo + half, m - half, 0
        else:
            ret = left[top] + ret
            top -= 1
    return ret


@numba.njit(cache=True, fastmath=False, nogil=True)
def node_scores(  # pragma: no cover - compiled
    grid: NDArray[np.float32],
    cells: NDArray[np.int32],
    rot: NDArray[np.int64],
    off: NDArray[np.int64],
    out: FloatArray,
) -> None:
    """Branch and bound's node scores: ``out[k]`` = the mean of ``grid`` (H, W) over rotation ``rot[k]``'s point
    cells ``cells[rot[k]]`` (R, N, 2) shifted by ``off[k]`` (K, 2), indices clipped onto the grid's edge. The
    values are gathered in float32 and averaged as numpy's ``take(...).mean(axis=1)`` does, to the same bits."""
    h, w = grid.shape
    n = cells.shape[1]
    row = np.empty(n, dtype=np.float32)
    count = np.float32(n)
    los = np.empty(64, dtype=np.int64)
    ns = np.empty(64, dtype=np.int64)
    stage = np.empty(64, dtype=np.int64)
    left = np.empty(64, dtype=np.float32)
    for k in range(rot.shape[0]):
        r = rot[k]
        ox = np.int32(off[k, 0])
        oy = np.int32(off[k, 1])
        for m in range(n):
            cx = min(max(cells[r, m, 0] + ox, 0), h - 1)
            cy = min(max(cells[r, m, 1] + oy, 0), w - 1)
            row[m] = grid[cx, cy]
        out[k] = (np.float32(0.0) + _pairwise_sum(row, n, los, ns, stage, left)) / count
