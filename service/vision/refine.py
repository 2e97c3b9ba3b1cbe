"""Least-squares refinement of (dx, dy, dtheta) with the full camera model, and the pose's score.

The 3-D model edge points are re-projected at the current pose, their edges found to sub-pixel
precision along the projected normals (``service.vision.edges``), and the point-to-edge distances
minimised with Tukey-weighted Gauss-Newton.  Which way an edge goes (dark to bright or back) is
the set-up render's guess, not a property of the part: each point takes the edge of either polarity
that this frame shows near it, a far edge counting less (``kernels.edge_step``,
``NEAREST_REACH``), so a darker body or a brighter background than the
set-up rendered does not pull the fit onto the wrong edges.  Refining 3-D points through the camera model, not a
2-D template, is what removes the parallax of faces in front of the grasp plane (FACTS: a DE-9's
flange sits 5-6 mm in front of it).  A pin whose points disagree with the rest (a bent pin) is left
out and the fit repeated.  The score is Steger's polarity-invariant similarity at the final pose.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.vision.kernels.numpy_form import profile_offsets
from service.vision.kernels.types import FitPoints
from service.vision.part_model import PartStage
from service.vision.search import SearchFrame

_NO_OFFSETS = np.zeros(0)


class Refiner(PartStage):
    """Gauss-Newton and scoring on one bundle's part model (``Refiner(part, params, kernels)``)."""

    def refine(self, level0: np.ndarray, pose, *, whole_pins: bool = False,
               first_search_px: float | None = None) -> tuple[tuple, float, int, tuple]:
        """Refine; then, if a pin's points disagree with the rest (a bent pin), refine again without it.

        ``first_search_px``: the edge search of the first iteration (default: the parameters' for the
        kind of search).  Returns (pose, residual px, points used, labels of the pins left out)."""
        if first_search_px is None:
            first_search_px = self.p.whole_pin_first_search_px if whole_pins else self.p.first_search_px
        refined, residual, n, per_label = self.gauss_newton(level0, pose, drop_labels=(), whole_pins=whole_pins,
                                                            first_search_px=first_search_px)
        # a pin is bent when it disagrees with the body and with the best-fitting pin: blur moves the
        # edges of every thin pin alike, which is no reason to drop them all
        body = per_label.pop(0, 0.0)
        reference = max(body, min(per_label.values(), default=0.0), 0.05)
        bent = tuple(k for k, m in per_label.items() if m > max(self.p.bent_pin_ratio * reference, self.p.bent_pin_px))
        if bent:
            refined, residual, n, _ = self.gauss_newton(level0, pose, drop_labels=bent, whole_pins=whole_pins,
                                                        first_search_px=first_search_px)
        return refined, residual, n, bent

    def gauss_newton(self, level0: np.ndarray, pose, *, drop_labels: tuple, first_search_px: float,
                     whole_pins: bool = False):
        """Gauss-Newton on point-to-edge distances along the projected normals (Tukey weights).

        Per iteration: the model projected (``kernels.fit_points``), the profiles along the normals sampled
        with one cubic ``cv2.remap``, each point's edge and the step (``kernels.edge_step``).
        Returns (pose, weighted RMS residual px, points used, {label: median |residual| px}).
        """
        m, p, k = self.part, self.p, self.kernels
        pose = np.asarray(pose, dtype=np.float64)
        residual, n_used, per_label, last = float("nan"), 0, {}, None
        for it in range(p.iterations):
            rows = m.rows_at(pose[2], whole=whole_pins, drop_labels=drop_labels)
            search = first_search_px if it == 0 else 4.0 if it == 1 else 2.0
            offsets = profile_offsets(search)
            fit = self.fit_points(rows, pose, margin=search + 2, offsets=offsets, with_jac=True)
            if len(fit.keep) < p.min_points:
                return tuple(pose), residual, 0, {}
            # residual r = n . (p(pose) - q) with q = p + t n: r = -t
            prof = cv2.remap(level0, fit.map_u, fit.map_v, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
            # wide while converging: the few points that fix a weak direction (lead tips) count
            step = k.edge_step(prof, offsets, fit.jac, p.min_edge_strength, p.polarity_reach_px, p.polarity_dominance,
                               p.tukey_sigmas, p.tukey_min_px if it >= 2 else search, p.min_points)
            if step.found < p.min_points:
                return tuple(pose), residual, 0, {}
            delta = step.delta
            pose = pose + delta
            residual, n_used = step.residual, step.used
            last = (rows[fit.keep], step.r)
            if abs(delta[0]) < p.converged_mm and abs(delta[1]) < p.converged_mm and abs(delta[2]) < p.converged_rad:
                break
        if last is not None:  # each label's median distance at the last step: who disagrees (a bent pin)?
            found = np.isfinite(last[1])
            per_label = label_medians(m.labels[last[0][found]], np.abs(last[1][found]))
        return tuple(pose), residual, n_used, per_label

    def fit_points(self, rows: np.ndarray, pose: np.ndarray, *, margin: float, offsets: np.ndarray = _NO_OFFSETS,
                   with_jac: bool = False) -> FitPoints:
        """``PartModel.fit_points`` with this refiner's kernels."""
        return self.part.fit_points(self.kernels, rows, pose, margin=margin, offsets=offsets, with_jac=with_jac)

    def edge_offsets(self, level0: np.ndarray, uv: np.ndarray, grad: np.ndarray, search: float) -> np.ndarray:
        """Offset (px, NaN: none) along each normal to the edge the fit takes (either polarity, ``kernels.
        edge_offsets``) within +-``search`` of window pixels ``uv``: for fits other than this one's (the
        joint pose of several views)."""
        offsets = profile_offsets(search)
        pts = uv[:, None, :] + offsets[None, :, None] * grad[:, None, :]
        prof = cv2.remap(level0, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                         borderMode=cv2.BORDER_REPLICATE)
        return self.kernels.edge_offsets(prof, offsets, self.p.min_edge_strength, self.p.polarity_reach_px,
                                         self.p.polarity_dominance)

    def score(self, frame: SearchFrame, pose, *, drop_labels: tuple = (), whole: bool = True) -> float:
        """Steger's polarity-invariant similarity of the level-0 model at ``pose`` (unseen points
        excluded): the whole model, or (``whole`` False) the points the first fit uses.  The whole
        model's pin tips count: with the body hidden in the fingers, leads shifted along their
        length still match everywhere else."""
        m = self.part
        rows = m.rows_at(pose[2], whole=whole, drop_labels=drop_labels)  # a bent pin is the pin check's business
        fit = self.fit_points(rows, np.asarray(pose, dtype=np.float64), margin=1)
        if len(fit.keep) < self.p.min_points:
            return 0.0
        uv, grad = fit.uv, fit.grad
        u0, v0 = m.window[:2]
        mx = (uv[:, 0] - u0).astype(np.float32).reshape(1, -1)
        my = (uv[:, 1] - v0).astype(np.float32).reshape(1, -1)
        gu, gv = frame.gradients
        iu = cv2.remap(gu, mx, my, cv2.INTER_LINEAR).ravel()
        iv = cv2.remap(gv, mx, my, cv2.INTER_LINEAR).ravel()
        mag = np.hypot(iu, iv)
        cos = np.abs(iu * grad[:, 0] + iv * grad[:, 1]) / np.maximum(mag, 1e-6)
        return float(np.mean(np.where(mag > self.p.min_gradient, cos, 0.0)))


def label_medians(labels: np.ndarray, values: np.ndarray) -> dict:
    """{label: median of its ``values``}: one sort for every label (np.median per label costs ~0.1 ms each)."""
    order = np.lexsort((values, labels))
    labels, values = labels[order], values[order]
    keys, first, counts = np.unique(labels, return_index=True, return_counts=True)
    mid = values[first + (counts - 1) // 2] + values[first + counts // 2]
    return {int(k): float(v) for k, v in zip(keys, 0.5 * mid)}
