"""Compiled inner loops of the feature pipeline (numba): the per-point and per-pair work.

Numpy pays a few microseconds per call whatever the array size; the segmentation and every matcher
iteration need dozens of calls on arrays of a few hundred points or a few dozen features, so those loops
are compiled instead (cached on disk after the first run). Each kernel is the plain loop of the maths its
caller's docstring describes; the callers keep the logic and the checks.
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
    for i in range(n - 1):
        dphi = abs(bear[i + 1] - bear[i])
        dphi = min(dphi, 2.0 * math.pi - dphi)
        safe = min(dphi, 0.5 * lam)
        r = min(ranges[i], ranges[i + 1])
        d_max = r * math.sin(safe) / math.sin(lam - safe) + 3.0 * max(sigma[i], sigma[i + 1])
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
def feature_normal_equations(  # pragma: no cover - compiled
    cur_e: FloatArray, cur_inv_len: FloatArray, cur_sw: FloatArray,
    ref_a: FloatArray, ref_d: FloatArray, ref_off_u: FloatArray, ref_off_v: FloatArray, ref_len: FloatArray,
    ref_sw: FloatArray,
    cur_c: FloatArray, cur_ca: FloatArray, cur_csw: FloatArray,
    ref_c: FloatArray, ref_ca: FloatArray, ref_csw: FloatArray,
    x: float, y: float, th: float,
    gate_d: float, gate_sin: float, angle_cost: float, gate_c: float, angle_gate_c: float, kernel: float,
    corner_weight: float,
) -> tuple[FloatArray, FloatArray, float, int, IntArray, FloatArray, IntArray]:
    """Associate at pose (x, y, th) and accumulate the weighted Gauss-Newton normal equations.

    Lines: each current segment goes to the same-direction reference segment within the orientation gate
    (|sin| < gate_sin) at the shortest segment-to-segment distance (< gate_d), cost = distance +
    angle_cost * |sin|; residuals are both current endpoints' signed distances to the reference line.
    Corners: nearest reference corner of similar opening within gate_c. Weights: the features' sqrt
    weights multiplied, times a Cauchy kernel. Returns H (3, 3), g (3,), sum w r^2, residual count,
    the reference line of each current line (-1: none), their (Lc, 2) residuals, and the reference
    corner of each current corner (-1: none).
    """
    c, s = math.cos(th), math.sin(th)
    H = np.zeros((3, 3))
    g = np.zeros(3)
    sq = 0.0
    nres = 0
    lc = cur_e.shape[0]
    lr = ref_a.shape[0]
    line_ref = np.full(lc, -1, dtype=np.intp)
    line_res = np.zeros((lc, 2))
    inv_k2 = 1.0 / (kernel * kernel)
    jrow = np.empty(3)
    for i in range(lc):
        q0x = c * cur_e[i, 0, 0] - s * cur_e[i, 0, 1] + x
        q0y = s * cur_e[i, 0, 0] + c * cur_e[i, 0, 1] + y
        q1x = c * cur_e[i, 1, 0] - s * cur_e[i, 1, 1] + x
        q1y = s * cur_e[i, 1, 0] + c * cur_e[i, 1, 1] + y
        best = -1
        best_cost = np.inf
        bv0 = 0.0
        bv1 = 0.0
        for j in range(lr):
            dx, dy = ref_d[j, 0], ref_d[j, 1]
            u0 = q0x * dx + q0y * dy - ref_off_u[j]
            u1 = q1x * dx + q1y * dy - ref_off_u[j]
            if u1 <= u0:
                continue
            v0 = -q0x * dy + q0y * dx - ref_off_v[j]
            v1 = -q1x * dy + q1y * dx - ref_off_v[j]
            sin_d = abs(v1 - v0) * cur_inv_len[i]
            if sin_d >= gate_sin:
                continue
            gap = max(u0 - ref_len[j], -u1, 0.0)
            lateral = 0.0 if v0 * v1 <= 0.0 else min(abs(v0), abs(v1))
            dist = math.hypot(gap, lateral)
            if dist >= gate_d:
                continue
            cost = dist + angle_cost * sin_d
            if cost < best_cost:
                best_cost = cost
                best = j
                bv0 = v0
                bv1 = v1
        if best < 0:
            continue
        line_ref[i] = best
        line_res[i, 0] = bv0
        line_res[i, 1] = bv1
        nx, ny = -ref_d[best, 1], ref_d[best, 0]
        w0 = cur_sw[i] * ref_sw[best]
        for e in range(2):
            lx = (q0x if e == 0 else q1x) - x
            ly = (q0y if e == 0 else q1y) - y
            r = bv0 if e == 0 else bv1
            w = w0 / (1.0 + r * r * inv_k2)
            jrow[0] = nx
            jrow[1] = ny
            jrow[2] = ny * lx - nx * ly
            for a in range(3):
                g[a] += w * jrow[a] * r
                for b in range(a, 3):
                    H[a, b] += w * jrow[a] * jrow[b]
            sq += w * r * r
            nres += 1
    cc = cur_c.shape[0]
    corner_ref = np.full(cc, -1, dtype=np.intp)
    gate_c2 = gate_c * gate_c
    for i in range(cc):
        qx = c * cur_c[i, 0] - s * cur_c[i, 1] + x
        qy = s * cur_c[i, 0] + c * cur_c[i, 1] + y
        best = -1
        best_d2 = gate_c2
        for j in range(ref_c.shape[0]):
            if abs(cur_ca[i] - ref_ca[j]) >= angle_gate_c:
                continue
            d2 = (qx - ref_c[j, 0]) ** 2 + (qy - ref_c[j, 1]) ** 2
            if d2 < best_d2:
                best_d2 = d2
                best = j
        if best < 0:
            continue
        corner_ref[i] = best
        lx, ly = qx - x, qy - y
        w0 = corner_weight * cur_csw[i] * ref_csw[best]
        for e in range(2):
            r = (qx - ref_c[best, 0]) if e == 0 else (qy - ref_c[best, 1])
            w = w0 / (1.0 + r * r * inv_k2)
            jrow[0] = 1.0 if e == 0 else 0.0
            jrow[1] = 0.0 if e == 0 else 1.0
            jrow[2] = -ly if e == 0 else lx
            for a in range(3):
                g[a] += w * jrow[a] * r
                for b in range(a, 3):
                    H[a, b] += w * jrow[a] * jrow[b]
            sq += w * r * r
            nres += 1
    for a in range(3):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, sq, nres, line_ref, line_res, corner_ref


@_jit
def point_normal_equations(  # pragma: no cover - compiled
    pc: FloatArray, nc: FloatArray, sc2: FloatArray, rpts: FloatArray, rn: FloatArray, sr2: FloatArray,
    bearings: FloatArray, given: IntArray, x: float, y: float, th: float, gate: float, inv_k2: float,
    min_cos: float, window: int,
) -> tuple[FloatArray, FloatArray, int, float, float]:
    """Point-to-line normal equations of the current points (cur frame) at pose (x, y, th).

    The partner of a point is ``given[i]`` when ``given`` is not empty, else (projective association) the
    closest of the reference returns within ``window`` of the nearest bearing (``bearings`` ascending).
    A pair counts when within ``gate`` and the normals agree (cos > min_cos); it weighs 1 / var times a
    Cauchy kernel in sigmas.
    Returns H (3, 3), g (3,), the matched count, sum of squared residuals and sum w r^2.
    """
    c, s = math.cos(th), math.sin(th)
    H = np.zeros((3, 3))
    g = np.zeros(3)
    matched = 0
    sum_r2 = 0.0
    sum_wr2 = 0.0
    nref = rpts.shape[0]
    gate2 = gate * gate
    use_given = given.shape[0] > 0
    for i in range(pc.shape[0]):
        lx = c * pc[i, 0] - s * pc[i, 1]
        ly = s * pc[i, 0] + c * pc[i, 1]
        qx, qy = lx + x, ly + y
        if use_given:
            j = given[i]
            if j < 0 or j >= nref:
                continue
        else:
            # projective: the reference returns at the nearest bearings; the closest of a few neighbours
            beta = math.atan2(qy, qx)
            j0 = int(np.searchsorted(bearings, beta))
            j = -1
            best = np.inf
            for jj in range(max(j0 - window, 0), min(j0 + window, nref)):
                d2 = (qx - rpts[jj, 0]) ** 2 + (qy - rpts[jj, 1]) ** 2
                if d2 < best:
                    best = d2
                    j = jj
            if j < 0:
                continue
        dx, dy = qx - rpts[j, 0], qy - rpts[j, 1]
        if dx * dx + dy * dy >= gate2:
            continue
        nx, ny = rn[j, 0], rn[j, 1]
        ncx = c * nc[i, 0] - s * nc[i, 1]
        ncy = s * nc[i, 0] + c * nc[i, 1]
        if ncx * nx + ncy * ny <= min_cos:
            continue
        r = dx * nx + dy * ny
        var = sc2[i] + sr2[j]
        w = 1.0 / (var * (1.0 + r * r * inv_k2 / var))
        j0, j1, j2 = nx, ny, ny * lx - nx * ly
        g[0] += w * j0 * r
        g[1] += w * j1 * r
        g[2] += w * j2 * r
        H[0, 0] += w * j0 * j0
        H[0, 1] += w * j0 * j1
        H[0, 2] += w * j0 * j2
        H[1, 1] += w * j1 * j1
        H[1, 2] += w * j1 * j2
        H[2, 2] += w * j2 * j2
        matched += 1
        sum_r2 += r * r
        sum_wr2 += w * r * r
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]
    return H, g, matched, sum_r2, sum_wr2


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
def damped_step(  # pragma: no cover - compiled
    H: FloatArray, g: FloatArray, radius: float, damping: float
) -> tuple[float, float, float]:
    """Compiled twin of :func:`lidarslam.scan2d.point_refine.damped_solve`."""
    a, b, c, e, f, i = H[0, 0], H[0, 1], H[0, 2], H[1, 1], H[1, 2], H[2, 2]
    r2 = radius * radius
    lam = damping * (a + e + i / r2) + 1e-300
    a, e, i = a + lam, e + lam, i + lam * r2
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    det = a * A + b * B + c * C
    if not math.isfinite(det) or abs(det) < 1e-300:
        return 0.0, 0.0, 0.0
    E = a * i - c * c
    F = b * c - a * f
    K = a * e - b * b
    return (-(A * g[0] + B * g[1] + C * g[2]) / det, -(B * g[0] + E * g[1] + F * g[2]) / det,
            -(C * g[0] + F * g[1] + K * g[2]) / det)  # fmt: skip


@_jit
def refine_projective(  # pragma: no cover - compiled
    pc: FloatArray, nc: FloatArray, sc2: FloatArray, rpts: FloatArray, rn: FloatArray, sr2: FloatArray,
    bearings: FloatArray, x: float, y: float, th: float, gate_start: float, gate_end: float, iterations: int,
    inv_k2: float, min_cos: float, window: int, radius: float, damping: float, min_matched: float,
    conv_t: float, conv_r: float,
) -> tuple[float, float, float, FloatArray, int, float, float, int, bool]:
    """The point refinement's loop with projective association (see ``refine_points``): returns the pose,
    the last normal matrix, matched count, sum r^2, sum w r^2, iterations, and False when too few matched."""
    decay = (gate_end / gate_start) ** (1.0 / max(iterations - 1, 1))
    no_index = np.zeros(0, dtype=np.intp)
    H = np.zeros((3, 3))
    matched, sum_r2, sum_wr2, it = 0, 0.0, 0.0, 0
    for k in range(iterations):
        it = k + 1
        gate = max(gate_start * decay**k, gate_end)
        H, g, matched, sum_r2, sum_wr2 = point_normal_equations(
            pc, nc, sc2, rpts, rn, sr2, bearings, no_index, x, y, th, gate, inv_k2, min_cos, window
        )
        if matched < min_matched:
            return x, y, th, H, matched, sum_r2, sum_wr2, it, False
        dx, dy, dth = damped_step(H, g, radius, damping)
        x, y, th = x + dx, y + dy, th + dth
        if math.hypot(dx, dy) < conv_t and abs(dth) < conv_r:
            break
    return x, y, th, H, matched, sum_r2, sum_wr2, it, True


@_jit
def feature_iterations(  # pragma: no cover - compiled
    cur_e: FloatArray, cur_inv_len: FloatArray, cur_sw: FloatArray,
    ref_a: FloatArray, ref_d: FloatArray, ref_off_u: FloatArray, ref_off_v: FloatArray, ref_len: FloatArray,
    ref_sw: FloatArray, cur_c: FloatArray, cur_ca: FloatArray, cur_csw: FloatArray,
    ref_c: FloatArray, ref_ca: FloatArray, ref_csw: FloatArray,
    x: float, y: float, th: float, radius: float, gates: FloatArray, angle_cost: float, angle_gate_c: float,
    corner_weight: float, max_iterations: int, gate_decay: float, gate_ref_m: float, ratio: float,
    conv_t: float, conv_r: float,
) -> tuple[float, float, float, int, bool, FloatArray, FloatArray, float, int, IntArray, FloatArray, IntArray,
           bool]:
    """The feature stage's ICP loop (see ``_feature_loop``). gates: (8,) start and end of the distance gate,
    the orientation gate (degrees), the corner gate and the kernel scale. Steps are truncated to the
    directions whose scaled eigenvalue exceeds ``ratio`` times the largest."""
    scale = np.array([1.0, 1.0, 1.0 / radius])
    level = 1.0
    converged = False
    found = False
    it = 0
    H = np.zeros((3, 3))
    g = np.zeros(3)
    sq = 0.0
    nres = 0
    line_ref = np.full(cur_e.shape[0], -1, dtype=np.intp)
    line_res = np.zeros((cur_e.shape[0], 2))
    corner_ref = np.full(cur_c.shape[0], -1, dtype=np.intp)
    for k in range(max_iterations):
        gd = gates[1] + level * (gates[0] - gates[1])
        ga = math.sin(math.radians(gates[3] + level * (gates[2] - gates[3])))
        gc = gates[5] + level * (gates[4] - gates[5])
        kern = gates[7] + level * (gates[6] - gates[7])
        H2, g2, sq2, n2, lr2, res2, cr2 = feature_normal_equations(
            cur_e, cur_inv_len, cur_sw, ref_a, ref_d, ref_off_u, ref_off_v, ref_len, ref_sw,
            cur_c, cur_ca, cur_csw, ref_c, ref_ca, ref_csw, x, y, th, gd, ga, angle_cost, gc, angle_gate_c,
            kern, corner_weight,
        )
        if n2 == 0:
            break
        it = k + 1
        found = True
        H, g, sq, nres, line_ref, line_res, corner_ref = H2, g2, sq2, n2, lr2, res2, cr2
        Hs = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                Hs[a, b] = H[a, b] * scale[a] * scale[b]
        evals, evecs = np.linalg.eigh(Hs)
        top = max(evals[2], 1e-300)
        d = np.zeros(3)
        for m in range(3):
            if evals[m] > ratio * top:
                proj = 0.0
                for a in range(3):
                    proj += evecs[a, m] * g[a] * scale[a]
                proj /= evals[m]
                for a in range(3):
                    d[a] -= scale[a] * evecs[a, m] * proj
        x, y, th = x + d[0], y + d[1], th + d[2]
        moved = math.hypot(d[0], d[1]) + radius * abs(d[2])
        if level == 0.0 and math.hypot(d[0], d[1]) < conv_t and abs(d[2]) < conv_r:
            converged = True
            break
        level = min(level * gate_decay, moved / gate_ref_m)
        if level < 0.05:
            level = 0.0
    return x, y, th, it, converged, H, g, sq, nres, line_ref, line_res, corner_ref, found
