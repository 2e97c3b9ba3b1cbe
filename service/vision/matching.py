"""Constrained 3-DOF shape-based matching: where is the part in the fingers?

The part can only slide in the grasp plane and turn about the closing axis, so the search runs over
(dx, dy, dtheta) only: a coarse-to-mid pyramid search (``service.vision.search``) gives start poses,
least-squares refinement with the full camera model (``service.vision.refine``) the pose.
``MatchModel`` holds one bundle's model and its geometry, and decides between the searches.
"Not found" is a value (``found`` False with its ``failure``), never an exception.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum

import cv2
import numpy as np

from service.bundle.contract import COARSE_LEVEL, MID_LEVEL, search_rows_arrays
from service.core.camera_model import CameraModel
from service.core.imaging import levels8
from service.vision import kernels
from service.vision.edges import smoothed
from service.vision.match_parameters import DEFAULT, MatchParameters
from service.vision.refine import Refiner
from service.vision.search import PyramidSearch, SearchFrame

class MatchFailure(Enum):
    """Why a match found no pose (the pipeline maps it to a RESULT_CODE)."""

    NONE = ""
    NO_EDGES = "no edges in the window"
    LOW_SCORE = "score below the bundle's minimum"
    OUT_OF_RANGE = "pose outside the search range"


@dataclass(frozen=True)
class MatchResult:
    """Pose of the part in the grasp frame, or not found.

    dx_mm, dy_mm, dtheta_deg: the in-hand offset from the nominal grasp (grasp frame)
    g_T_obj: (4, 4) the measured in-hand pose
    score: Steger similarity of the whole model at the final pose, 0..1 (polarity-invariant)
    fit_score: the same on the points every search fits (body, pins near their base): what
        compares two searches' poses without a bent pin's length weighing in
    """

    found: bool
    score: float
    fit_score: float = 0.0
    dx_mm: float = 0.0
    dy_mm: float = 0.0
    dtheta_deg: float = 0.0
    g_T_obj: np.ndarray | None = None
    residual_px: float = float("nan")
    points: int = 0
    timings_ms: dict = field(default_factory=dict)
    failure: MatchFailure = MatchFailure.NONE
    reason: str = ""  # the failure for a person, with its figures


class MatchModel:
    """A bundle's matching data, prepared once per loaded bundle (a bundle that passed the contract).

    arrays: the bundle arrays (``tmpl_*``, ``finger_mask_bits``); manifest sections:
    camera, inspection_pose.cam_T_g, grasp.g_T_obj, search {dx_mm, dy_mm, dtheta_deg, min_score, window}.
    """

    def __init__(self, manifest: dict, arrays: dict, params: MatchParameters = DEFAULT):
        self.params = params
        self.camera = CameraModel.from_dict(manifest["camera"])
        self.cam_T_g = np.asarray(manifest["inspection_pose"]["cam_T_g"], dtype=np.float64)
        self.g_T_nominal = np.asarray(manifest["grasp"]["g_T_obj"], dtype=np.float64)
        s = manifest["search"]
        self.range_mm = (float(s["dx_mm"]), float(s["dy_mm"]))
        self.range_rad = float(np.radians(s["dtheta_deg"]))
        self.min_score = float(s["min_score"])
        self.angles = np.radians(np.asarray(arrays["tmpl_angles_deg"], dtype=np.float64))
        self.points = np.asarray(arrays["tmpl_points_obj"], dtype=np.float64)
        self.tangents = np.asarray(arrays["tmpl_tangents_obj"], dtype=np.float64)
        self.far_points = np.asarray(arrays["tmpl_far_points_obj"], dtype=np.float64)
        self.flip_normals = np.asarray(arrays["tmpl_flip_normals_obj"], dtype=np.float64)
        self.flippable = np.isfinite(self.far_points[:, 0])
        self.offsets = np.asarray(arrays["tmpl_offsets"])
        self.labels = np.asarray(arrays["tmpl_labels"])
        self.refine_rows = [
            np.flatnonzero(arrays["tmpl_refine"][self.offsets[k] : self.offsets[k + 1]]) + self.offsets[k]
            for k in range(len(self.angles))
        ]
        # per (level, whole pins?): the template rows of the searches, sliced per template
        self.level_rows = {
            (lv, whole): tuple(np.asarray(arrays[name]) for name in search_rows_arrays(lv, whole))
            for lv in (COARSE_LEVEL, MID_LEVEL) for whole in (False, True)
        }
        w, h = self.camera.size
        self.finger_mask = np.unpackbits(arrays["finger_mask_bits"], count=w * h).reshape(h, w).astype(bool)
        # distance (px) of every pixel from the fingers: an edge search must not reach a finger's edge
        self.finger_distance = cv2.distanceTransform((~self.finger_mask).astype(np.uint8), cv2.DIST_L2, 3)
        u0, v0, u1, v1 = (int(x) for x in s["window"])
        scale = 2**COARSE_LEVEL
        # the window, cut to whole coarse pixels so that every level maps exactly onto level 0
        u1 = u0 + (u1 - u0) // scale * scale
        v1 = v0 + (v1 - v0) // scale * scale
        self.window = (u0, v0, u1, v1)
        self.angle_step = float(np.median(np.diff(self.angles))) if len(self.angles) > 1 else np.radians(1.0)
        self.shift_jacobian = self._image_shift_per_mm()
        self.search = PyramidSearch(self)
        self.refiner = Refiner(self)
        self.whole_pins_first = self._body_hidden()

    # ---------------------------------------------------------------- geometry
    def g_T_obj(self, dx_mm: float, dy_mm: float, dtheta_rad: float) -> np.ndarray:
        """``Trans(dx, dy, 0) @ Rot_z(dtheta) @ g_T_nominal`` (written out: this runs per projection)."""
        c, s = np.cos(dtheta_rad), np.sin(dtheta_rad)
        offset = np.array([[c, -s, 0.0, dx_mm], [s, c, 0.0, dy_mm], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        return offset @ self.g_T_nominal

    def project(self, pose, points_obj: np.ndarray) -> np.ndarray:
        """(N, 3) object points -> (N, 2) pixels at in-hand pose (dx, dy, dtheta_rad)."""
        m = self.cam_T_g @ self.g_T_obj(*pose)
        return self.camera.project(points_obj @ m[:3, :3].T + m[:3, 3])

    def model_points(self, rows: np.ndarray, pose) -> np.ndarray:
        """Object-frame model points of ``rows`` as seen from ``pose``: an outline on a face seen
        edge-on at the template pose lies on the face's far edge once the face turns to the camera."""
        p = self.points[rows]
        flip = self.flippable[rows]
        if flip.any():
            m = self.cam_T_g @ self.g_T_obj(*pose)
            centre_obj = -m[:3, :3].T @ m[:3, 3]
            r = rows[flip]
            facing = np.einsum("ij,ij->i", self.flip_normals[r], centre_obj - p[flip]) > 0
            p = p.copy()
            p[np.flatnonzero(flip)[facing]] = self.far_points[r[facing]]
        return p

    def template_of(self, dtheta_rad: float) -> int:
        return int(np.argmin(np.abs(self.angles - dtheta_rad)))

    def rows_at(self, dtheta_rad: float, *, whole: bool, drop_labels: tuple = ()) -> np.ndarray:
        """Model rows of the template nearest ``dtheta_rad``: all of them (``whole``) or those the first
        fit uses (pins near their base), without the pins in ``drop_labels``."""
        k = self.template_of(dtheta_rad)
        rows = np.arange(self.offsets[k], self.offsets[k + 1]) if whole else self.refine_rows[k]
        if drop_labels:
            rows = rows[~np.isin(self.labels[rows], drop_labels)]
        return rows

    def search_rows(self, level: int, k: int, whole_pins: bool) -> np.ndarray:
        """Template k's model rows for a search at ``level`` (pins near their base, or whole)."""
        index, offsets = self.level_rows[(level, whole_pins)]
        return index[offsets[k] : offsets[k + 1]]

    def projected(self, rows: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray]:
        """Pixels and unit image gradient directions (dark -> bright) of model rows at ``pose``."""
        return self.projected_points(rows, pose)[:2]

    def projected_points(self, rows: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``projected`` plus the object-frame model points it used."""
        p = self.model_points(rows, pose)
        uv = self.project(pose, p)
        tip = self.project(pose, p + 0.05 * self.tangents[rows])
        t = tip - uv
        grad = np.stack([t[:, 1], -t[:, 0]], 1)
        grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        return uv, grad, p

    def in_view(self, uv: np.ndarray, margin: float) -> np.ndarray:
        """(N,) bool: pixels at least ``margin`` px inside the search window and from the fingers."""
        return kernels.in_view(uv, self.window, self.finger_distance, margin)

    def _body_hidden(self) -> bool:
        """Whether the fingers hide most of the body: at the nominal pose fewer of the first fit's body
        points are in view than of its pin bases (a radial LED's dome, a TO-92; not a header, a DE-9)."""
        k = self.template_of(0.0)
        rows = self.refine_rows[k]
        seen = self.in_view(self.project((0.0, 0.0, 0.0), self.model_points(rows, (0.0, 0.0, 0.0))), 2.0)
        body = self.labels[rows] == 0
        return int(np.count_nonzero(seen & body)) < int(np.count_nonzero(seen & ~body))

    def _image_shift_per_mm(self) -> np.ndarray:
        """2x2: image shift (du, dv) in level-0 px per mm of (dx, dy), at the nominal pose."""
        k = self.template_of(0.0)
        pts = self.points[self.offsets[k] : self.offsets[k + 1]]
        centre = pts.mean(axis=0, keepdims=True)
        base = self.project((0.0, 0.0, 0.0), centre)[0]
        jx = self.project((0.1, 0.0, 0.0), centre)[0] - base
        jy = self.project((0.0, 0.1, 0.0), centre)[0] - base
        return np.column_stack([jx, jy]) / 0.1

    # ---------------------------------------------------------------- matching
    def prepare(self, image: np.ndarray) -> SearchFrame:
        """The search window of a (H, W) grey frame (uint8, or uint16 scaled to 8-bit levels), ready
        for ``match`` and ``polish``: one frame's pyramid and responses serve every search on it."""
        t0 = time.perf_counter()
        if image.ndim != 2 or image.shape != (self.camera.height, self.camera.width):
            raise ValueError(f"image must be {self.camera.height}x{self.camera.width} grey, got shape {image.shape}")
        u0, v0, u1, v1 = self.window
        return SearchFrame(smoothed(levels8(image[v0:v1, u0:u1])), prepare_ms=_ms(t0))  # smoothed as every edge measurement expects

    def match(self, image: "np.ndarray | SearchFrame", *, whole_pins: bool = False) -> MatchResult:
        """Find the part in a grey frame (or a frame ``prepare`` made of it).

        The first search sees the pins only near their base; when it finds nothing or scores below
        ``second_search_below``, a second one with the whole pins follows (on a part whose body hides
        in the fingers only the leads are left to see).  ``whole_pins`` asks for that second search
        directly: the pipeline's second opinion when the pin check finds a pin bent at the first pose
        (a wrong angle makes straight leads look bent); a pin that disagrees with the rest is left out
        of the fit.  A part whose body the fingers hide (``whole_pins_first``) is searched with its
        whole pins at once: the pin stubs and a sliver of body cannot fix its angle, and the second
        search ran on 63-87 % of an LED's random-look frames (one search instead: same accuracy); its
        pin bases are searched only when the whole model finds nothing (a lead bent far off it).
        """
        t0 = time.perf_counter()
        timings, frame = {}, image
        if not isinstance(frame, SearchFrame):
            frame = self.prepare(image)
            timings["pyramid"] = frame.prepare_ms
        result = self._search(frame, whole_pins or self.whole_pins_first, timings)
        if not whole_pins and result.failure is not MatchFailure.NO_EDGES:
            result = self._second_search(frame, result, timings)
        return replace(result, timings_ms={**timings, "total": _ms(t0)})

    def _second_search(self, frame: SearchFrame, result: MatchResult, timings: dict) -> MatchResult:
        """The other kind of search where the first may have gone wrong, and the better of the two."""
        p = self.params
        if self.whole_pins_first:
            # a lead bent far enough fails the whole model: the pin bases still find the part, and the
            # pin check then names the lead (a reject for a pin defect, not a missing part)
            if result.found:
                return result
            second = self._search(frame, False, {})
            if second.failure is MatchFailure.LOW_SCORE:
                second = self._without_one_pin(frame, second)
            timings["second_search"] = sum(second.timings_ms.values())
            return second if second.found else result
        if result.found and result.score >= p.second_search_below:
            return result
        second = self._search(frame, True, {})
        timings["second_search"] = sum(second.timings_ms.values())
        # the whole model decides (tips included), but a point the two fits share lost costs five
        # gained elsewhere: a whole-pin fit that leans towards a bent lead gains a little on that
        # lead and loses on the body and the pin bases
        lost = max(result.fit_score - second.fit_score, 0.0)
        if second.found and (not result.found or second.score > result.score + p.second_search_gain
                             + p.second_search_loss_weight * lost):
            return second
        return result

    def _search(self, frame: SearchFrame, whole_pins: bool, timings: dict) -> MatchResult:
        """Coarse, mid and fine stages on one prepared frame; ``timings`` (ms) filled per stage."""
        p = self.params
        t = time.perf_counter()
        candidates = self.search.coarse(frame, whole_pins=whole_pins)
        timings["coarse"] = _ms(t)
        if not candidates:
            return MatchResult(False, 0.0, failure=MatchFailure.NO_EDGES, reason=MatchFailure.NO_EDGES.value)

        t = time.perf_counter()
        hypotheses = self.search.mid(frame, candidates, whole_pins=whole_pins)
        timings["mid"] = _ms(t)

        # refine the best distinct hypotheses and keep the better fit: when little of the part is
        # visible (pushed into the fingers, a pin bent) the coarse ranking alone can be wrong
        t = time.perf_counter()
        tried = []
        for _, start in hypotheses:
            # neighbours (an angle step or a pixel apart) converge to the same pose: refine one of them
            if any(abs(start[2] - q[2]) < 1.5 * self.angle_step and np.hypot(start[0] - q[0], start[1] - q[1]) < 0.5
                   for q in tried):
                continue
            tried.append(start)
        best = None
        for start in tried[: p.hypotheses_refined]:
            pose, residual, n_points, bent = self.refiner.refine(frame.level0, start, whole_pins=whole_pins)
            fit = self.refiner.score(frame, pose, drop_labels=bent, whole=False)
            if best is None or fit > best[0] + 0.01:
                best = (fit, pose, residual, n_points, bent)
            if best[0] >= p.second_search_below:
                break  # a right pose's score: the other hypothesis cannot do better
        fit, pose, residual, n_points, bent = best
        score = self.refiner.score(frame, pose, drop_labels=bent)
        timings["refine"] = _ms(t)
        dx, dy, dth = pose
        in_range = self.in_range(pose)
        found = score >= self.min_score and n_points > 0
        failure, reason = MatchFailure.NONE, ""
        if not found:
            failure, reason = MatchFailure.LOW_SCORE, f"score {score:.2f} below {self.min_score:.2f}"
        elif not in_range:
            failure, reason = MatchFailure.OUT_OF_RANGE, MatchFailure.OUT_OF_RANGE.value
        return MatchResult(
            found=found and in_range,
            score=float(score),
            fit_score=float(fit),
            dx_mm=float(dx),
            dy_mm=float(dy),
            dtheta_deg=float(np.degrees(dth)),
            g_T_obj=self.g_T_obj(dx, dy, dth),
            residual_px=float(residual),
            points=int(n_points),
            timings_ms=timings,
            failure=failure,
            reason=reason,
        )

    def in_range(self, pose) -> bool:
        """The pose within the in-hand range the bundle was built for (10 % and 0.1 mm beyond it)."""
        dx, dy, dth = pose
        return (abs(dx) <= self.range_mm[0] * 1.1 + 0.1 and abs(dy) <= self.range_mm[1] * 1.1 + 0.1
                and abs(dth) <= self.range_rad * 1.1)

    def _without_one_pin(self, frame: SearchFrame, result: MatchResult) -> MatchResult:
        """The pin-base pose refitted and scored without each pin in turn, the best if it scores: a lead
        bent far off pulls the pin-base fit of a part whose body hides in the fingers (an LED lead bent
        1.7 mm at the tip: 0.5 deg off, score 0.73 with it, 0.998 without it) and the bent-pin rule
        cannot tell it there; the pin check then names the lead (a pin defect, not a missing part)."""
        start = np.array([result.dx_mm, result.dy_mm, np.radians(result.dtheta_deg)])
        best = None
        for k in np.unique(self.labels[self.labels > 0]):
            pose, residual, n_points, _ = self.refiner.gauss_newton(
                frame.level0, start, drop_labels=(int(k),), first_search_px=self.params.first_search_px)
            if n_points < self.params.min_points:
                continue
            score = self.refiner.score(frame, pose, drop_labels=(int(k),))
            if best is None or score > best[0]:
                best = (score, pose, residual, n_points, int(k))
        if best is None or best[0] < self.min_score or not self.in_range(best[1]):
            return result
        score, pose, residual, n_points, k = best
        dx, dy, dth = pose
        return replace(result, found=True, score=float(score),
                       fit_score=float(self.refiner.score(frame, pose, drop_labels=(k,), whole=False)),
                       dx_mm=float(dx), dy_mm=float(dy), dtheta_deg=float(np.degrees(dth)),
                       g_T_obj=self.g_T_obj(dx, dy, dth), residual_px=float(residual), points=int(n_points),
                       failure=MatchFailure.NONE, reason="")

    def polish(self, image: "np.ndarray | SearchFrame", result: MatchResult) -> MatchResult:
        """Refit a found pose with the whole pins (a pin that disagrees with the rest left out).

        The searches and the first fit trust pins only near their base; on a part whose body hides in
        the fingers (a radial LED) the long leads fix the direction along them and the angle far
        better.  The pipeline calls this on every found pose, bent pins or not (a rejected part's
        reported pose is as good as an accepted one's), also on the whole-pin search's: a second run
        of the fit from where the first stopped is what converges the hard cases (LED 30 deg off axis
        under other looks: 0.10 mm mean with it, 0.13 without; measured 2026-12-16).
        """
        if not result.found:
            return result
        k = self.template_of(np.radians(result.dtheta_deg))
        if len(self.refine_rows[k]) == self.offsets[k + 1] - self.offsets[k]:
            return result  # short pins (a DE-9's tails, a header's): the first fit used them whole already
        frame = image if isinstance(image, SearchFrame) else self.prepare(image)
        start = (result.dx_mm, result.dy_mm, np.radians(result.dtheta_deg))
        pose, residual, n, bent = self.refiner.refine(frame.level0, start, whole_pins=True)
        if n < self.params.min_points or not np.isfinite(residual):
            return result
        dx, dy, dth = pose
        return replace(result, score=self.refiner.score(frame, pose, drop_labels=bent),
                       fit_score=self.refiner.score(frame, pose, drop_labels=bent, whole=False), dx_mm=float(dx),
                       dy_mm=float(dy), dtheta_deg=float(np.degrees(dth)), g_T_obj=self.g_T_obj(dx, dy, dth),
                       residual_px=float(residual), points=int(n))


def _ms(t0: float) -> float:
    return round(1000 * (time.perf_counter() - t0), 3)
