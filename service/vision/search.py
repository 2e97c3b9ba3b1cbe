"""The coarse-to-mid pyramid search of the constrained 3-DOF matcher: where to start refining.

1. coarse: a pyramid level (1/4 resolution) of the search window; per template angle, every image
   shift is scored with the polarity-invariant similarity of Steger (mean |cos| between model and
   image gradient directions), using orientation response maps; finger regions count as unseen;
2. mid: the best candidates are re-scored at 1/2 resolution with the 3-D model projected at
   half-step angles.

Everything that does not depend on the frame (per template and shift: which response-map entries
to add, how many points are seen) is planned once per bundle; a frame's pyramid and response maps
are computed once (``SearchFrame``) and shared by every search on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.bundle.contract import COARSE_LEVEL, MID_LEVEL
from service.vision.kernels.numpy_form import orientation_bins
from service.vision.match_parameters import MatchParameters
from service.vision.part_model import PartModel, PartStage


class SearchFrame:
    """One frame's search window: the smoothed level 0, its pyramid, gradients and orientation
    responses, each computed when first needed and shared by the searches."""

    def __init__(self, level0: np.ndarray, prepare_ms: float = 0.0):
        self.level0 = level0
        self.prepare_ms = prepare_ms
        self._levels = [level0]
        self._gradients = None
        self.maps: dict = {}

    def level(self, n: int) -> np.ndarray:
        while len(self._levels) <= n:
            self._levels.append(cv2.pyrDown(self._levels[-1]))
        return self._levels[n]

    @property
    def gradients(self) -> tuple[np.ndarray, np.ndarray]:
        if self._gradients is None:
            self._gradients = sobel(self.level0)
        return self._gradients


@dataclass(frozen=True)
class _CoarsePlan:
    """The frame-independent part of the coarse search (see ``PyramidSearch._coarse_plan``)."""

    ks: np.ndarray  # template numbers searched
    flat: np.ndarray  # (points,) bin * P + padded pixel index of every template point at zero shift
    shift: np.ndarray  # (shifts,) flat index offset of every shift
    starts: np.ndarray  # (templates,) first point of each template
    sizes: np.ndarray  # (templates,) points per template
    seen: np.ndarray  # (templates, shifts) points off the fingers and inside the window
    du: np.ndarray  # (shifts,) level-2 px
    dv: np.ndarray


class PyramidSearch(PartStage):
    """The coarse and mid searches of one bundle's part model (planned once, then run per frame;
    ``PyramidSearch(part, params, kernels)``)."""

    def __init__(self, part: PartModel, params: MatchParameters, kernels=None):
        super().__init__(part, params, kernels)
        shifts_px = (np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * part.range_mm
                     @ part.shift_jacobian.T)
        # response maps are padded by the largest shift a level's search makes
        self._pad = {COARSE_LEVEL: int(np.ceil(np.abs(shifts_px).max() / 2**COARSE_LEVEL)) + 1,
                     MID_LEVEL: self.p.mid_pad_px}
        self._valid = {lv: self._validity(lv) for lv in self._pad}
        self._unseen = {lv: np.flatnonzero(valid == 0) for lv, (valid, _) in self._valid.items()}
        a = np.pi * np.arange(self.p.orientation_bins) / self.p.orientation_bins
        self._bin_directions = [(np.float32(c), np.float32(s)) for c, s in zip(np.cos(a), np.sin(a))]
        self._coarse = {whole: self._coarse_plan(whole) for whole in (False, True)}

    def _validity(self, level: int) -> tuple[np.ndarray, int]:
        """((P,) 1 inside the window and off the fingers, else 0, row stride) of a level's padded maps."""
        u0, v0, u1, v1 = self.part.window
        w, h = (u1 - u0) // 2**level, (v1 - v0) // 2**level  # the window is cut to whole coarse pixels
        fingers = self.part.finger_mask[v0:v1, u0:u1]
        if level:
            fingers = cv2.resize(fingers.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
        pad = self._pad[level]
        valid = np.zeros((h + 2 * pad, w + 2 * pad), np.float32)
        valid[pad : pad + h, pad : pad + w] = ~fingers
        return valid.ravel(), w + 2 * pad

    def _coarse_plan(self, whole_pins: bool) -> _CoarsePlan:
        """Everything of the coarse search that does not depend on the frame: per template and shift the
        flat indices into the response maps, and how many of its points are seen (off the fingers)."""
        m = self.part
        scale = 2**COARSE_LEVEL
        u0, v0 = m.window[:2]
        reach = self._pad[COARSE_LEVEL]
        valid, stride = self._valid[COARSE_LEVEL]
        du, dv = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
        shift = (dv * stride + du).ravel()
        ks = [k for k in range(len(m.angles)) if abs(m.angles[k]) <= m.range_rad + m.angle_step]
        pix, bins = [], []
        for k in ks:
            uv, grad = m.projected(m.search_rows(COARSE_LEVEL, k, whole_pins), (0.0, 0.0, m.angles[k]))
            pix.append(np.round((uv - (u0, v0)) / scale).astype(np.int64))  # pyrDown: level-L pixel i sits at 2^L i
            bins.append(orientation_bins(grad, self.p.orientation_bins))
        sizes = np.array([len(p) for p in pix])
        starts = np.concatenate([[0], np.cumsum(sizes[:-1])])
        pix = np.concatenate(pix)
        base = (pix[:, 1] + reach) * stride + pix[:, 0] + reach
        # (templates, shifts), one template at a time: all rows x shifts at once was the largest array of an
        # inspector's build (~70 MiB with the largest bundle the caps allow: the daemon's memory peak)
        seen = np.stack([valid[np.clip(base[s:s + n, None] + shift[None, :], 0, len(valid) - 1)].sum(axis=0)
                         for s, n in zip(starts, sizes)])
        flat = np.concatenate(bins) * len(valid) + np.clip(base, reach * (stride + 1), len(valid) - 1 - reach * (stride + 1))
        return _CoarsePlan(np.array(ks), flat.astype(np.int32), shift.astype(np.int32), starts, sizes, seen,
                           du.ravel(), dv.ravel())

    def _response_maps(self, frame: SearchFrame, level: int):
        """(bins, P) orientation responses of a level, padded and zero on the fingers; once per frame."""
        if level not in frame.maps:
            frame.maps[level] = self._compute_response_maps(frame.level(level), level)
        return frame.maps[level]

    def _compute_response_maps(self, level_img: np.ndarray, level: int) -> np.ndarray:
        gu, gv = sobel(level_img)
        mag = cv2.magnitude(gu, gv)
        strong = mag > self.p.min_gradient
        inv = np.where(strong, 1.0 / np.maximum(mag, 1e-6), 0.0).astype(np.float32)
        cu, cv_ = gu * inv, gv * inv
        h, w = level_img.shape
        pad = self._pad[level]
        n_bins = self.p.orientation_bins
        maps = np.zeros((n_bins, h + 2 * pad, w + 2 * pad), np.float32)
        kernel = np.ones((3, 3), np.uint8)
        for b, (c, s) in enumerate(self._bin_directions):  # float32 throughout: half the time of float64
            maps[b, pad : pad + h, pad : pad + w] = cv2.dilate(np.abs(cu * c + cv_ * s), kernel)
        maps = maps.reshape(n_bins, -1)
        maps[:, self._unseen[level]] = 0.0
        return maps

    def coarse(self, frame: SearchFrame, *, whole_pins: bool) -> list:
        """Best (template, du, dv) at level 2 by Steger similarity: a list of (score, dx, dy, dtheta);
        empty when the window holds no edges that match."""
        m = self.part
        plan = self._coarse[whole_pins]
        maps = self._response_maps(frame, COARSE_LEVEL).ravel()
        total = self.kernels.coarse_totals(maps, plan.flat, plan.shift, plan.starts)
        score = np.where(plan.seen >= self.p.min_points, self._ranking(total, plan.seen, plan.sizes[:, None]), 0.0)
        j = np.argmax(score, axis=1)
        best = sorted(((float(score[t, j[t]]), k, int(plan.du[j[t]]), int(plan.dv[j[t]])) for t, k in enumerate(plan.ks)),
                      reverse=True)
        out = []
        inv_j = np.linalg.inv(m.shift_jacobian)
        for s, k, a, b in best[: self.p.coarse_candidates]:
            if s <= 0:
                continue
            dx, dy = inv_j @ (np.array([a, b], dtype=np.float64) * 2**COARSE_LEVEL)
            out.append((s, float(dx), float(dy), float(m.angles[k])))
        return out

    def mid(self, frame: SearchFrame, candidates: list, *, whole_pins: bool) -> list[tuple[float, tuple]]:
        """Re-score candidates at level 1 (angles +-half a step, shifts +-mid_shift_px): (score, pose) per
        candidate, best first."""
        m = self.part
        scale = 2**MID_LEVEL
        pad = self._pad[MID_LEVEL]
        maps = self._response_maps(frame, MID_LEVEL)
        valid, stride = self._valid[MID_LEVEL]
        h, w = frame.level(MID_LEVEL).shape
        reach = self.p.mid_shift_px
        du, dv = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
        shift_flat = (dv * stride + du).ravel()
        inv_j = np.linalg.inv(m.shift_jacobian)
        out = []
        form = self.kernels
        for _, dx, dy, dth in candidates:
            best = (-1.0, (dx, dy, dth))
            for a in (dth - m.angle_step / 2, dth, dth + m.angle_step / 2):
                rows = m.search_rows(MID_LEVEL, m.template_of(a), whole_pins)
                fit = m.fit_points(form, rows, np.array([dx, dy, a]), margin=-np.inf)  # every row, projected
                total, seen, inside = form.shift_totals(fit.uv, fit.grad, maps, valid, np.asarray(m.window[:2], np.float64),
                                                           float(scale), (w, h), pad, stride, shift_flat, self.p.orientation_bins)
                if inside < self.p.min_points:
                    continue
                score = self._ranking(total, seen, len(rows))
                score[seen < self.p.min_points] = 0
                j = int(np.argmax(score))
                if score[j] > best[0]:
                    ddx, ddy = inv_j @ (np.array([du.ravel()[j], dv.ravel()[j]], dtype=np.float64) * scale)
                    best = (float(score[j]), (dx + ddx, dy + ddy, a))
            out.append(best)
        return sorted(out, key=lambda b: -b[0])

    def _ranking(self, total: np.ndarray, seen: np.ndarray, n: int) -> np.ndarray:
        """Similarity of the seen points, plus a small reward for seen evidence.

        Points a hypothesis puts under the fingers are unknowable and do not count
        against it; but between hypotheses that match equally well, the one that
        explains more of the model wins (else a part could hide in the fingers).
        """
        return total / np.maximum(seen, 1) + self.p.hidden_tiebreak * seen / n


def sobel(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
