"""Constrained 3-DOF shape-based matching: where is the part in the fingers?

The part can only slide in the grasp plane and turn about the closing axis, so the search runs over
(dx, dy, dtheta) only: a coarse-to-mid pyramid search (``service.vision.search``) gives start poses,
least-squares refinement with the full camera model (``service.vision.refine``) the pose.
``MatchModel`` is one bundle's part model (``service.vision.part_model``) that composes the two and
decides between the searches.
"Not found" is a value (``found`` False with its ``failure``), never an exception.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from service.core.imaging import levels8
from service.vision.edges import smoothed
from service.vision.match_parameters import DEFAULT, MatchParameters
from service.vision.part_model import PartModel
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


class MatchModel(PartModel):
    """A bundle's part model (``PartModel``: its geometry, for every caller) with the matching policy:
    which search runs, when a second one follows, the polish; the pyramid search and the refiner it
    composes are built on the part alone.

    params: the matcher's tuning; kernels: a kernels form (``service.vision.kernels.numpy_form`` or
    ``.compiled``) for every search and fit, or None for the one ``kernels.current`` picks per call
    (the compiled form once warm).  The manifest's ``search.min_score`` is what a found pose must score;
    its ``search.second_search_below``, where commissioning learned one from the cell's good parts, replaces
    the parameters' (a look that scores right poses lower than the set-up's would run the second search
    on most frames); a part with ``short_pins`` does not consult it (its first search starts from the whole
    pins already).
    """

    def __init__(self, manifest: dict, arrays: dict, params: MatchParameters = DEFAULT, kernels=None):
        super().__init__(manifest, arrays)
        # every template's first fit holds the pins whole (a DE-9's tails, a header's: ``first_fit_whole``)
        self.short_pins = all(len(r) == self.offsets[k + 1] - self.offsets[k] for k, r in enumerate(self.refine_rows))
        learned = manifest["search"].get("second_search_below")
        self.params = params if learned is None else replace(params, second_search_below=float(learned))
        self.min_score = float(manifest["search"]["min_score"])
        self.search = PyramidSearch(self, params, kernels)
        self.refiner = Refiner(self, params, kernels)

    def use_kernels(self, form) -> None:
        """Run every search and fit with kernels ``form`` (None: ``kernels.current``'s pick per call)."""
        self.search.kernels = self.refiner.kernels = form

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
        pin bases are searched only when the whole model finds nothing (a lead bent far off it).  A part
        with short pins (``short_pins``: a DE-9, a header) starts its first fit from the whole pins' coarse
        and mid search, as the second search would, so a second one runs only when nothing is found.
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

    def first_search(self, frame: SearchFrame) -> MatchResult:
        """The first search alone, as ``match`` runs it before deciding on a second: what commissioning
        holds the second search's answers against."""
        return self._search(frame, self.whole_pins_first, {})

    def _second_search(self, frame: SearchFrame, result: MatchResult, timings: dict) -> MatchResult:
        """The other kind of search where the first may have gone wrong, and the better of the two."""
        p = self.params
        if self.whole_pins_first:
            # a lead bent far enough fails the whole model: the pin bases still find the part, and the
            # pin check then names the lead (a reject for a pin defect, not a missing part)
            if result.found:
                return result
            t = time.perf_counter()
            second = self._search(frame, False, {})
            timings["second_search"] = _ms(t)
            if second.failure is MatchFailure.LOW_SCORE:
                t = time.perf_counter()
                second = self._without_one_pin(frame, second)
                timings["without_one_pin"] = _ms(t)
            return second if second.found else result
        if result.found and (result.score >= p.second_search_below or self.short_pins):
            return result  # a short-pin part's first search started from its whole pins already
        t = time.perf_counter()
        second = self._search(frame, True, {})
        timings["second_search"] = _ms(t)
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
        # where the first fit holds short pins whole, the start is the whole pins' too: on a held-out look
        # (a commissioned DE-9) the pin-base rows, mostly body, started 0.2-0.3 mm off along dx on 15/200
        # frames, a second minimum of the fit where the body's edges and the pins' disagree; from the
        # whole pins' start 1/200 (0.12 mm at the tips), tips' max error 0.31 -> 0.19 mm
        start_whole = whole_pins or self.short_pins
        t = time.perf_counter()
        candidates = self.search.coarse(frame, whole_pins=start_whole)
        timings["coarse"] = _ms(t)
        if not candidates:
            return MatchResult(False, 0.0, failure=MatchFailure.NO_EDGES, reason=MatchFailure.NO_EDGES.value)

        t = time.perf_counter()
        hypotheses = self.search.mid(frame, candidates, whole_pins=start_whole)
        timings["mid"] = _ms(t)

        # refine the best distinct hypotheses and keep the better fit: when little of the part is
        # visible (pushed into the fingers, a pin bent) the coarse ranking alone can be wrong.  A part
        # whose body hides in the fingers is searched with its whole leads first, and their length fixes
        # the ranking: its best start only (held-out looks: a second start on 32 % of an LED's frames,
        # the same poses without it; a DE-9's whole-pin second search still needs its second start)
        refined = 1 if whole_pins and self.whole_pins_first else p.hypotheses_refined
        t = time.perf_counter()
        tried = []
        for _, start in hypotheses:
            # neighbours (an angle step or a pixel apart) converge to the same pose: refine one of them
            if not any(self._neighbours(start, q) for q in tried):
                tried.append(start)
        best = None
        for start in tried[:refined]:
            t_start = time.perf_counter()
            pose, residual, n_points, bent = self.refiner.refine(frame.level0, start, whole_pins=whole_pins)
            if best is not None:  # the first start's fit scored below a right pose's
                timings["second_hypothesis"] = _ms(t_start)
            fit = self.refiner.score(frame, pose, drop_labels=bent, whole=False)
            if best is None or fit > best[0] + 0.01:
                best = (fit, pose, residual, n_points, bent)
            if best[0] >= p.second_search_below:
                break  # a right pose's score: the other hypothesis cannot do better
        fit, pose, residual, n_points, bent = best
        score = fit if self.first_fit_whole(pose[2]) else self.refiner.score(frame, pose, drop_labels=bent)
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

    def _neighbours(self, a, b) -> bool:
        """Whether two start poses (dx mm, dy mm, dtheta rad) lie within an angle step and a half and 0.5 mm:
        neighbours of the mid search, which converge to the same pose."""
        return abs(a[2] - b[2]) < 1.5 * self.angle_step and np.hypot(a[0] - b[0], a[1] - b[1]) < 0.5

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
        if self.first_fit_whole(np.radians(result.dtheta_deg)):
            return result  # short pins: the first fit used them whole already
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
