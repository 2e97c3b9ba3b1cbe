"""The matcher's inner loops compiled with numba (the ``device`` extra), point by point.

The same kernels as ``service.vision.kernels.numpy_form`` (read its docstring), written as loops that numba
compiles to machine code: a Gauss-Newton iteration on ~800 points is a few dozen numpy calls of a
few microseconds each, most of its time; compiled it is the arithmetic.  Importing this module
needs numba; ``service.vision.kernels.current`` falls back to the numpy form without it.  ``cache=True``
keeps the machine code on disk (``NUMBA_CACHE_DIR``, else ``__pycache__``); ``warm_up`` compiles or
loads every kernel with the types the device uses, so that the first trigger is not slow.  The kernels
release the GIL (``nogil``): the daemon's event loop answers the PLC while one runs.

The camera model is OpenCV's up to the rational and thin-prism terms (12 coefficients); a tilted
sensor (14) is left to the numpy form (``supports``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from service.vision.edges import PROFILE_STEP_PX
from service.vision.kernels.types import NEAREST_REACH, STEPS, EdgeStep, FitPoints


def supports(dist: np.ndarray) -> bool:
    """Whether the kernels model this distortion (not OpenCV's tilted-sensor terms)."""
    return len(dist) <= 12 or not np.any(dist[12:])


def _distortion_of(dist: np.ndarray) -> tuple[np.ndarray, bool]:
    """((12,) OpenCV's k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4, zeros where ``dist`` has fewer; any non-zero).
    Made per call (a few microseconds): nothing shared between inspection threads."""
    d = np.zeros(12)
    d[: min(len(dist), 12)] = dist[:12]
    return d, bool(np.any(d))


@njit(cache=True, inline="always")
def _project(m, x, y, z, K, d, has_dist):
    """One object point through cam_T_obj ``m`` and the camera: (u, v)."""
    xc = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
    yc = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
    zc = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
    if not has_dist:
        return (K[0, 0] * xc + K[0, 1] * yc + K[0, 2] * zc) / zc, (K[1, 1] * yc + K[1, 2] * zc) / zc
    iz = 1.0 / zc if zc != 0.0 else 1.0
    xn, yn = xc * iz, yc * iz
    r2 = xn * xn + yn * yn
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + d[0] * r2 + d[1] * r4 + d[4] * r6) / (1 + d[5] * r2 + d[6] * r4 + d[7] * r6)
    a1, a2, a3 = 2 * xn * yn, r2 + 2 * xn * xn, r2 + 2 * yn * yn
    xd = xn * radial + d[2] * a1 + d[3] * a2 + d[8] * r2 + d[9] * r4
    yd = yn * radial + d[2] * a3 + d[3] * a1 + d[10] * r2 + d[11] * r4
    return K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]


@njit(cache=True, nogil=True)
def _pose_matrices(pose, cam_T_g, g_T_nominal, with_jac, steps):
    """``numpy_form.pose_matrices`` (``transforms.in_hand_offset`` and the 4x4 products written out: numba cannot
    call the one and its ``@`` needs SciPy's BLAS)."""
    mats = np.empty((4, 4, 4))
    for k in range(4):
        dx, dy, th = pose[0], pose[1], pose[2]
        if with_jac and k > 0:
            if k == 1:
                dx += steps[0]
            elif k == 2:
                dy += steps[1]
            else:
                th += steps[2]
        c, s = np.cos(th), np.sin(th)
        g = np.empty((4, 4))
        for j in range(4):
            g[0, j] = c * g_T_nominal[0, j] - s * g_T_nominal[1, j] + dx * g_T_nominal[3, j]
            g[1, j] = s * g_T_nominal[0, j] + c * g_T_nominal[1, j] + dy * g_T_nominal[3, j]
            g[2, j] = g_T_nominal[2, j]
            g[3, j] = g_T_nominal[3, j]
        for i in range(4):
            for j in range(4):
                mats[k, i, j] = (cam_T_g[i, 0] * g[0, j] + cam_T_g[i, 1] * g[1, j] + cam_T_g[i, 2] * g[2, j]
                                 + cam_T_g[i, 3] * g[3, j])
    return mats


@njit(cache=True, nogil=True)
def _fit_points(pose, cam_T_g, g_T_nominal, rows, points, tangents, far_points, flip_normals, flippable, K, d, has_dist,
                window, finger_distance, margin, offsets, with_jac, steps):
    mats = _pose_matrices(pose, cam_T_g, g_T_nominal, with_jac, steps)
    m = mats[0]
    centre_obj = np.empty(3)
    for j in range(3):  # -R^T t
        centre_obj[j] = -(m[0, j] * m[0, 3] + m[1, j] * m[1, 3] + m[2, j] * m[2, 3])
    n, s = len(rows), len(offsets)
    keep = np.empty(n, np.int64)
    uv = np.empty((n, 2))
    grad = np.empty((n, 2))
    jac = np.zeros((n, 3))
    map_u = np.empty((n, s), np.float32)
    map_v = np.empty((n, s), np.float32)
    u0, v0, u1, v1 = window[0], window[1], window[2], window[3]
    h, w = finger_distance.shape
    kept = 0
    for i in range(n):
        r = rows[i]
        x, y, z = points[r, 0], points[r, 1], points[r, 2]
        if flippable[r]:
            facing = (flip_normals[r, 0] * (centre_obj[0] - x) + flip_normals[r, 1] * (centre_obj[1] - y)
                      + flip_normals[r, 2] * (centre_obj[2] - z))
            if facing > 0:
                x, y, z = far_points[r, 0], far_points[r, 1], far_points[r, 2]
        u, v = _project(m, x, y, z, K, d, has_dist)
        tu, tv = _project(m, x + 0.05 * tangents[r, 0], y + 0.05 * tangents[r, 1], z + 0.05 * tangents[r, 2], K, d, has_dist)
        gu, gv = tv - v, -(tu - u)
        norm = max(np.sqrt(gu * gu + gv * gv), 1e-12)
        gu, gv = gu / norm, gv / norm
        if not (u >= u0 + margin and v >= v0 + margin and u < u1 - 1 - margin and v < v1 - 1 - margin):
            continue
        iu = min(max(int(np.round(u)), 0), w - 1)
        iv = min(max(int(np.round(v)), 0), h - 1)
        if not finger_distance[iv, iu] > margin:
            continue
        keep[kept] = i
        uv[kept, 0], uv[kept, 1] = u, v
        grad[kept, 0], grad[kept, 1] = gu, gv
        if with_jac:
            for k in range(3):
                pu, pv = _project(mats[k + 1], x, y, z, K, d, has_dist)
                jac[kept, k] = ((pu - u) * gu + (pv - v) * gv) / steps[k]
        ru, rv = u - u0, v - v0
        for j in range(s):
            map_u[kept, j] = np.float32(ru + offsets[j] * gu)
            map_v[kept, j] = np.float32(rv + offsets[j] * gv)
        kept += 1
    return keep[:kept], uv[:kept], grad[:kept], jac[:kept], map_u[:kept], map_v[:kept]


@njit(cache=True, inline="always")
def _derivative(prof, i, k):
    """dI/dt of row i's profile at sample k + 1 (float64, as the numpy form)."""
    return (np.float64(prof[i, k + 2]) - np.float64(prof[i, k])) / (2 * PROFILE_STEP_PX)


@njit(cache=True, inline="always")
def _peak_offset(prof, i, offsets, k, peak, sign, min_strength):
    """(offset px or NaN, |peak|) of the edge of polarity ``sign`` peaking at derivative k (edges._strongest)."""
    n = prof.shape[1] - 2
    kc = min(max(k, 1), n - 2)
    a = np.log(max(sign * _derivative(prof, i, kc - 1), 1e-6))
    b = np.log(max(sign * _derivative(prof, i, kc), 1e-6))
    c = np.log(max(sign * _derivative(prof, i, kc + 1), 1e-6))
    denom = a - 2 * b + c
    frac = 0.5 * (a - c) / denom if abs(denom) > 1e-12 else 0.0
    frac = min(max(frac, -0.5), 0.5)
    if k > 0 and k < n - 1 and peak > min_strength:
        return offsets[1 + kc] + frac * PROFILE_STEP_PX, abs(peak)
    return np.nan, abs(peak)


@njit(cache=True, nogil=True)
def _edge_offsets(prof, offsets, min_strength, reach_px, dominance):
    n = prof.shape[0]
    t_all = np.empty(n)
    sigma = NEAREST_REACH * offsets[-1]
    for i in range(n):
        k_max, k_min, w_max, w_min = 0, 0, -np.inf, np.inf  # both polarities' edge (strength x nearness) in one pass
        for k in range(prof.shape[1] - 2):
            d = _derivative(prof, i, k)
            w = d * np.exp(-0.5 * (offsets[k + 1] / sigma) ** 2)
            if w > w_max:
                k_max, w_max = k, w
            if w < w_min:
                k_min, w_min = k, w
        d_max, d_min = _derivative(prof, i, k_max), _derivative(prof, i, k_min)
        t_same, s_same = _peak_offset(prof, i, offsets, k_max, d_max, 1.0, min_strength)
        t_other, s_other = _peak_offset(prof, i, offsets, k_min, -d_min, -1.0, min_strength)
        w_same = s_same * np.exp(-0.5 * (t_same / reach_px) ** 2) if np.isfinite(t_same) else 0.0
        w_other = s_other * np.exp(-0.5 * (t_other / reach_px) ** 2) if np.isfinite(t_other) else 0.0
        t_all[i] = t_other if w_other > dominance * w_same else t_same
    return t_all


@njit(cache=True, nogil=True)
def _edge_step(prof, offsets, jac, min_strength, reach_px, dominance, tukey_sigmas, floor_px, min_points):
    r_all = -_edge_offsets(prof, offsets, min_strength, reach_px, dominance)
    n = prof.shape[0]
    found = 0
    for i in range(n):
        if np.isfinite(r_all[i]):
            found += 1
    if found < min_points:
        return found, np.zeros(3), np.nan, 0, r_all
    r = np.empty(found)
    jf = np.empty((found, 3))
    k = 0
    for i in range(n):
        if np.isfinite(r_all[i]):
            r[k] = r_all[i]
            jf[k] = jac[i]
            k += 1
    scale = 1.4826 * np.median(np.abs(r - np.median(r)))
    c = max(tukey_sigmas * scale, floor_px)
    a = 1e-9 * np.eye(3)
    b = np.zeros(3)
    sw, swr, used = 0.0, 0.0, 0
    for i in range(found):
        if abs(r[i]) < c:
            q = 1 - (r[i] / c) ** 2
            wi = q * q
        else:
            wi = 0.0
        for p in range(3):
            b[p] -= jf[i, p] * wi * r[i]
            for q_ in range(3):
                a[p, q_] += jf[i, p] * wi * jf[i, q_]
        sw += wi
        swr += wi * r[i] ** 2
        used += wi != 0.0
    return found, _solve3(a, b), np.sqrt(swr / max(sw, 1e-9)), used, r_all


@njit(cache=True, inline="always")
def _solve3(a, b):
    """x with a x = b for a symmetric positive definite 3x3 ``a`` (Cholesky)."""
    l00 = np.sqrt(a[0, 0])
    l10 = a[1, 0] / l00
    l20 = a[2, 0] / l00
    l11 = np.sqrt(a[1, 1] - l10 * l10)
    l21 = (a[2, 1] - l20 * l10) / l11
    l22 = np.sqrt(a[2, 2] - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x = np.empty(3)
    x[2] = y2 / l22
    x[1] = (y1 - l21 * x[2]) / l11
    x[0] = (y0 - l10 * x[1] - l20 * x[2]) / l00
    return x


@njit(cache=True, nogil=True)
def _coarse_totals(maps, flat, shift, starts):
    n_t, n_s = len(starts), len(shift)
    out = np.zeros((n_t, n_s))
    for t in range(n_t):
        end = starts[t + 1] if t + 1 < n_t else len(flat)
        for p in range(starts[t], end):
            f = flat[p]
            for j in range(n_s):
                out[t, j] += maps[f + shift[j]]
    return out


@njit(cache=True, nogil=True)
def _shift_totals(uv, grad, maps, valid, u0, v0, scale, w, h, pad, stride, shift, n_bins):
    n_s = len(shift)
    total = np.zeros(n_s)
    seen = np.zeros(n_s, np.float32)
    inside = 0
    for i in range(len(uv)):
        pu = np.int64(np.round((uv[i, 0] - u0) / scale))
        pv = np.int64(np.round((uv[i, 1] - v0) / scale))
        if pu < 0 or pv < 0 or pu >= w or pv >= h:
            continue
        inside += 1
        a = np.mod(np.arctan2(grad[i, 1], grad[i, 0]), np.pi)
        b = np.int64(np.round(a / (np.pi / n_bins))) % n_bins
        base = (pv + pad) * stride + pu + pad
        for j in range(n_s):
            total[j] += maps[b, base + shift[j]]
            seen[j] += valid[base + shift[j]]
    return total, seen, inside


def coarse_totals(maps, flat, shift, starts):
    """``numpy_form.coarse_totals`` compiled."""
    return _coarse_totals(maps, flat, shift, starts)


def shift_totals(uv, grad, maps, valid, origin, scale, size, pad, stride, shift, n_bins):
    """``numpy_form.shift_totals`` compiled."""
    return _shift_totals(uv, grad, maps, valid, float(origin[0]), float(origin[1]), float(scale), int(size[0]),
                         int(size[1]), int(pad), int(stride), shift, int(n_bins))


def fit_points(pose, cam_T_g, g_T_nominal, rows, points, tangents, far_points, flip_normals, flippable, K, dist,
               window, finger_distance, margin, offsets, with_jac, project=None) -> FitPoints:
    """``numpy_form.fit_points`` compiled (``project`` unused: the camera model is built in)."""
    d, has_dist = _distortion_of(dist)
    return FitPoints(*_fit_points(pose, cam_T_g, g_T_nominal, np.asarray(rows, np.int64), points, tangents, far_points, flip_normals,
                                  flippable, K, d, has_dist, np.asarray(window, np.int64), finger_distance,
                                  float(margin), offsets, with_jac, STEPS))


def edge_offsets(prof, offsets, min_strength, reach_px, dominance) -> np.ndarray:
    """``numpy_form.edge_offsets`` compiled."""
    return _edge_offsets(prof, offsets, float(min_strength), float(reach_px), float(dominance))


def edge_step(prof, offsets, jac, min_strength, reach_px, dominance, tukey_sigmas, floor_px, min_points) -> EdgeStep:
    """``numpy_form.edge_step`` compiled."""
    found, delta, residual, used, r = _edge_step(prof, offsets, jac, float(min_strength), float(reach_px),
                                                 float(dominance), float(tukey_sigmas), float(floor_px), int(min_points))
    return EdgeStep(int(found), delta, float(residual), int(used), r)


_warm = False


def warm_up() -> None:
    """Compile (first run) or load from the cache every kernel with the argument types the matcher passes,
    once per process (``service.vision.kernels.start_warm_up`` runs it in the background when the first recipe loads)."""
    global _warm
    if _warm:
        return
    eye, one = np.eye(4), np.ones((1, 3))
    eye[2, 3] = 100.0
    for has_dist in (False, True):
        _fit_points(np.zeros(3), eye, np.eye(4), np.zeros(1, np.int64), np.zeros((1, 3)), one, one, one,
                    np.zeros(1, bool), np.eye(3), np.zeros(12), has_dist, np.array([-9, -9, 9, 9]),
                    np.ones((2, 2), np.float32), 1.0, np.zeros(3), True, STEPS)
    _edge_step(np.ones((2, 5), np.float32), np.arange(5.0), np.ones((2, 3)), 2.0, 2.0, 4.0, 4.685, 0.5, 1)
    _edge_offsets(np.ones((2, 5), np.float32), np.arange(5.0), 2.0, 2.0, 4.0)
    _coarse_totals(np.ones(4, np.float32), np.zeros(2, np.int32), np.zeros(2, np.int32), np.zeros(1, np.int64))
    _shift_totals(np.zeros((1, 2)), np.ones((1, 2)), np.ones((8, 4), np.float32), np.ones(4, np.float32), 0.0, 0.0,
                  2.0, 1, 1, 0, 2, np.zeros(1, np.int64), 8)
    _warm = True
