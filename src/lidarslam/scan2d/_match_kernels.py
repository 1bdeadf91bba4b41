"""Compiled inner loops of the feature matcher and its point stage (numba): the per-pair work.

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
