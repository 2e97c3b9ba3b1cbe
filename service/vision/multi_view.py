"""One inspection from several views: each view found on its own, one pose from all, the tip in its hole.

A view arrives (``measure``: its frame found by that view's own matcher, the 3-DOF pose of one camera;
the joint fit then refits the whole leads, so no per-view polish); once every view is in, ``combine`` fits one pose to all of them
(``joint_pose.refine_joint``: with two or more views the tilt out of the grasp plane too), rejects a
part tilted beyond the bundle's ``max_tilt_deg`` (``TILTED``), measures every pin in every view at that
pose and solves each tip's deviation vector in the plane across the pin (``pins.circle``): a pin passes
when its length is at most the hole clearance minus the vector guard band.  A pin any view cannot
observe fails.  A view whose own match missed the part (found nothing, or landed out of range) still
takes part in the joint fit from the other views' pose; only when no view found it is the part
rejected, with the first view's code.

Bent pins are left out of the joint fit as in one view's fit: a pin whose points sit far from their
edges against the body's and the best pin's is dropped and the fit repeated (the rule and its figures
are ``MatchParameters``' ``bent_pin_*``).

The correction: ``planar_correction`` of the joint pose, as with one view, plus the correction's turn
about the TCP's x and y axes and its shift along z (``correction_rx_deg``, ``correction_ry_deg``,
``correction_dz_mm``), which a 6-axis robot applies to bring a tilted part's pins upright over their
holes: the rotation is ``Rot_z(dtheta) @ Rot_y(ry) @ Rot_x(rx)`` (``pipeline.correction_angles_deg``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from service.bundle.archive import Bundle
from service.bundle.contract import view_arrays, view_count, view_manifest
from service.vision.joint_pose import JointPose, label_residuals, refine_joint
from service.vision.matching import MatchFailure, MatchResult
from service.vision.pins.circle import deviation_vector
from service.vision.pins.stations import deviation_directions
from service.vision.pipeline import (
    Inspector,
    correction_angles_deg,
    frame_size_problem,
    out_of_range_reason,
    planar_correction,
    tcp_correction,
)
from service.vision.result import InspectionResult, PinVerdict, ResultCode, worst_pin
from service.vision.search import SearchFrame


@dataclass(frozen=True)
class ViewMeasurement:
    """One view's frame, found (``match``, polished) or not, with the prepared frame for the joint fit."""

    view: int
    image: np.ndarray = field(repr=False)
    frame: SearchFrame | None = field(default=None, repr=False)
    match: MatchResult | None = None
    timings_ms: dict = field(default_factory=dict)
    problem: InspectionResult | None = None  # the reject this view alone decides (a camera fault)


TILT_CHECKED_ABOVE_DEG = 0.3  # a tilt above this is checked against each pin left out (``_tilt_or_bend``)
TILT_CARRIED_DEG = 0.3  # ... and put down to one pin's bend when leaving that pin out lowers it by more
# ... and the other pins and the body then sit closer to their edges by this much (mean of their median |residual|;
# a LED tilted 1.8 deg about its leads: -0.01 / -0.03 px, worse without either lead; leads bent 0.4-0.7 deg: 0.033-0.30)
BEND_RELIEF_PX = 0.02


VIEWS_AGREE_MM = 0.3  # views' own poses this close (and VIEWS_AGREE_DEG) start the joint fit from their mean
VIEWS_AGREE_DEG = 1.0


class MultiViewInspector:
    """The inspection of one bundle with one or more views (prepared once; ``measure`` per view, then ``combine``)."""

    def __init__(self, bundle: Bundle):
        self.bundle = bundle
        m = bundle.manifest
        self.view_count = view_count(m)
        self.views = [Inspector(replace(bundle, manifest=view_manifest(m, k), arrays=view_arrays(bundle.arrays, k)))
                      for k in range(self.view_count)]
        self.names = [v.bundle.manifest["inspection_pose"]["name"] for v in self.views]
        insp = m["inspection"]
        self.vector_guard_mm = float(insp["vector_guard_band_mm"] if insp["vector_guard_band_mm"] is not None
                                     else insp["guard_band_mm"])
        self.max_tilt_deg = None if insp["max_tilt_deg"] is None else float(insp["max_tilt_deg"])
        self.tcp_T_g = self.views[0].tcp_T_g

    def measure(self, view: int, image: np.ndarray) -> ViewMeasurement:
        """Find the part in view ``view``'s frame (3-DOF, that view's camera only)."""
        t0 = time.perf_counter()
        insp = self.views[view]
        cam = insp.model.camera
        where = f"view {view} ({self.names[view]})"
        problem = frame_size_problem(image, cam)
        if problem:
            return ViewMeasurement(view, image, problem=InspectionResult(ResultCode.CAMERA_FAULT, message=f"{where}: {problem}"))
        frame = insp.model.prepare(image)
        return ViewMeasurement(view, image, frame, insp.model.match(frame), {"measure": _ms(t0)})

    def inspect(self, images: list[np.ndarray], *, reference_g_T_obj: np.ndarray | None = None) -> InspectionResult:
        """Every view's frame at once (cameras on one trigger, or a replay): ``measure`` each, ``combine``."""
        if len(images) != self.view_count:
            return InspectionResult(ResultCode.VIEW_MISSING, views=self.view_count,
                                    message=f"{len(images)} frame(s) for a bundle of {self.view_count} view(s)")
        return self.combine([self.measure(k, im) for k, im in enumerate(images)], reference_g_T_obj=reference_g_T_obj)

    def combine(self, measured: list[ViewMeasurement], *, reference_g_T_obj: np.ndarray | None = None) -> InspectionResult:
        """The verdict from every view's measurement (in view order; see the module docstring)."""
        t0 = time.perf_counter()
        if [v.view for v in measured] != list(range(self.view_count)):
            return InspectionResult(ResultCode.VIEW_MISSING, views=self.view_count,
                                    message=f"views {[v.view for v in measured]} measured, the bundle needs "
                                            f"{list(range(self.view_count))} in order")
        for v in measured:
            if v.problem is not None:
                return replace(v.problem, views=self.view_count)
        found = [v for v in measured if v.match.found]
        if not found:  # no view found the part: the first view's reason
            m = measured[0].match
            if m.failure is MatchFailure.OUT_OF_RANGE:  # a pose was measured: its correction (result.py's rule)
                dx, dy, dth = planar_correction(self.views[0].reference_pose(reference_g_T_obj), m.g_T_obj, self.tcp_T_g)
                reason = out_of_range_reason(self.views[0].model, (m.dx_mm, m.dy_mm, np.radians(m.dtheta_deg)))
                return InspectionResult(ResultCode.POSE_OUT_OF_RANGE, correction_dx_mm=dx, correction_dy_mm=dy,
                                        correction_dtheta_deg=dth, match_score=m.score, views=self.view_count,
                                        message=f"view 0 ({self.names[0]}): {reason}")
            return InspectionResult(ResultCode.PART_NOT_FOUND, match_score=m.score, views=self.view_count,
                                    message=f"view 0 ({self.names[0]}): {m.reason}")
        timings = {f"view{v.view}_{k}": t for v in measured for k, t in v.timings_ms.items()}
        t = time.perf_counter()
        joint = self._joint_pose(measured, found)
        timings["joint_pose"] = _ms(t)
        first = found[0].match
        if not joint.found:
            return InspectionResult(ResultCode.PART_NOT_FOUND, match_score=first.score, views=self.view_count,
                                    timings_ms={**timings, "total": _ms(t0)}, message="joint fit lost the part")
        c = tcp_correction(self.views[0].reference_pose(reference_g_T_obj), joint.g_T_obj, self.tcp_T_g)
        rx, ry, dth = correction_angles_deg(c)
        common = dict(correction_dx_mm=float(c[0, 3]), correction_dy_mm=float(c[1, 3]), correction_dz_mm=float(c[2, 3]),
                      correction_dtheta_deg=dth, correction_rx_deg=rx, correction_ry_deg=ry,
                      match_score=min(v.match.score for v in found),
                      g_T_obj=tuple(float(x) for x in joint.g_T_obj.ravel()), views=self.view_count, tilt_deg=joint.tilt_deg)
        if not self.views[0].model.in_range(joint.params[:3]):  # as one view's match bounds its pose
            timings["total"] = _ms(t0)
            return InspectionResult(ResultCode.POSE_OUT_OF_RANGE, timings_ms=timings, **common,
                                    message=out_of_range_reason(self.views[0].model, joint.params[:3]))
        if self.view_count > 1 and self.max_tilt_deg is not None and joint.tilt_deg > self.max_tilt_deg:
            timings["total"] = _ms(t0)
            return InspectionResult(ResultCode.TILTED, timings_ms=timings, **common,
                                    message=f"part tilted {joint.tilt_deg:.2f} deg out of the grasp plane, "
                                            f"limit {self.max_tilt_deg:.2f} deg")
        t = time.perf_counter()
        pins = self._pins(measured, joint)
        timings["pins"] = _ms(t)
        failed = [p for p in pins if not p.ok]
        message = "; ".join(
            f"pin {p.index} tip deviation {p.tip_deviation_mm:.3f} mm, limit {p.limit_mm:.3f} mm "
            f"(guard band {self.vector_guard_mm:.3f} mm)" if p.observable else f"pin {p.index} not observable"
            for p in failed)
        timings["total"] = _ms(t0)
        return InspectionResult(ResultCode.PIN_DEFECT if failed else ResultCode.ACCEPT,
                                worst_pin_score=worst_pin(pins, self.vector_guard_mm),
                                pins=tuple(pins), timings_ms=timings, message=message, **common)

    def _joint_pose(self, measured: list[ViewMeasurement], found: list[ViewMeasurement]) -> JointPose:
        """The joint fit over every view from the poses of the views that found the part; pins that
        disagree with the rest left out and refitted."""
        views = [(self.views[v.view].model.refiner, v.frame) for v in measured]
        tilt = self.view_count > 1
        # the body and the pins near their base first (a tilt moves them least), then the whole leads without
        # the pins that disagree with that pose (a bent lead would pull the weak tilt about the leads' axis)
        first = self._first_fit(views, found, tilt)
        if not first.found:  # a view without the part's edges: no pose from all views
            return first
        at = first.params
        bent = self._disagreeing(label_residuals(views, at))
        joint = refine_joint(views, at, tilt=tilt, drop_labels=bent, iterations=6)
        if not joint.found:
            return joint
        more = tuple(k for k in self._disagreeing(joint.per_label_px) if k not in bent)
        if more:
            again = refine_joint(views, joint.params, tilt=tilt, drop_labels=bent + more)
            joint = again if again.found else joint
        if tilt and joint.tilt_deg > TILT_CHECKED_ABOVE_DEG:
            joint = self._tilt_or_bend(views, joint, bent + more)
        return joint

    def _first_fit(self, views, measured: list[ViewMeasurement], tilt: bool) -> JointPose:
        """The body-and-bases fit from the views' mean pose, or, where the views disagree (one view's match
        landed on a wrong pose), from each view's pose: the fit whose whole model scores best over all
        views wins."""
        poses = np.array([(v.match.dx_mm, v.match.dy_mm, np.radians(v.match.dtheta_deg)) for v in measured])
        spread = poses.max(axis=0) - poses.min(axis=0)
        starts = [poses.mean(axis=0)]
        if spread[0] > VIEWS_AGREE_MM or spread[1] > VIEWS_AGREE_MM or spread[2] > np.radians(VIEWS_AGREE_DEG):
            starts = list(poses)
        fits = [f for f in (refine_joint(views, s, tilt=tilt, whole=False, iterations=3) for s in starts) if f.found]
        if not fits:
            return refine_joint(views, starts[0], tilt=tilt, whole=False, iterations=3)
        if len(fits) == 1:
            return fits[0]
        # the whole model's score in every view decides: slid along its leads a fit still finds edges
        # on them, but the tips and the body no longer match
        return max(fits, key=lambda f: sum(refiner.score(frame, f.params[:3]) for refiner, frame in views))

    def _tilt_or_bend(self, views, joint: JointPose, dropped: tuple) -> JointPose:
        """A tilt is the whole part's: leaving any one pin out of the fit keeps it.  A tilt that one pin
        carries (its bend leaning the weak turn about the leads' axis) shrinks by more than
        ``TILT_CARRIED_DEG`` without that pin, and the pin then disagrees with the others' pose; and it
        is that pin's alone: the others then fit better (by ``BEND_RELIEF_PX``), or leaving any other pin
        out keeps at least twice the tilt.  The fit without it is then the pose, the pin is judged there.

        With one lead fewer a two-lead part's turn about its leads is unobservable, so a true tilt about
        them drops without either lead, and the lead left out disagrees as a bent one would: that the
        pin disagrees, or that the tilt drops, proves nothing on its own (a LED tilted 1.8 deg about its
        leads: 0.48 deg without lead 2, 0.74 without lead 1, the others no better; a lead bent 0.45 deg:
        0.11 without it, 0.84 without the other)."""
        candidates = [pin.index for pin in self.views[0].pins if pin.index not in dropped]
        alone = {k: refine_joint(views, joint.params, tilt=True, drop_labels=dropped + (k,), iterations=6)
                 for k in candidates}
        alone = {k: a for k, a in alone.items() if a.found}
        at_joint = label_residuals(views, joint.params)
        best = joint
        for k, a in sorted(alone.items(), key=lambda item: item[1].tilt_deg):
            if a.tilt_deg >= joint.tilt_deg - TILT_CARRIED_DEG:
                break
            at_alone = label_residuals(views, a.params)
            if k not in self._disagreeing(at_alone):
                continue
            others = [j for j in at_joint if j in at_alone and j != k and j not in dropped]
            relief = float(np.mean([at_joint[j] - at_alone[j] for j in others])) if others else 0.0
            rest = [b.tilt_deg for j, b in alone.items() if j != k]
            if relief > BEND_RELIEF_PX or (rest and a.tilt_deg < 0.5 * min(rest)):
                best = a
                break
        return best

    def _disagreeing(self, per_label: dict) -> tuple:
        """Pins whose points sit far from their edges against the body's and the best pin's (``Refiner.refine``'s
        rule and figures, ``MatchParameters.bent_pin_*``)."""
        p = self.views[0].model.params
        per_label = dict(per_label)
        body = per_label.pop(0, 0.0)
        reference = max(body, min(per_label.values(), default=0.0), 0.05)
        return tuple(k for k, r in per_label.items() if r > max(p.bent_pin_ratio * reference, p.bent_pin_px))

    def _pins(self, measured: list[ViewMeasurement], joint: JointPose) -> list[PinVerdict]:
        """Each pin's deviation vector from every view's measurement at the joint pose (``pins.circle``)."""
        dth = joint.dtheta_deg
        per_view, directions = [], []
        for v in measured:
            insp = self.views[v.view]
            at = replace(v.match, dx_mm=joint.params[0], dy_mm=joint.params[1], dtheta_deg=dth, g_T_obj=joint.g_T_obj)
            per_view.append({p.index: p for p in insp.check_pins(v.image, at)})
            directions.append(dict(zip((p.index for p in insp.pins), deviation_directions(
                insp.model.camera, insp.model.cam_T_g @ joint.g_T_obj, insp.pins))))
        out = []
        for k, pin in enumerate(self.views[0].pins):
            checks = [pv[pin.index] for pv in per_view]
            inspected = [c for c, insp in zip(checks, self.views) if insp.pins[k].inspect]
            if not inspected:
                out.append(PinVerdict(pin.index, ok=True, observable=False, checked=False, limit_mm=pin.limit_mm,
                                      scores={"note": "excluded at set-up: no view sees this pin"}))
                continue
            accept = pin.limit_mm - self.vector_guard_mm
            if not all(c.observable for c in inspected):
                blind = [self.names[i] for i, c in enumerate(checks) if self.views[i].pins[k].inspect and not c.observable]
                out.append(PinVerdict(pin.index, ok=False, observable=False, limit_mm=pin.limit_mm,
                                      scores={"not_observable_in": blind, "accept_mm": accept}))
                continue
            # each view's signed deviation across its sight, at least as large as its tilt against the other
            # pins where that counts (as one view's verdict takes the larger of the two)
            signed = np.array([np.copysign(c.tip_deviation_mm, c.scores["signed_mm"]) if self.views[i].pins[k].inspect
                               else np.nan for i, c in enumerate(checks)])
            dirs = np.stack([directions[i][pin.index] for i in range(len(checks))])
            vec = deviation_vector(dirs, signed, pin.tip_mm - pin.base_mm)
            length = float(np.linalg.norm(vec))
            out.append(PinVerdict(pin.index, ok=bool(length <= accept), observable=True, tip_deviation_mm=length,
                                  limit_mm=pin.limit_mm, scores={
                                      "metric_mm": length, "vector_obj_mm": [round(float(x), 5) for x in vec],
                                      "per_view_mm": [None if not np.isfinite(s) else round(float(s), 5) for s in signed],
                                      "accept_mm": accept}))
        return out


def _ms(t0: float) -> float:
    return round(1000 * (time.perf_counter() - t0), 3)
