"""Compiled inner loops of the segmentation and feature construction (numba): the per-point work.

Numpy pays a few microseconds per call whatever the array size; the segmentation and every matcher
iteration need dozens of calls on arrays of a few hundred points or a few dozen features, so those loops
are compiled instead (cached on disk after the first run). Each kernel is the plain loop of the maths its
caller's docstring describes; the callers keep the logic and the checks. The last kernels fuse a whole
stage into one call (a numpy call costs microseconds whatever the array size); the staged Python functions
stay as their definitions, which the tests compare them with. Kernels that call each other share one file:
numba invalidates its on-disk cache per file, so a caller in another file would keep a stale copy.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_jit = numba.njit(cache=True, fastmath=False, nogil=True)


@_jit
def noise_and_breaks(  # pragma: no cover - compiled
    pts: FloatArray, bear: FloatArray, step: float, floor: float, rel_min: float, rel_max: float,
    lam: float, max_gap_beams: float,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Ranges (N,), noise sigma (N,) and breakpoints (N - 1,) of ordered points (adaptive detector)."""
    n = pts.shape[0]
    ranges = np.empty(n)
    for i in range(n):
        ranges[i] = math.hypot(pts[i, 0], pts[i, 1])
    if n >= 5:
        d2 = np.empty(n - 2)
        for i in range(1, n - 1):
            d2[i - 1] = abs(ranges[i - 1] - 2.0 * ranges[i] + ranges[i + 1]) / max(ranges[i], 1e-9)
        rel = np.median(d2) / (0.6745 * math.sqrt(6.0))
        rel = min(max(rel, rel_min), rel_max)
    else:
        rel = rel_min
    sigma = np.empty(n)
    for i in range(n):
        sigma[i] = math.hypot(floor, rel * ranges[i])
    breaks = np.zeros(max(n - 1, 0), dtype=np.bool_)
    gap_angle = max_gap_beams * max(step, 1e-9)
    # a scan's beam gaps take a handful of distinct values: their sines are remembered, not recomputed
    seen = np.empty(8)
    sin_a = np.empty(8)
    sin_b = np.empty(8)
    n_seen = 0
    for i in range(n - 1):
        dphi = abs(bear[i + 1] - bear[i])
        dphi = min(dphi, 2.0 * math.pi - dphi)
        safe = min(dphi, 0.5 * lam)
        hit = -1
        for c in range(n_seen):
            if seen[c] == safe:
                hit = c
                break
        if hit >= 0:
            sa, sb = sin_a[hit], sin_b[hit]
        else:
            sa, sb = math.sin(safe), math.sin(lam - safe)
            if n_seen < 8:
                seen[n_seen], sin_a[n_seen], sin_b[n_seen] = safe, sa, sb
                n_seen += 1
        r = min(ranges[i], ranges[i + 1])
        d_max = r * sa / sb + 3.0 * max(sigma[i], sigma[i + 1])
        gap = math.hypot(pts[i + 1, 0] - pts[i, 0], pts[i + 1, 1] - pts[i, 1])
        breaks[i] = gap > d_max or dphi > gap_angle
    return ranges, sigma, breaks


@_jit
def slopes_and_corners(  # pragma: no cover - compiled
    pts: FloatArray, ranges: FloatArray, sigma: FloatArray, breaks: NDArray[np.bool_], step: float,
    chord_min: float, chord_noise: float, chord_max: int, threshold: float,
) -> tuple[IntArray, FloatArray]:
    """Corner indices (strongest turn beyond ``threshold`` within a chord's reach) and (N, 2) tangents
    (neighbour to neighbour inside the cluster, zero for an isolated point).

    The turn at a point is the angle between the chord arriving at it and the chord leaving it, chords
    spanning at least ``max(chord_min, chord_noise * sigma)`` and staying inside the point's cluster.
    """
    n = pts.shape[0]
    first = np.empty(n, dtype=np.intp)
    last = np.empty(n, dtype=np.intp)
    start = 0
    for i in range(n):
        if i > 0 and breaks[i - 1]:
            start = i
        first[i] = start
    end = n - 1
    for i in range(n - 1, -1, -1):
        if i < n - 1 and breaks[i]:
            end = i
        last[i] = end
    turn = np.zeros(n)
    tangents = np.zeros((n, 2))
    ks = np.empty(n, dtype=np.intp)
    for i in range(n):
        chord = max(chord_min, chord_noise * sigma[i])
        spacing = max(ranges[i] * step, 1e-6)
        k = math.ceil(chord / spacing)
        k = min(max(k, 1), chord_max)
        ks[i] = k
        b = max(i - k, first[i])
        f = min(i + k, last[i])
        bx, by = pts[i, 0] - pts[b, 0], pts[i, 1] - pts[b, 1]
        fx, fy = pts[f, 0] - pts[i, 0], pts[f, 1] - pts[i, 1]
        turn[i] = abs(math.atan2(bx * fy - by * fx, bx * fx + by * fy))
        # the local direction for point-to-line matching: the immediate neighbours of the cluster
        lo, hi = max(i - 1, first[i]), min(i + 1, last[i])
        tangents[i, 0] = pts[hi, 0] - pts[lo, 0]
        tangents[i, 1] = pts[hi, 1] - pts[lo, 1]
    total = 0
    count = 0
    for i in range(n):
        if turn[i] > threshold:
            total += ks[i]
            count += 1
    corners = np.empty(count, dtype=np.intp)
    if count == 0:
        return corners, tangents
    reach = total // count
    m = 0
    for i in range(n):
        if turn[i] <= threshold:
            continue
        peak = True
        for j in range(max(i - reach, 0), min(i + reach + 1, n)):
            if turn[j] > turn[i]:
                peak = False
                break
        if peak:
            corners[m] = i
            m += 1
    return corners[:m], tangents


@_jit
def _fit(pts: FloatArray, s: int, e: int) -> tuple[float, float, float, float]:  # pragma: no cover
    """Total-least-squares line of pts[s:e]: centroid x, y, direction angle in [-pi/2, pi/2), RMS residual."""
    ox, oy = pts[s, 0], pts[s, 1]
    sx = sy = sxx = sxy = syy = 0.0
    for i in range(s, e):
        dx, dy = pts[i, 0] - ox, pts[i, 1] - oy
        sx += dx
        sy += dy
        sxx += dx * dx
        sxy += dx * dy
        syy += dy * dy
    n = float(e - s)
    mx, my = sx / n, sy / n
    cxx, cxy, cyy = sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my
    lam = 0.5 * (cxx + cyy) - math.hypot(0.5 * (cxx - cyy), cxy)
    return ox + mx, oy + my, 0.5 * math.atan2(2.0 * cxy, cxx - cyy), math.sqrt(max(lam, 0.0))


@_jit
def split_and_merge(  # pragma: no cover - compiled
    pts: FloatArray, sigma: FloatArray, starts: IntArray, ends: IntArray, clusters: IntArray, min_points: int,
    split_rms_sigma: float, split_sigma: float, split_passes: int, merge_angle: float, merge_sigma: float,
) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
    """Split pieces that fit badly at their farthest point, merge neighbours on one line, fit the result.

    Returns starts, ends, clusters, centroids (S, 2), angles (S,), RMS residuals (S,).
    """
    n = pts.shape[0]
    cap = n + 1
    os_ = np.empty(cap, dtype=np.intp)
    oe = np.empty(cap, dtype=np.intp)
    oc = np.empty(cap, dtype=np.intp)
    m = 0
    stack_s = np.empty(cap, dtype=np.intp)
    stack_e = np.empty(cap, dtype=np.intp)
    stack_d = np.empty(cap, dtype=np.intp)
    for p in range(starts.shape[0]):
        top = 0
        stack_s[0], stack_e[0], stack_d[0] = starts[p], ends[p], 0
        top = 1
        while top > 0:
            top -= 1
            s, e, d = stack_s[top], stack_e[top], stack_d[top]
            at = -1
            if d < split_passes and e - s >= 2 * min_points + 1:
                cx, cy, ang, rms = _fit(pts, s, e)
                if rms > split_rms_sigma * sigma[(s + e - 1) // 2]:
                    nx, ny = -math.sin(ang), math.cos(ang)
                    worst = 0.0
                    for i in range(s, e):
                        dist = abs((pts[i, 0] - cx) * nx + (pts[i, 1] - cy) * ny) / sigma[i]
                        if dist > worst:
                            worst = dist
                            at = i
                    if worst <= split_sigma or at <= s or at >= e - 1:
                        at = -1
            if at < 0:
                os_[m], oe[m], oc[m] = s, e, clusters[p]
                m += 1
            else:
                # the split point goes to neither side; the left half is handled first (order kept)
                stack_s[top], stack_e[top], stack_d[top] = at + 1, e, d + 1
                stack_s[top + 1], stack_e[top + 1], stack_d[top + 1] = s, at, d + 1
                top += 2
    # merge neighbours of one cluster whose joint fit stays within the noise
    ms = np.empty(m, dtype=np.intp)
    me = np.empty(m, dtype=np.intp)
    mc = np.empty(m, dtype=np.intp)
    k = 0
    for i in range(m):
        if k > 0 and mc[k - 1] == oc[i] and oe[i] - os_[i] >= 2 and me[k - 1] - ms[k - 1] >= 2:
            a1 = _fit(pts, ms[k - 1], me[k - 1])[2]
            a2 = _fit(pts, os_[i], oe[i])[2]
            da = abs(a1 - a2)
            da = min(da, math.pi - da)
            if da < merge_angle:
                rms = _fit(pts, ms[k - 1], oe[i])[3]
                if rms < merge_sigma * sigma[min(me[k - 1], n - 1)]:
                    me[k - 1] = oe[i]
                    continue
        ms[k], me[k], mc[k] = os_[i], oe[i], oc[i]
        k += 1
    cen = np.empty((k, 2))
    ang_out = np.empty(k)
    rms_out = np.empty(k)
    for i in range(k):
        if me[i] > ms[i]:
            cen[i, 0], cen[i, 1], ang_out[i], rms_out[i] = _fit(pts, ms[i], me[i])
        else:
            cen[i, 0], cen[i, 1], ang_out[i], rms_out[i] = pts[ms[i], 0], pts[ms[i], 1], 0.0, 0.0
    return ms[:k].copy(), me[:k].copy(), mc[:k].copy(), cen, ang_out, rms_out


@_jit
def line_segments(  # pragma: no cover - compiled
    pts: FloatArray, sigma: FloatArray, tangents: FloatArray, starts: IntArray, ends: IntArray,
    cen: FloatArray, ang: FloatArray, rms: FloatArray, min_points: int, min_length: float, max_rms_sigma: float,
    length_scale: float, count_scale: float, rms_scale: float, min_weight: float,
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The kept lines: indices of the pieces, endpoints (L, 2, 2), direction angles, lengths, weights, and
    unit normals (N, 2) of every point (its line's where it lies on a kept line, else the local chord's).

    Endpoints are the piece's first and last points projected on its line, oriented in beam order; the
    weight is (1 - e^(-length/scale)) (1 - e^(-points/scale)) / (1 + (rms/scale)^2).
    """
    n = pts.shape[0]
    normals = np.zeros((n, 2))
    for i in range(n):
        t = math.hypot(tangents[i, 0], tangents[i, 1])
        if t > 0.0:
            normals[i, 0] = -tangents[i, 1] / t
            normals[i, 1] = tangents[i, 0] / t
    S = starts.shape[0]
    keep = np.empty(S, dtype=np.intp)
    seg_ends = np.empty((S, 2, 2))
    angles = np.empty(S)
    lengths = np.empty(S)
    weights = np.empty(S)
    L = 0
    for p in range(S):
        s, e = starts[p], ends[p]
        cnt = e - s
        if cnt < min_points:
            continue
        c, sn = math.cos(ang[p]), math.sin(ang[p])
        cx, cy = cen[p, 0], cen[p, 1]
        t0 = (pts[s, 0] - cx) * c + (pts[s, 1] - cy) * sn
        t1 = (pts[e - 1, 0] - cx) * c + (pts[e - 1, 1] - cy) * sn
        if t1 < t0:
            c, sn, t0, t1 = -c, -sn, -t0, -t1
        length = t1 - t0
        if length < min_length or rms[p] > max_rms_sigma * sigma[(s + e - 1) // 2]:
            continue
        w = (1.0 - math.exp(-length / length_scale)) * (1.0 - math.exp(-cnt / count_scale))
        w /= 1.0 + (rms[p] / rms_scale) ** 2
        if w < min_weight:
            continue
        keep[L] = p
        seg_ends[L, 0, 0], seg_ends[L, 0, 1] = cx + t0 * c, cy + t0 * sn
        seg_ends[L, 1, 0], seg_ends[L, 1, 1] = cx + t1 * c, cy + t1 * sn
        angles[L] = math.atan2(sn, c)
        lengths[L] = length
        weights[L] = w
        for i in range(s, e):
            normals[i, 0] = -sn
            normals[i, 1] = c
        L += 1
    return keep[:L].copy(), seg_ends[:L].copy(), angles[:L].copy(), lengths[:L].copy(), weights[:L].copy(), normals


@_jit
def line_corners(  # pragma: no cover - compiled
    ends: FloatArray, angles: FloatArray, weights: FloatArray, clusters: IntArray, step: float, min_ang: float,
    max_gap: float, gap_spacing: float,
) -> tuple[FloatArray, IntArray, FloatArray, FloatArray]:
    """Corners where consecutive lines of one cluster meet (turn in (min_ang, pi - min_ang)) with the
    intersection within ``max_gap + gap_spacing * step * range`` of both lines' shared ends.

    Returns points (C, 2), line pairs (C, 2), the angle between the walls (pi - turn) and weights
    sqrt(w_a w_b sin(turn)).
    """
    L = angles.shape[0]
    pts = np.empty((max(L - 1, 0), 2))
    pairs = np.empty((max(L - 1, 0), 2), dtype=np.intp)
    opening = np.empty(max(L - 1, 0))
    cw = np.empty(max(L - 1, 0))
    m = 0
    for a in range(L - 1):
        b = a + 1
        if clusters[a] != clusters[b]:
            continue
        turn = abs((angles[b] - angles[a] + math.pi) % (2.0 * math.pi) - math.pi)
        if turn <= min_ang or turn >= math.pi - min_ang:
            continue
        pax, pay = ends[a, 1, 0], ends[a, 1, 1]
        pbx, pby = ends[b, 0, 0], ends[b, 0, 1]
        dax, day = pax - ends[a, 0, 0], pay - ends[a, 0, 1]
        dbx, dby = ends[b, 1, 0] - pbx, ends[b, 1, 1] - pby
        wx, wy = pbx - pax, pby - pay
        ta = (wx * dby - wy * dbx) / (dax * dby - day * dbx)
        oax, oay = ta * dax, ta * day  # from the end of line a to the intersection
        obx, oby = oax - wx, oay - wy  # from the start of line b to the intersection
        gap = max_gap + gap_spacing * step * math.hypot(pax, pay)
        if oax * oax + oay * oay >= gap * gap or obx * obx + oby * oby >= gap * gap:
            continue
        pts[m, 0], pts[m, 1] = pax + oax, pay + oay
        pairs[m, 0], pairs[m, 1] = a, b
        opening[m] = math.pi - turn
        cw[m] = math.sqrt(weights[a] * weights[b] * math.sin(turn))
        m += 1
    return pts[:m].copy(), pairs[:m].copy(), opening[:m].copy(), cw[:m].copy()


@_jit
def segment_scan(  # pragma: no cover - compiled
    pts_in: FloatArray, bear_in: FloatArray, step: float, floor: float, rel_min: float, rel_max: float,
    lam: float, max_gap_beams: float, chord_min: float, chord_noise: float, chord_max: int, corner_thr: float,
    min_points: int, split_rms_sigma: float, split_sigma: float, split_passes: int, merge_angle: float,
    merge_sigma: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray, IntArray, IntArray, FloatArray, FloatArray,
           FloatArray]:
    """The whole segmentation in one call: noise and breakpoints, the seam of a full turn, slope-difference
    corners, pieces, split and merge. Returns the (possibly rolled) points, bearings, sigma, tangents, and the
    pieces' starts, ends, clusters, centroids, angles and RMS residuals."""
    ranges, sigma, breaks = noise_and_breaks(pts_in, bear_in, step, floor, rel_min, rel_max, lam, max_gap_beams)
    n = pts_in.shape[0]
    shift = 0
    first_break = -1
    for i in range(n - 1):
        if breaks[i]:
            first_break = i
            break
    if n >= 3 and first_break >= 0:
        seam = bear_in[0] - bear_in[n - 1]
        seam = abs((seam + math.pi) % (2.0 * math.pi) - math.pi)
        if seam <= max_gap_beams * step:
            # a full turn whose seam is no break: start the scan after its first break instead
            safe = min(seam, 0.5 * lam)
            d_max = min(ranges[0], ranges[n - 1]) * math.sin(safe) / math.sin(lam - safe)
            d_max += 3.0 * max(sigma[0], sigma[n - 1])
            gap = math.hypot(pts_in[0, 0] - pts_in[n - 1, 0], pts_in[0, 1] - pts_in[n - 1, 1])
            if gap <= d_max:
                shift = first_break + 1
    if shift > 0:
        pts = np.empty_like(pts_in)
        bear = np.empty_like(bear_in)
        r2 = np.empty_like(ranges)
        s2 = np.empty_like(sigma)
        b2 = np.zeros_like(breaks)
        for k in range(n):
            src = (k + shift) % n
            pts[k, 0], pts[k, 1] = pts_in[src, 0], pts_in[src, 1]
            bear[k], r2[k], s2[k] = bear_in[src], ranges[src], sigma[src]
        for k in range(n - 1):
            src = k + shift
            b2[k] = breaks[src] if src < n - 1 else (False if src == n - 1 else breaks[src - n])
        ranges, sigma, breaks = r2, s2, b2
    else:
        pts, bear = pts_in, bear_in
    corners, tangents = slopes_and_corners(
        pts, ranges, sigma, breaks, step, chord_min, chord_noise, chord_max, corner_thr
    )
    # pieces: clusters cut at the corner points, the corner point itself excluded
    nb = 0
    for i in range(n - 1):
        if breaks[i]:
            nb += 1
    cl_starts = np.empty(nb + 1, dtype=np.intp)
    cl_ends = np.empty(nb + 1, dtype=np.intp)
    cluster_of = np.empty(n, dtype=np.intp)
    c = 0
    cl_starts[0] = 0
    for i in range(n):
        if i > 0 and breaks[i - 1]:
            cl_ends[c] = i
            c += 1
            cl_starts[c] = i
        cluster_of[i] = c
    cl_ends[c] = n
    starts = np.sort(np.concatenate((cl_starts, corners + 1)))
    ends = np.sort(np.concatenate((cl_ends, corners)))
    keep = ends > starts
    starts, ends = starts[keep], ends[keep]
    s_out, e_out, c_out, cen, ang, rms = split_and_merge(
        pts, sigma, starts, ends, cluster_of[starts], min_points, split_rms_sigma, split_sigma, split_passes,
        merge_angle, merge_sigma,
    )
    return pts, bear, sigma, tangents, s_out, e_out, c_out, cen, ang, rms


@_jit
def extract_scan(  # pragma: no cover - compiled
    ranges: FloatArray, angles: FloatArray, range_min: float, range_max: float, minimum: int, sp: FloatArray,
    lp: FloatArray, cp: FloatArray,
) -> tuple[int, FloatArray, FloatArray, FloatArray, FloatArray, IntArray, FloatArray, FloatArray, IntArray,
           FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """``features.extract_features`` of a LaserScan in one call: the valid returns as points, the
    segmentation (:func:`segment_scan`), the kept lines (:func:`line_segments`), their corners
    (:func:`line_corners`) and the points, normals, bearings and noise sorted by bearing.

    sp: the :func:`segment_scan` parameters after ``step`` (floor, rel_min, rel_max, lambda (rad),
    max_gap_beams, chord_min, chord_noise, chord_max, corner threshold (rad), min_points, split_rms_sigma,
    split_sigma, split_passes, merge_angle (rad), merge_sigma); lp: :func:`line_segments`'s after ``rms``;
    cp: :func:`line_corners`'s after ``step``.
    Returns the valid count first; when it is below ``minimum`` nothing else is computed (empty arrays).
    Then line endpoints, angles, lengths, RMS, point counts, weights; corner points, line pairs, angles,
    weights; points, normals, bearings, sigma.
    """
    n_all = ranges.shape[0]
    count = 0
    for i in range(n_all):
        r = ranges[i]
        if math.isfinite(r) and r > 0.0 and r >= range_min and r <= range_max:
            count += 1
    if count < minimum:
        e2 = np.zeros((0, 2))
        e1 = np.zeros(0)
        return (count, np.zeros((0, 2, 2)), e1, e1, e1, np.zeros(0, dtype=np.intp), e1, e2,
                np.zeros((0, 2), dtype=np.intp), e1, e1, e2, e2, e1, e1)  # fmt: skip
    pts = np.empty((count, 2))
    bear = np.empty(count)
    k = 0
    for i in range(n_all):
        r = ranges[i]
        if math.isfinite(r) and r > 0.0 and r >= range_min and r <= range_max:
            pts[k, 0] = r * math.cos(angles[i])
            pts[k, 1] = r * math.sin(angles[i])
            bear[k] = angles[i]
            k += 1
    # one beam (only when ``minimum`` allows it): no step; corners then use half a degree
    step = abs(angles[1] - angles[0]) if n_all > 1 else 0.0
    pts, bear, sigma, tangents, starts, ends, clusters, cen, ang, rms = segment_scan(
        pts, bear, step, sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], sp[6], int(sp[7]), sp[8], int(sp[9]), sp[10],
        sp[11], int(sp[12]), sp[13], sp[14],
    )
    keep, seg_ends, line_ang, length, w, normals = line_segments(
        pts, sigma, tangents, starts, ends, cen, ang, rms, int(lp[0]), lp[1], lp[2], lp[3], lp[4], lp[5], lp[6],
    )
    c_step = step if n_all > 1 else math.radians(0.5)
    c_pts, c_pairs, c_ang, c_w = line_corners(seg_ends, line_ang, w, clusters[keep], c_step, cp[0], cp[1], cp[2])
    ordered = True
    for i in range(count - 1):
        if bear[i + 1] < bear[i]:
            ordered = False
            break
    if not ordered:
        order = np.argsort(bear, kind="mergesort")
        pts, normals, bear, sigma = pts[order], normals[order], bear[order], sigma[order]
    counts = (ends - starts)[keep]
    return (count, seg_ends, line_ang, length, rms[keep], counts, w, c_pts, c_pairs, c_ang, c_w, pts, normals,
            bear, sigma)  # fmt: skip
