"""The matcher's inner loops in numpy: the reference form, and the path without numba.

Gauss-Newton, two steps per iteration with OpenCV's cubic ``remap`` sampling the edge profiles
between them (``service.vision.refine``):

``fit_points``: the model rows projected at a pose (a face outline flipped to its far edge when the
face turns to the camera, see ``PartModel.model_points``), their unit image gradients, the points
inside the window and off the fingers, each one's derivative along its normal with respect to
(dx, dy, dtheta) (the three perturbed poses' projections), and the profile sample maps;
``edge_step``: each profile's edge of either polarity (``service.vision.edges``), the Tukey-weighted
normal equations and the step.

The pyramid search (``service.vision.search``): ``coarse_totals`` sums every template's orientation
responses at every shift; ``shift_totals`` one projected hypothesis' responses at the mid search's
shifts.

``service.vision.kernels.compiled`` is the same arithmetic compiled; both take and return the same
arrays (``kernels.types``) and agree to rounding (tests/service/vision/kernels/).  ``service.vision.
kernels`` picks the form.
"""

from __future__ import annotations

import numpy as np

from service.core import transforms as T
from service.vision.edges import PROFILE_STEP_PX, _strongest
from service.vision.kernels.types import NEAREST_REACH, STEPS, EdgeStep, FitPoints

_PERTURB = np.vstack([np.zeros(3), np.diag(STEPS)])  # the pose, then each numeric derivative's step


def pose_matrices(pose, cam_T_g, g_T_nominal, with_jac: bool) -> np.ndarray:
    """(4, 4, 4) cam_T_obj = cam_T_g @ in_hand_offset(dx, dy, dtheta) @ g_T_nominal at the pose and at the
    pose moved by each derivative step (``PartModel.g_T_obj``, four at once)."""
    poses = pose + _PERTURB if with_jac else np.broadcast_to(pose, (4, 3))
    return cam_T_g @ (T.in_hand_offset(poses[:, 0], poses[:, 1], poses[:, 2]) @ g_T_nominal)


def profile_offsets(search_px: float) -> np.ndarray:
    """(S,) sample offsets (px) along a normal for an edge search of +-``search_px``, one extra per side
    (as ``edges.edge_offsets`` samples)."""
    n = int(round(search_px / PROFILE_STEP_PX))
    return np.arange(-n - 1, n + 2, dtype=np.float64) * PROFILE_STEP_PX


def fit_points(pose, cam_T_g, g_T_nominal, rows, points, tangents, far_points, flip_normals, flippable, K, dist,
               window, finger_distance, margin, offsets, with_jac, project) -> FitPoints:
    """See the module docstring.  pose (3,): dx mm, dy mm, dtheta rad; rows: the model rows; margin: px
    inside the window and from the fingers; offsets (S,): the profile's sample offsets (empty: no maps);
    ``project``: the camera's (N, 3) -> (N, 2) projection."""
    mats = pose_matrices(pose, cam_T_g, g_T_nominal, with_jac)
    centre_obj = -mats[0, :3, :3].T @ mats[0, :3, 3]  # the camera centre in the object frame
    p = points[rows]
    flip = flippable[rows]
    if flip.any():
        r = rows[flip]
        facing = np.einsum("ij,ij->i", flip_normals[r], centre_obj - p[flip]) > 0
        p = p.copy()
        p[np.flatnonzero(flip)[facing]] = far_points[r[facing]]
    m = mats[0]
    uv = project(p @ m[:3, :3].T + m[:3, 3])
    tip = project((p + 0.05 * tangents[rows]) @ m[:3, :3].T + m[:3, 3])
    t = tip - uv
    grad = np.stack([t[:, 1], -t[:, 0]], 1)
    grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    u0, v0 = window[:2]
    keep = np.flatnonzero(in_view(uv, window, finger_distance, margin))
    uv, grad, p = uv[keep], grad[keep], p[keep]
    if with_jac:
        moved = np.concatenate([p @ c[:3, :3].T + c[:3, 3] for c in mats[1:]])
        uv_d = project(moved).reshape(3, len(p), 2)
        jac = np.einsum("kij,ij->ik", uv_d - uv[None], grad) / STEPS
    else:
        jac = np.zeros((len(keep), 3))
    rel = uv - (u0, v0)
    pts = rel[:, None, :] + offsets[None, :, None] * grad[:, None, :]
    return FitPoints(keep, uv, grad, jac, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32))


def in_view(uv: np.ndarray, window, finger_distance: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: pixels at least ``margin`` px inside the window and from the fingers."""
    u0, v0, u1, v1 = window
    ok = (uv[:, 0] >= u0 + margin) & (uv[:, 1] >= v0 + margin) & (uv[:, 0] < u1 - 1 - margin) & (uv[:, 1] < v1 - 1 - margin)
    h, w = finger_distance.shape
    iu = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, w - 1)
    iv = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, h - 1)
    return ok & (finger_distance[iv, iu] > margin)


def nearness(offsets: np.ndarray) -> np.ndarray:
    """(S - 2,) the weight of an edge at each derivative sample: a Gaussian of its distance from the
    profile's start, sigma ``NEAREST_REACH`` times the search's reach."""
    return np.exp(-0.5 * (offsets[1:-1] / (NEAREST_REACH * offsets[-1])) ** 2)


def edge_offsets(prof, offsets, min_strength, reach_px, dominance) -> np.ndarray:
    """(n,) offset (px, NaN: none) of each profile's edge: per polarity the edge where strength times
    ``nearness`` peaks, then the polarity that responds more strongly near the profile's start, the
    set-up's counting ``dominance`` times (see ``edge_step``)."""
    # in float64, so that the compiled form's logarithms agree to the last bits (float32 ones differ by an ulp)
    deriv = np.subtract(prof[:, 2:], prof[:, :-2], dtype=np.float64) / (2 * PROFILE_STEP_PX)
    near = nearness(offsets)
    (t_same, s_same), (t_other, s_other) = (_strongest(offsets, deriv, min_strength, near),
                                            _strongest(offsets, -deriv, min_strength, near))
    w_same, w_other = (np.where(np.isfinite(t), s * np.exp(-0.5 * (t / reach_px) ** 2), 0.0)
                       for t, s in ((t_same, s_same), (t_other, s_other)))
    return np.where(w_other > dominance * w_same, t_other, t_same)


def tukey_weights(r: np.ndarray, tukey_sigmas: float, floor_px: float) -> np.ndarray:
    """Tukey biweights of residuals ``r``: cut off at ``tukey_sigmas`` robust sigmas (MAD), at least ``floor_px``."""
    scale = 1.4826 * np.median(np.abs(r - np.median(r)))
    c = max(tukey_sigmas * scale, floor_px)
    return np.where(np.abs(r) < c, (1 - (r / c) ** 2) ** 2, 0.0)


def edge_step(prof, offsets, jac, min_strength, reach_px, dominance, tukey_sigmas, floor_px, min_points) -> EdgeStep:
    """See the module docstring.  prof (n, S) float32: the profiles sampled at ``offsets``; each point takes
    the edge of the polarity that responds more strongly near its start (the set-up's counting
    ``dominance`` times); the Tukey cut-off is ``tukey_sigmas`` robust sigmas, at least ``floor_px``."""
    t = edge_offsets(prof, offsets, min_strength, reach_px, dominance)
    found = np.isfinite(t)
    n_found = int(found.sum())
    r_all = -t
    if n_found < min_points:
        return EdgeStep(n_found, np.zeros(3), float("nan"), 0, r_all)
    r, jac = r_all[found], jac[found]
    w = tukey_weights(r, tukey_sigmas, floor_px)
    jw = jac * w[:, None]
    delta = np.linalg.solve(jw.T @ jac + 1e-9 * np.eye(3), -(jw.T @ r))
    residual = float(np.sqrt(np.sum(w * r**2) / max(np.sum(w), 1e-9)))
    return EdgeStep(n_found, delta, residual, int(np.count_nonzero(w)), r_all)


def coarse_totals(maps: np.ndarray, flat: np.ndarray, shift: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(templates, shifts) float64: per template the sum of its points' responses ``maps[flat + shift]``
    (``flat`` (P,) every template's points in turn, template t from ``starts[t]``)."""
    return np.add.reduceat(maps[flat[:, None] + shift[None, :]], starts, axis=0, dtype=np.float64)


def shift_totals(uv, grad, maps, valid, origin, scale, size, pad, stride, shift, n_bins):
    """One hypothesis at a pyramid level: (summed responses (shifts,) float64, seen points (shifts,),
    points inside the level's image) of its projected points (``uv`` full-frame px, ``grad`` unit
    gradients) moved by each flat ``shift``; (None, None, n) when fewer than... none inside."""
    pix = np.round((uv - origin) / scale).astype(np.int64)  # pyrDown: level-L pixel i sits at 2^L i
    w, h = size
    inside = (pix[:, 0] >= 0) & (pix[:, 1] >= 0) & (pix[:, 0] < w) & (pix[:, 1] < h)
    pix, bins = pix[inside], orientation_bins(grad[inside], n_bins)
    base = (pix[:, 1] + pad) * stride + pix[:, 0] + pad
    idx = base[:, None] + shift[None, :]
    return maps[bins[:, None], idx].sum(axis=0, dtype=np.float64), valid[idx].sum(axis=0), int(inside.sum())


def orientation_bins(grad: np.ndarray, n_bins: int) -> np.ndarray:
    """Polarity-free orientation of unit gradients (N, 2) in ``n_bins`` bins over 180 degrees."""
    a = np.mod(np.arctan2(grad[:, 1], grad[:, 0]), np.pi)
    return (np.round(a / (np.pi / n_bins)).astype(np.int64)) % n_bins
