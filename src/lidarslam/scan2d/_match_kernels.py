"""Compiled inner loops of the feature matcher and its point stage (numba): the per-pair work.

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
    inv_k2 = 1.0 / (kernel * kernel)
    line_ref, line_res, sq, nres = _line_rows(
        H, g, cur_e, cur_inv_len, cur_sw, ref_a.shape[0], ref_d, ref_off_u, ref_off_v, ref_len, ref_sw, c, s, x, y,
        gate_d, gate_sin, angle_cost, inv_k2,
    )
    corner_ref, sq, nres = _corner_rows(
        H, g, sq, nres, cur_c, cur_ca, cur_csw, ref_c, ref_ca, ref_csw, c, s, x, y, gate_c, angle_gate_c, inv_k2,
        corner_weight,
    )
    for a in range(3):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, sq, nres, line_ref, line_res, corner_ref


@_jit
def _line_rows(  # pragma: no cover - compiled
    H: FloatArray, g: FloatArray, cur_e: FloatArray, cur_inv_len: FloatArray, cur_sw: FloatArray, lr: int,
    ref_d: FloatArray, ref_off_u: FloatArray, ref_off_v: FloatArray, ref_len: FloatArray, ref_sw: FloatArray,
    c: float, s: float, x: float, y: float, gate_d: float, gate_sin: float, angle_cost: float, inv_k2: float,
) -> tuple[IntArray, FloatArray, float, int]:
    """The lines' part of :func:`feature_normal_equations`: each current line's reference line and its two
    endpoint rows added to ``H`` (upper triangle) and ``g``; returns (line_ref, line_res, sum w r^2, rows)."""
    sq = 0.0
    nres = 0
    lc = cur_e.shape[0]
    line_ref = np.full(lc, -1, dtype=np.intp)
    line_res = np.zeros((lc, 2))
    for i in range(lc):
        q0x = c * cur_e[i, 0, 0] - s * cur_e[i, 0, 1] + x
        q0y = s * cur_e[i, 0, 0] + c * cur_e[i, 0, 1] + y
        q1x = c * cur_e[i, 1, 0] - s * cur_e[i, 1, 1] + x
        q1y = s * cur_e[i, 1, 0] + c * cur_e[i, 1, 1] + y
        best, bv0, bv1 = _best_reference_line(
            q0x, q0y, q1x, q1y, cur_inv_len[i], lr, ref_d, ref_off_u, ref_off_v, ref_len, gate_d, gate_sin,
            angle_cost,
        )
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
            add_weighted_row(H, g, w, nx, ny, ny * lx - nx * ly, r)
            sq += w * r * r
            nres += 1
    return line_ref, line_res, sq, nres


@_jit
def _best_reference_line(  # pragma: no cover - compiled
    q0x: float, q0y: float, q1x: float, q1y: float, inv_len: float, lr: int, ref_d: FloatArray,
    ref_off_u: FloatArray, ref_off_v: FloatArray, ref_len: FloatArray, gate_d: float, gate_sin: float,
    angle_cost: float,
) -> tuple[int, float, float]:
    """The reference line (-1: none) of the current segment q0-q1 (reference frame) at the lowest cost within
    the gates, and both endpoints' signed distances to it."""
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
        sin_d = abs(v1 - v0) * inv_len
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
    return best, bv0, bv1


@_jit
def _corner_rows(  # pragma: no cover - compiled
    H: FloatArray, g: FloatArray, sq: float, nres: int, cur_c: FloatArray, cur_ca: FloatArray, cur_csw: FloatArray,
    ref_c: FloatArray, ref_ca: FloatArray, ref_csw: FloatArray, c: float, s: float, x: float, y: float,
    gate_c: float, angle_gate_c: float, inv_k2: float, corner_weight: float,
) -> tuple[IntArray, float, int]:
    """The corners' part of :func:`feature_normal_equations`: each current corner's nearest reference corner of
    similar opening and its x and y rows added to ``H``, ``g``, ``sq`` and ``nres`` (continued from the
    lines); returns (corner_ref, sum w r^2, rows)."""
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
            add_weighted_row(H, g, w, 1.0 if e == 0 else 0.0, 0.0 if e == 0 else 1.0, -ly if e == 0 else lx, r)
            sq += w * r * r
            nres += 1
    return corner_ref, sq, nres


@_jit
def add_weighted_row(  # pragma: no cover - compiled
    H: FloatArray, g: FloatArray, w: float, ja: float, jb: float, jc: float, r: float
) -> None:
    """Adds one residual ``r`` with Jacobian row (ja, jb, jc) and weight ``w`` to the upper triangle of ``H`` and to
    ``g`` (the normal equations of a weighted Gauss-Newton step in x, y, theta)."""
    g[0] += w * ja * r
    g[1] += w * jb * r
    g[2] += w * jc * r
    H[0, 0] += w * ja * ja
    H[0, 1] += w * ja * jb
    H[0, 2] += w * ja * jc
    H[1, 1] += w * jb * jb
    H[1, 2] += w * jb * jc
    H[2, 2] += w * jc * jc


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
    j0 = 0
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
            # np.searchsorted(bearings, beta) (the first bearing >= beta), walked from the previous point's:
            # the current returns come in bearing order too, so the walk is a step or two
            while j0 < nref and bearings[j0] < beta:
                j0 += 1
            while j0 > 0 and bearings[j0 - 1] >= beta:
                j0 -= 1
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
        ja, jb, jc = nx, ny, ny * lx - nx * ly
        add_weighted_row(H, g, w, ja, jb, jc, r)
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


@_jit
def wrap_angle(t: float) -> float:  # pragma: no cover - compiled
    """``lidarslam.geometry.wrap_angle``, compiled: [-pi, pi)."""
    return (t + math.pi) % (2.0 * math.pi) - math.pi


@_jit
def prepare_lines(  # pragma: no cover - compiled
    e: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Reference segments (L, 2, 2) prepared for the association: end 0 (L, 2), unit directions (L, 2), the
    along / normal offsets of end 0, lengths and sqrt weights (``feature_matcher._prepare_ref``'s arrays)."""
    L = e.shape[0]
    a = np.empty((L, 2))
    d = np.empty((L, 2))
    off_u = np.empty(L)
    off_v = np.empty(L)
    length = np.empty(L)
    sw = np.empty(L)
    for i in range(L):
        a[i, 0], a[i, 1] = e[i, 0, 0], e[i, 0, 1]
        dx, dy = e[i, 1, 0] - e[i, 0, 0], e[i, 1, 1] - e[i, 0, 1]
        length[i] = math.hypot(dx, dy)
        inv = max(length[i], 1e-12)
        d[i, 0], d[i, 1] = dx / inv, dy / inv
        off_u[i] = a[i, 0] * d[i, 0] + a[i, 1] * d[i, 1]
        off_v[i] = a[i, 0] * -d[i, 1] + a[i, 1] * d[i, 0]
        sw[i] = math.sqrt(w[i])
    return a, d, off_u, off_v, length, sw


@_jit
def strided_with_variances(  # pragma: no cover - compiled
    cur_pts: FloatArray, cur_nrm: FloatArray, cur_sig: FloatArray, ref_sig: FloatArray, stride: int, floor2: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Every ``stride``-th current return and normal, their noise variances (sigma² + ``floor2``), and the
    reference returns' variances: what the point stage and the polish both weigh their rows by."""
    m = (cur_pts.shape[0] + stride - 1) // stride
    pc = np.empty((m, 2))
    nc = np.empty((m, 2))
    sc2 = np.empty(m)
    for k in range(m):
        i = k * stride
        pc[k, 0], pc[k, 1] = cur_pts[i, 0], cur_pts[i, 1]
        nc[k, 0], nc[k, 1] = cur_nrm[i, 0], cur_nrm[i, 1]
        sc2[k] = cur_sig[i] ** 2 + floor2
    sr2 = np.empty(ref_sig.shape[0])
    for j in range(ref_sig.shape[0]):
        sr2[j] = ref_sig[j] ** 2 + floor2
    return pc, nc, sc2, sr2


@_jit
def refine_in_ref_frame(  # pragma: no cover - compiled
    pc: FloatArray, nc: FloatArray, sc2: FloatArray, rpts: FloatArray, rn: FloatArray, sr2: FloatArray,
    bearings: FloatArray, origin: FloatArray, x: float, y: float, th: float, rp: FloatArray, radius: float,
    min_matched: float,
) -> tuple[bool, float, float, float, FloatArray, int, float, float, int]:
    """``point_refine.refine_points`` (projective) from pose (x, y, th) of the reference frame: into the
    reference sensor's frame (``origin`` = its pose (3,)), :func:`refine_projective`, and back. rp: the
    refinement parameters of :func:`solve_pose`. Returns ok, the pose, H (reference frame), matched, sums
    of r^2 and w r^2, iterations."""
    # T = origin^-1 @ T_ref_cur, as SE2 composes it
    co, so = math.cos(origin[2]), math.sin(origin[2])
    ix, iy, ith = -co * origin[0] - so * origin[1], so * origin[0] - co * origin[1], wrap_angle(-origin[2])
    ci, si = math.cos(ith), math.sin(ith)
    tx, ty, tth = ix + ci * x - si * y, iy + si * x + ci * y, wrap_angle(ith + th)
    rx, ry, rth, H, matched, sum_r2, sum_wr2, it, ok = refine_projective(
        pc, nc, sc2, rpts, rn, sr2, bearings, tx, ty, tth, rp[2], rp[3], int(rp[4]), rp[5], rp[6], int(rp[7]),
        radius, rp[8], min_matched, rp[10], rp[11],
    )
    if not ok:
        return False, x, y, th, H, matched, sum_r2, sum_wr2, it
    rth = wrap_angle(rth)
    ox, oy = origin[0] + co * rx - so * ry, origin[1] + so * rx + co * ry
    oth = wrap_angle(origin[2] + rth)
    if origin[2] != 0.0:
        # the normal matrix back in the reference frame: rotate its translation block
        Rb = np.array([[co, -so, 0.0], [so, co, 0.0], [0.0, 0.0, 1.0]])
        H = Rb @ H @ Rb.T
    return True, ox, oy, oth, H, matched, sum_r2, sum_wr2, it


@_jit
def solve_pose(  # pragma: no cover - compiled
    cur_e: FloatArray, cur_len: FloatArray, cur_w: FloatArray, cur_c: FloatArray, cur_ca: FloatArray,
    cur_cw: FloatArray, ref_e: FloatArray, ref_w: FloatArray, ref_c: FloatArray, ref_ca: FloatArray,
    ref_cw: FloatArray, fp: FloatArray, cur_pts: FloatArray, cur_nrm: FloatArray, cur_sig: FloatArray,
    rpts: FloatArray, rn: FloatArray, ref_sig: FloatArray, bearings: FloatArray, origin: FloatArray,
    rp: FloatArray, x0: float, y0: float, th0: float, radius: float, have_features: bool, do_refine: bool,
) -> tuple[float, float, float, int, bool, FloatArray, FloatArray, float, int, IntArray, FloatArray, IntArray,
           bool, bool, float, float, float, FloatArray, int, int, int, float, float, bool]:
    """One whole match from start pose (x0, y0, th0) with a single-scan reference (projective point stage):
    the feature loop (:func:`feature_iterations`), then the point refinement from its pose and, when few
    returns agree there, from the start pose too, keeping the one more returns match
    (``feature_matcher._refine_best``).

    fp: gates (8), angle_cost, corner angle gate (rad), corner_weight, max_iterations, gate_decay,
    gate_ref_m, degeneracy ratio, converge_trans_m, converge_rot (rad).
    rp: max_points, sigma_floor^2, gate_start, gate_end, iterations, 1 / kernel_sigma^2, min_normal_cos,
    window, damping, min_overlap, converge_trans_m, converge_rot (rad), confident_overlap.
    rpts / rn: the reference returns and normals in the reference sensor's frame (``origin`` (3,)).
    Returns the feature stage (pose, iterations, converged, H, g, sum w r^2, residual count, line / corner
    associations, found) then the point stage (ok, pose, H, matched, used, iterations, sum r^2,
    sum w r^2, started from the start pose).
    """
    x, y, th, it, conv = x0, y0, th0, 0, False
    H = np.zeros((3, 3))
    g = np.zeros(3)
    sq, nres, found = 0.0, 0, False
    line_ref = np.full(cur_e.shape[0], -1, dtype=np.intp)
    line_res = np.zeros((cur_e.shape[0], 2))
    corner_ref = np.full(cur_c.shape[0], -1, dtype=np.intp)
    if have_features:
        ra, rd, roff_u, roff_v, rlen, rsw = prepare_lines(ref_e, ref_w)
        lc = cur_e.shape[0]
        inv_len = np.empty(lc)
        csw = np.empty(lc)
        for i in range(lc):
            inv_len[i] = 1.0 / max(cur_len[i], 1e-9)
            csw[i] = math.sqrt(cur_w[i])
        ccsw = np.sqrt(cur_cw)
        rcsw = np.sqrt(ref_cw)
        fx, fy, fth, fit, fconv, fH, fg, fsq, fn, flr, fres, fcr, ffound = feature_iterations(
            cur_e, inv_len, csw, ra, rd, roff_u, roff_v, rlen, rsw, cur_c, cur_ca, ccsw, ref_c, ref_ca, rcsw,
            x0, y0, th0, radius, fp[:8], fp[8], fp[9], fp[10], int(fp[11]), fp[12], fp[13], fp[14], fp[15], fp[16],
        )
        if ffound:
            x, y, th, it, conv = fx, fy, wrap_angle(fth), fit, fconv
            H, g, sq, nres, line_ref, line_res, corner_ref, found = fH, fg, fsq, fn, flr, fres, fcr, True
    r_ok, rx, ry, rth, rH, matched, used, r_it, sum_r2, sum_wr2, from_start = (
        False, x, y, th, np.zeros((3, 3)), 0, 0, 0, 0.0, 0.0, False)
    if do_refine and rpts.shape[0] >= 3 and cur_pts.shape[0] >= 3:
        stride = max(1, math.ceil(cur_pts.shape[0] / rp[0]))
        pc, nc, sc2, sr2 = strided_with_variances(cur_pts, cur_nrm, cur_sig, ref_sig, stride, rp[1])
        m = pc.shape[0]
        used = m
        min_matched = max(6.0, rp[9] * m)
        r_ok, rx, ry, rth, rH, matched, sum_r2, sum_wr2, r_it = refine_in_ref_frame(
            pc, nc, sc2, rpts, rn, sr2, bearings, origin, x, y, th, rp, radius, min_matched)
        moved = x != x0 or y != y0 or th != th0
        if moved and (not r_ok or matched < rp[12] * m):
            other = refine_in_ref_frame(
                pc, nc, sc2, rpts, rn, sr2, bearings, origin, x0, y0, th0, rp, radius, min_matched)
            if other[0] and (not r_ok or other[5] > matched):
                r_ok, rx, ry, rth, rH, matched, sum_r2, sum_wr2, r_it = other
                from_start = True
    return (x, y, th, it, conv, H, g, sq, nres, line_ref, line_res, corner_ref, found,
            r_ok, rx, ry, rth, rH, matched, used, r_it, sum_r2, sum_wr2, from_start)  # fmt: skip


@_jit
def match_summary(  # pragma: no cover - compiled
    x: float, y: float, th: float, cur_e: FloatArray, line_ref: IntArray, ref_e: FloatArray, cur_c: FloatArray,
    corner_ref: IntArray, ref_c: FloatArray, cur_w: FloatArray, cur_cw: FloatArray, corner_weight: float,
    H: FloatArray, sigma2: float, radius: float, degeneracy: float,
) -> tuple[FloatArray, FloatArray, FloatArray, int, int, float, float, FloatArray, float, FloatArray, bool]:
    """What ``feature_matcher._result`` reports, at pose (x, y, th): the correspondences (current line
    endpoints and their feet on the reference lines, then corners to corners: matched_ref, matched_cur (K, 2),
    |residuals| (K,)), matched lines and corners, matched and total feature weight, and the covariance
    (inverse normal matrix H times sigma2), eigenvalue ratio and weakest direction of H with rotation scaled
    by the scene radius, degenerate when the ratio is below ``degeneracy`` (the covariance is then the
    pseudo-inverse's plus 1e6 along the weak direction)."""
    c, s = math.cos(th), math.sin(th)
    nl = 0
    for i in range(line_ref.shape[0]):
        if line_ref[i] >= 0:
            nl += 1
    nc = 0
    for i in range(corner_ref.shape[0]):
        if corner_ref[i] >= 0:
            nc += 1
    K = 2 * nl + nc
    mref = np.empty((K, 2))
    mcur = np.empty((K, 2))
    res = np.empty(K)
    matched_w, total_w, corner_w, corner_total = 0.0, 0.0, 0.0, 0.0
    k = 0
    for i in range(line_ref.shape[0]):
        total_w += cur_w[i]
        j = line_ref[i]
        if j < 0:
            continue
        matched_w += cur_w[i]
        dx, dy = ref_e[j, 1, 0] - ref_e[j, 0, 0], ref_e[j, 1, 1] - ref_e[j, 0, 1]
        ln = max(math.hypot(dx, dy), 1e-12)
        nx, ny = -(dy / ln), dx / ln
        for e in range(2):
            px, py = cur_e[i, e, 0], cur_e[i, e, 1]
            qx, qy = c * px - s * py + x, s * px + c * py + y
            r = (qx - ref_e[j, 0, 0]) * nx + (qy - ref_e[j, 0, 1]) * ny
            mref[k, 0], mref[k, 1] = qx - r * nx, qy - r * ny
            mcur[k, 0], mcur[k, 1] = px, py
            res[k] = abs(r)
            k += 1
    for i in range(corner_ref.shape[0]):
        corner_total += cur_cw[i]
        j = corner_ref[i]
        if j < 0:
            continue
        corner_w += cur_cw[i]
        px, py = cur_c[i, 0], cur_c[i, 1]
        qx, qy = c * px - s * py + x, s * px + c * py + y
        mref[k, 0], mref[k, 1] = ref_c[j, 0], ref_c[j, 1]
        mcur[k, 0], mcur[k, 1] = px, py
        res[k] = math.hypot(qx - ref_c[j, 0], qy - ref_c[j, 1])
        k += 1
    matched_w += corner_weight * corner_w
    total_w += corner_weight * corner_total
    S = np.array([1.0, 1.0, 1.0 / radius])
    Hs = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            Hs[a, b] = H[a, b] * S[a] * S[b]
    evals, evecs = np.linalg.eigh(Hs)
    ratio = evals[0] / max(evals[2], 1e-300)
    weak = evecs[:, 0] * S
    weak = weak / math.sqrt(weak[0] ** 2 + weak[1] ** 2 + weak[2] ** 2)
    degenerate = ratio < degeneracy
    cov = np.empty((3, 3))
    cov[:, :] = np.linalg.pinv(H) * sigma2 + 1e6 * np.outer(weak, weak) if degenerate else np.linalg.inv(H) * sigma2
    return mref, mcur, res, nl, nc, matched_w, total_w, cov, ratio, weak, degenerate


@_jit
def compose(  # pragma: no cover - compiled
    ax: float, ay: float, ath: float, bx: float, by: float, bth: float
) -> tuple[float, float, float]:
    """``SE2(a) @ SE2(b)`` as :class:`lidarslam.geometry.SE2` computes it (theta wrapped)."""
    c, s = math.cos(ath), math.sin(ath)
    return ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ath + bth)


@_jit
def grid_inlier_fractions(  # pragma: no cover - compiled
    pc: FloatArray, nc: FloatArray, sc2: FloatArray, rpts: FloatArray, rn: FloatArray, sr2: FloatArray,
    bearings: FloatArray, origin_inv: FloatArray, base: FloatArray, offsets: FloatArray, gate: float,
    inv_k2: float, min_cos: float, window: int,
) -> FloatArray:
    """Fraction of the current returns within ``gate`` of a reference return of agreeing normal (projective
    association, :func:`point_normal_equations`) at each pose ``base @ offsets[k]`` (K, 3) of the reference
    frame, whose sensor sits at ``origin_inv``'s inverse: ``point_refine.InlierScorer`` over a grid."""
    no_index = np.zeros(0, dtype=np.intp)
    out = np.empty(offsets.shape[0])
    for k in range(offsets.shape[0]):
        tx, ty, tth = compose(base[0], base[1], base[2], offsets[k, 0], offsets[k, 1], wrap_angle(offsets[k, 2]))
        sx, sy, sth = compose(origin_inv[0], origin_inv[1], origin_inv[2], tx, ty, tth)
        matched = point_normal_equations(
            pc, nc, sc2, rpts, rn, sr2, bearings, no_index, sx, sy, sth, gate, inv_k2, min_cos, window)[2]
        out[k] = matched / pc.shape[0]
    return out


@_jit
def polish_normal_equations(  # pragma: no cover - compiled
    pc: FloatArray, nc: FloatArray, sc2: FloatArray, rpts: FloatArray, rn: FloatArray, sr2: FloatArray,
    bearings: FloatArray, x: float, y: float, th: float, line_gate: float, inv_k2: float, min_cos: float,
    window: int, max_segment2: float, gate2: float, field_weight: float,
) -> tuple[FloatArray, FloatArray, int]:
    """:func:`point_normal_equations` (projective, gate ``line_gate``) plus ``field_weight`` times the
    point-to-polyline normal equations (``polish.polyline_normal_equations``, their numpy definition), in one
    pass over the points (one bearing walk for both).

    The polyline joins bearing-ordered reference returns closer than sqrt(max_segment2); a point's partner
    is its foot on the nearest of the segments starting within ``window`` beams of its bearing, counted when
    closer than sqrt(gate2), with unit weight and a 2-D residual (the Gauss-Newton system of a truncated
    Gaussian field around the polyline). Returns H (3, 3), g (3,) and the polyline's matched count."""
    c, s = math.cos(th), math.sin(th)
    H = np.zeros((3, 3))
    g = np.zeros(3)
    matched = 0
    nref = rpts.shape[0]
    nseg = nref - 1
    line_gate2 = line_gate * line_gate
    j0 = 0
    for i in range(pc.shape[0]):
        lx = c * pc[i, 0] - s * pc[i, 1]
        ly = s * pc[i, 0] + c * pc[i, 1]
        qx, qy = lx + x, ly + y
        beta = math.atan2(qy, qx)
        while j0 < nref and bearings[j0] < beta:
            j0 += 1
        while j0 > 0 and bearings[j0 - 1] >= beta:
            j0 -= 1
        lo = max(j0 - window, 0)
        # point to line: the closest reference return around the bearing, its normal
        j = -1
        best = np.inf
        for jj in range(lo, min(j0 + window, nref)):
            d2 = (qx - rpts[jj, 0]) ** 2 + (qy - rpts[jj, 1]) ** 2
            if d2 < best:
                best = d2
                j = jj
        if j >= 0 and best < line_gate2:
            nx, ny = rn[j, 0], rn[j, 1]
            ncx = c * nc[i, 0] - s * nc[i, 1]
            ncy = s * nc[i, 0] + c * nc[i, 1]
            if ncx * nx + ncy * ny > min_cos:
                r = (qx - rpts[j, 0]) * nx + (qy - rpts[j, 1]) * ny
                var = sc2[i] + sr2[j]
                w = 1.0 / (var * (1.0 + r * r * inv_k2 / var))
                ja, jb, jc = nx, ny, ny * lx - nx * ly
                add_weighted_row(H, g, w, ja, jb, jc, r)
        # point to polyline: the foot on the nearest segment around the bearing
        best = np.inf
        fx, fy = 0.0, 0.0
        for jj in range(lo, min(j0 + window, nseg)):
            ax, ay = rpts[jj, 0], rpts[jj, 1]
            dx, dy = rpts[jj + 1, 0] - ax, rpts[jj + 1, 1] - ay
            l2 = dx * dx + dy * dy
            if l2 >= max_segment2:
                continue
            t = min(max(((qx - ax) * dx + (qy - ay) * dy) / max(l2, 1e-12), 0.0), 1.0)
            px, py = ax + t * dx, ay + t * dy
            d2 = (qx - px) ** 2 + (qy - py) ** 2
            if d2 < best:
                best = d2
                fx, fy = px, py
        if best < gate2:
            rx, ry = field_weight * (qx - fx), field_weight * (qy - fy)
            g[0] += rx
            g[1] += ry
            g[2] += -ly * rx + lx * ry
            H[0, 0] += field_weight
            H[1, 1] += field_weight
            H[0, 2] -= field_weight * ly
            H[1, 2] += field_weight * lx
            H[2, 2] += field_weight * (ly * ly + lx * lx)
            matched += 1
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]
    return H, g, matched


@_jit
def polish_projective(  # pragma: no cover - compiled
    cur_pts: FloatArray, cur_nrm: FloatArray, cur_sig: FloatArray, rpts: FloatArray, rn: FloatArray,
    ref_sig: FloatArray, bearings: FloatArray, floor2: float, stride: int, x: float, y: float, th: float,
    line_gate: float, inv_k2: float, min_cos: float, window: int, max_segment2: float, gate2: float,
    field_weight: float, iterations: int, radius: float, damping: float, min_matched: float, conv_t: float,
    conv_r: float,
) -> tuple[float, float, float, int, int, bool]:
    """The final polish (``polish.polish_pose``): Gauss-Newton on the point-to-line cost plus ``field_weight``
    times the point-to-polyline cost (:func:`polish_normal_equations`), in the reference sensor's frame.
    Every ``stride``-th current return is used; the noise variances are the sigmas squared plus ``floor2``.
    Returns the pose, the iterations, the polyline matches of the last one, and False (pose
    unchanged) when fewer than ``min_matched``."""
    pc, nc, sc2, sr2 = strided_with_variances(cur_pts, cur_nrm, cur_sig, ref_sig, stride, floor2)
    x0, y0, th0 = x, y, th
    it, matched = 0, 0
    for k in range(iterations):
        it = k + 1
        H, g, matched = polish_normal_equations(
            pc, nc, sc2, rpts, rn, sr2, bearings, x, y, th, line_gate, inv_k2, min_cos, window, max_segment2,
            gate2, field_weight)
        if matched < min_matched:
            return x0, y0, th0, it, matched, False
        dx, dy, dth = damped_step(H, g, radius, damping)
        x, y, th = x + dx, y + dy, th + dth
        if math.hypot(dx, dy) < conv_t and abs(dth) < conv_r:
            break
    return x, y, wrap_angle(th), it, matched, True
