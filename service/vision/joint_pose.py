"""One in-hand pose from every view together, with the tilt out of the grasp plane.

Each view's own fit (``MatchModel.match`` / ``polish``) keeps the part on the grasp manifold: slide in
the finger plane, turn about the closing axis (3 DOF).  A part can also sit tilted between the pads;
one camera hardly sees that (a 1 deg tilt about the grasp x axis swings a 25 mm lead's tip 0.44 mm
towards the camera looking along the closing axis), a second view whose line of sight is turned
about the pins sees it as an image shift.  The joint fit minimises every view's point-to-edge
distances at once (the residuals of ``service.vision.refine``: the views' model points projected
through their full camera models, each point's edge of either polarity along its normal, Tukey
weights per view) over

    g_T_obj = Trans(dx, dy, 0) @ Rot_z(dtheta) @ Rot(rx, ry, 0) @ g_T_nominal

(5 DOF: the tilt as a rotation vector in the grasp x-y plane, as the simulated cell draws it).  The
tilt about the pins' own direction moves their tips little and is the weakest direction; a small
prior (``TILT_PRIOR_DEG``) keeps it finite where the views do not fix it.  With ``tilt`` False the
fit is the 3-DOF pose from all views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core import transforms as T
from service.vision.kernels.numpy_form import tukey_weights
from service.vision.refine import Refiner, label_medians
from service.vision.search import SearchFrame

TILT_PRIOR_DEG = 5.0  # one sigma of the tilt prior: far wider than any tilt a part survives the grasp with
_STEPS = np.array([1e-3, 1e-3, 1e-5, 1e-5, 1e-5])  # mm, mm, rad, rad, rad for the numeric derivatives
_SEARCH_PX = (4.0, 2.0, 2.0, 1.5)  # edge search per iteration; the last one repeats
# a step under this moves a 25 mm lead's tip by < 5 um (rx), the tilt about the leads' own axis (ry) far less
_CONVERGED = np.array([2e-3, 2e-3, 2e-5, 2e-4, 5e-4])
_WHOLE_SEARCH_PX = (8.0, 4.0, 2.0, 2.0, 1.5)  # the whole leads: a tilt the views' own fits missed moves tips px


@dataclass(frozen=True)
class JointPose:
    """The pose from all views: ``params`` (dx mm, dy mm, dtheta rad, rx rad, ry rad), its ``g_T_obj``, the
    tilt's size and axis (deg; axis from g's x in the grasp x-y plane), weighted RMS residual (px),
    points used per view and each label's median |residual| (px) over all views at the last step (0
    the body, k pin k: who disagrees); ``found`` False when a view had too few points left."""

    found: bool
    params: tuple
    g_T_obj: np.ndarray
    tilt_deg: float
    tilt_axis_deg: float
    residual_px: float
    points: tuple
    per_label_px: dict

    @property
    def dtheta_deg(self) -> float:
        return float(np.degrees(self.params[2]))


def tilted_g_T_obj(g_T_nominal: np.ndarray, params) -> np.ndarray:
    """``Trans(dx, dy, 0) @ Rot_z(dtheta) @ Rot(rx, ry, 0) @ g_T_nominal`` of ``params`` (5,)."""
    return _tilted_poses(g_T_nominal, np.asarray(params, dtype=np.float64)[None])[0]


def _tilted_poses(g_T_nominal: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(K, 4, 4) ``tilted_g_T_obj`` of each row of ``params`` (K, 5) at once (the fit asks for six per
    view and step: the pose and its five perturbations for the derivatives)."""
    dx, dy, dth, rx, ry = params.T
    angle = np.hypot(rx, ry)
    safe = np.where(angle > 0, angle, 1.0)
    ax, ay = rx / safe, ry / safe
    s, c = np.sin(angle), 1 - np.cos(angle)
    # Rodrigues about the unit axis (ax, ay, 0)
    tilt = np.zeros((len(params), 4, 4))
    tilt[:, 0, 0], tilt[:, 0, 1], tilt[:, 0, 2] = 1 - c * ay**2, c * ax * ay, s * ay
    tilt[:, 1, 0], tilt[:, 1, 1], tilt[:, 1, 2] = c * ax * ay, 1 - c * ax**2, -s * ax
    tilt[:, 2, 0], tilt[:, 2, 1], tilt[:, 2, 2] = -s * ay, s * ax, 1 - c
    tilt[:, 3, 3] = 1.0
    return T.in_hand_offset(dx, dy, dth) @ tilt @ g_T_nominal


def _view_rows(refiner: Refiner, frame: SearchFrame, params, search: float, drop_labels: tuple, whole: bool):
    """One view's residuals (px), their Jacobian (n, 5) and the points' labels at ``params``: ``refine``'s
    measurement through this view's camera, with the tilted pose."""
    part = refiner.part
    pose3 = tuple(params[:3])
    rows = part.rows_at(params[2], whole=whole, drop_labels=drop_labels)
    pts = part.model_points(rows, pose3)
    poses = part.cam_T_g @ _tilted_poses(part.g_T_nominal, np.asarray(params) + np.vstack([np.zeros(5), np.diag(_STEPS)]))
    cam_T_obj = poses[0]
    uv = part.camera.project(T.apply(cam_T_obj, pts))
    tip = part.camera.project(T.apply(cam_T_obj, pts + 0.05 * part.tangents[rows]))
    t = tip - uv
    grad = np.stack([t[:, 1], -t[:, 0]], 1)
    grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    ok = part.in_view(uv, search + 2)
    uv, grad, pts, rows = uv[ok], grad[ok], pts[ok], rows[ok]
    if len(pts) < refiner.p.min_points:
        return None
    u0, v0 = part.window[:2]
    offset = refiner.edge_offsets(frame.level0, uv - (u0, v0), grad, search)
    found = np.isfinite(offset)
    if found.sum() < refiner.p.min_points:
        return None
    uv, grad, pts, offset, rows = uv[found], grad[found], pts[found], offset[found], rows[found]
    moved = np.concatenate([T.apply(c, pts) for c in poses[1:]])
    uv_d = part.camera.project(moved).reshape(len(_STEPS), len(pts), 2)
    jac = np.einsum("kij,ij->ik", uv_d - uv[None], grad) / _STEPS
    return -offset, jac, part.labels[rows]


def label_residuals(views: list[tuple[Refiner, SearchFrame]], params, *, search_px: float = _WHOLE_SEARCH_PX[0]) -> dict:
    """{label: its median |point-to-edge distance| (px) in the view where it is largest} of the whole model
    at ``params`` (5,): who disagrees with the pose (a bend shows in the view it is across, and only there)."""
    out: dict = {}
    for refiner, frame in views:
        got = _view_rows(refiner, frame, np.asarray(params, dtype=np.float64), search_px, (), True)
        if got is None:
            continue
        for k, median in label_medians(got[2], np.abs(got[0])).items():
            out[k] = max(out.get(k, 0.0), median)
    return out


def refine_joint(views: list[tuple[Refiner, SearchFrame]], start, *, tilt: bool = True, whole: bool = True,
                 drop_labels: tuple = (), iterations: int = 8) -> JointPose:
    """Gauss-Newton over every view's residuals from ``start`` ((dx mm, dy mm, dtheta rad) or the 5 params).

    views : one (refiner, prepared frame) per view, the refiners of one bundle's views (one grasp)
    tilt : estimate (rx, ry) too (two or more views); False keeps them at ``start``'s (0 for 3 values)
    whole : fit the whole pins (False: the points each view's first fit uses, pins near their base)
    drop_labels : pins left out of the fit (bent pins)
    """
    if not views:
        raise ValueError("refine_joint needs at least one view")
    g_T_nominal = views[0][0].part.g_T_nominal
    params = np.zeros(5)
    params[: len(start)] = np.asarray(start, dtype=np.float64)
    free = np.arange(5 if tilt else 3)
    prior = np.zeros(5)
    prior[3:] = 1.0 / np.radians(TILT_PRIOR_DEG) ** 2 if tilt else 0.0
    residual, counts = float("nan"), (0,) * len(views)
    for it in range(iterations):
        schedule = _WHOLE_SEARCH_PX if whole else _SEARCH_PX
        search = schedule[min(it, len(schedule) - 1)]
        h, g, sq, wsum, counts, labels, res = np.zeros((5, 5)), np.zeros(5), 0.0, 0.0, [], [], []
        for refiner, frame in views:
            got = _view_rows(refiner, frame, params, search, drop_labels, whole)
            if got is None:
                return JointPose(False, tuple(params), tilted_g_T_obj(g_T_nominal, params), 0.0, 0.0, float("nan"), (), {})
            r, jac, lab = got
            labels.append(lab)
            res.append(np.abs(r))
            p = refiner.p
            w = tukey_weights(r, p.tukey_sigmas, p.tukey_min_px if it >= 2 else search)
            # each view weighs by its points: a view with more edges fixes more, as in one view's fit
            h += (jac * w[:, None]).T @ jac
            g += (jac * w[:, None]).T @ r
            sq += float(np.sum(w * r**2))
            wsum += float(np.sum(w))
            counts.append(int(np.count_nonzero(w)))
        h += np.diag(prior * max(wsum, 1.0) * 1e-4)
        g += prior * max(wsum, 1.0) * 1e-4 * params
        delta = np.zeros(5)
        delta[free] = np.linalg.solve(h[np.ix_(free, free)] + 1e-9 * np.eye(len(free)), -g[free])
        params = params + delta
        residual = float(np.sqrt(sq / max(wsum, 1e-9)))
        if np.all(np.abs(delta) < _CONVERGED):
            break
    rx, ry = params[3], params[4]
    per_label = label_medians(np.concatenate(labels), np.concatenate(res))
    return JointPose(True, tuple(float(x) for x in params), tilted_g_T_obj(g_T_nominal, params),
                     float(np.degrees(np.hypot(rx, ry))), float(np.degrees(np.arctan2(ry, rx))), residual, tuple(counts),
                     per_label)
