"""One inspection: frame -> match -> pin checks -> correction -> frozen InspectionResult.

The found pose is first refitted with the whole leads (``MatchModel.polish``; a lead that disagrees
with the rest, a bent one, is left out), then the pins are judged at it (``service.vision.pins.metric``:
the metric verdict; the paper's four scores, ``pins.scores``, reported beside it).
When pins fail, the pose is a suspect too: on a part whose body hides in the fingers a wrong angle
makes straight leads look bent, or pushes a lead out of its corridor.  The pose from the whole-pin
search is the second opinion, kept only if every pin is straight there *and* the pins agree with each
other (``pins_agree``: each one's tilt against the others, which no pose changes, within half the
limit).  A pin bent alone never agrees, so no second pose can explain it away, not even by splitting
a bend just over the limit between two leads; leads bent all alike, like a turned part, would be, and
the correction then brings their tips to the holes.  A part whose body hides in the fingers is
searched with its whole pins from the start (``MatchModel.whole_pins_first``): its first pose is
already that opinion.

Correction for insertion (the paper's Eqs. 4-6).  The robot inserts a part held
at the reference in-hand pose ``g_T_obj_ref`` (taught, or the bundle's nominal
grasp) with the gripper at ``base_T_g_ins``.  With the part measured at
``g_T_obj_cur`` the gripper must go to

    base_T_g_new = base_T_g_ins @ g_T_obj_ref @ inv(g_T_obj_cur)

so the correction, as a motion of the gripper frame, is
``C = g_T_obj_ref @ inv(g_T_obj_cur)``; on the grasp manifold it is planar
(translation in the finger plane, rotation about the closing axis).  Reported
in the TCP frame: ``tcp_T_g @ C @ inv(tcp_T_g)`` as (dx mm, dy mm, dtheta deg)
about the TCP's z axis (``tcp_T_g`` from the bundle; identity when the cell
gives none, i.e. TCP axes = grasp axes).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from service.bundle.archive import Bundle
from service.core import transforms as T
from service.vision.matching import MatchFailure, MatchModel, MatchResult
from service.vision.pins.metric import MIN_PINS_FOR_REFERENCE, check_pins, pins_agree
from service.vision.pins.model import PinModel, inspection_crop
from service.vision.pins.occlusion import BodyOutline
from service.vision.pins.scores import score_pins, with_scores
from service.vision.pins.stations import deviation_directions
from service.vision.pins.tip_ends import tip_ends
from service.vision.result import InspectionResult, PinVerdict, ResultCode, worst_pin


def tcp_correction(g_T_obj_ref: np.ndarray, g_T_obj_cur: np.ndarray, tcp_T_g: np.ndarray) -> np.ndarray:
    """(4, 4) the correction as a motion of the TCP, in the TCP frame: ``tcp_T_g @ g_T_obj_ref @
    inv(g_T_obj_cur) @ inv(tcp_T_g)``; the robot inserts at ``base_T_tcp_ins @`` it."""
    return tcp_T_g @ g_T_obj_ref @ T.invert(g_T_obj_cur) @ T.invert(tcp_T_g)


def correction_angles_deg(c: np.ndarray) -> tuple[float, float, float]:
    """(rx, ry, dtheta) deg of a correction's rotation ``c[:3, :3] = Rot_z(dtheta) @ Rot_y(ry) @ Rot_x(rx)``:
    Z-Y'-X'' Euler angles (yaw, pitch, roll; KUKA's A, B, C), so dtheta is also the planar atan2 angle."""
    r = c[:3, :3]
    dtheta = T.in_hand_params(c)[2]
    return (float(np.degrees(np.arctan2(r[2, 1], r[2, 2]))), float(np.degrees(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))),
            float(np.degrees(dtheta)))


def planar_correction(g_T_obj_ref: np.ndarray, g_T_obj_cur: np.ndarray, tcp_T_g: np.ndarray) -> tuple[float, float, float]:
    """(dx mm, dy mm, dtheta deg) of ``tcp_correction``: what a 4-axis robot applies."""
    dx, dy, dtheta = T.in_hand_params(tcp_correction(g_T_obj_ref, g_T_obj_cur, tcp_T_g))
    return dx, dy, float(np.degrees(dtheta))


def frame_size_problem(image: np.ndarray, cam) -> str | None:
    """Why ``image`` is not a grey frame of the bundle's camera, sizes as width x height px; None when it is."""
    if image.ndim == 2 and image.shape == (cam.height, cam.width):
        return None
    size = f"{image.shape[1]}x{image.shape[0]}" if image.ndim >= 2 else str(image.shape)
    grey = "" if image.ndim == 2 else f" with {image.shape[2] if image.ndim == 3 else '?'} channels"
    return f"frame {size} px{grey}, the bundle's camera is {cam.width}x{cam.height}"


def out_of_range_reason(model: MatchModel, pose) -> str:
    """What lies outside ``model.in_range`` for ``pose`` (dx mm, dy mm, dtheta rad: the in-hand offset,
    grasp frame), with the figures: "in-hand offset dx -3.34 mm outside ±2.85 mm"."""
    (rx, ry), rth = model.range_mm, np.degrees(model.range_rad)
    parts = [f"{name} {v:+.2f} {unit} outside ±{lim:.2f} {unit}" for name, v, lim, unit in
             (("dx", pose[0], rx * 1.1 + 0.1, "mm"), ("dy", pose[1], ry * 1.1 + 0.1, "mm"),
              ("dθ", np.degrees(pose[2]), rth * 1.1, "deg")) if abs(v) > lim]
    return "in-hand offset " + ", ".join(parts)


class Inspector:
    """The device's inspection for one loaded bundle (prepared once, then one call per trigger)."""

    def __init__(self, bundle: Bundle):
        self.bundle = bundle
        self.model = MatchModel(bundle.manifest, bundle.arrays)
        self.pins = [PinModel.from_manifest(p) for p in bundle.manifest["pins"]]
        self.body = BodyOutline.from_manifest(bundle.manifest.get("body_outline"))  # hides pins per frame, with the fingers
        self.guard_band_mm = float(bundle.manifest["inspection"]["guard_band_mm"])
        self.pin_reference = bundle.manifest["inspection"].get("pin_reference", "pose")
        # per template: each pin's model edge rows (the paper's scores look at the whole pin)
        labels, offsets = self.model.labels, self.model.offsets
        self._pin_rows = []
        for k in range(len(offsets) - 1):
            rows = {p.index: np.flatnonzero(labels[offsets[k]:offsets[k + 1]] == p.index) + offsets[k] for p in self.pins}
            self._pin_rows.append({i: r for i, r in rows.items() if len(r)})
        tcp_T_g = bundle.manifest["grasp"]["tcp_T_g"]
        self.tcp_T_g = np.eye(4) if tcp_T_g is None else np.asarray(tcp_T_g, dtype=np.float64)

    def check_pins(self, image: np.ndarray, m: MatchResult) -> list[PinVerdict]:
        """Every pin at the found pose: the metric verdict, and beside it the paper's four scores on the pin's
        model edge points of the template nearest the found angle."""
        pose = (m.dx_mm, m.dy_mm, np.radians(m.dtheta_deg))
        edges = {i: (self.model.model_points(rows, pose), self.model.tangents[rows])
                 for i, rows in self._pin_rows[self.model.template_of(pose[2])].items()}
        cam_T_obj = self.model.cam_T_g @ m.g_T_obj
        crop = inspection_crop(image, self.model.camera, cam_T_obj, self.pins, unseen=self.model.finger_mask, body=self.body)
        verdicts = check_pins(crop, self.model.camera, cam_T_obj, self.pins, guard_band_mm=self.guard_band_mm,
                              reference=self.pin_reference)
        active = [p for p in self.pins if p.inspect]
        return with_scores(verdicts, score_pins(crop, self.model.camera, cam_T_obj, active, edges))

    def moved_to_the_pins(self, m: MatchResult, pins: list[PinVerdict], image: np.ndarray) -> MatchResult:
        """With ``pin_reference: pins``: the pose shifted in the grasp plane to where the pins' tips are.

        Across each observed pin, its reference (the other pins' common shift against the pose) is how
        far the tips sit from where the pose puts them along that pin's measuring direction; along each
        straight pin, where its tip end lies (``pins.tip_ends``: a look that shifts the body's edges along
        the leads, a capacitor's can under a side light by 0.3 mm, does not move the leads' ends).  The
        shift is their least-squares fit over the grasp plane (a direction no pin measures is left as the
        pose has it).  Insertion needs the tips over their holes: read against each other, the pins say
        where they are better than a pose that scatters by more than their allowance."""
        seen = [(model, v) for model, v in zip(self.pins, pins) if v.observable and "pose_signed_mm" in v.scores]
        if len(seen) < MIN_PINS_FOR_REFERENCE:
            return m
        cam_T_obj = self.model.cam_T_g @ m.g_T_obj
        directions = deviation_directions(self.model.camera, cam_T_obj, [p for p, _ in seen])
        rows = [T.rotate_vectors(m.g_T_obj, directions)[:, :2]]
        values = [np.array([v.scores["pose_signed_mm"] - v.scores["signed_mm"] for _, v in seen])]
        straight = [p for p, v in seen if v.ok]
        crop = inspection_crop(image, self.model.camera, cam_T_obj, straight, unseen=self.model.finger_mask, body=self.body)
        ends = tip_ends(crop, self.model.camera, cam_T_obj, straight)
        if ends:
            axes = np.stack([(p.tip_mm - p.base_mm) / p.length_mm for p in straight if p.index in ends])
            rows.append(T.rotate_vectors(m.g_T_obj, axes)[:, :2])
            values.append(np.array([ends[p.index] for p in straight if p.index in ends]))
        shift = np.linalg.lstsq(np.concatenate(rows), np.concatenate(values), rcond=0.05)[0]
        dx, dy, dth = m.dx_mm + float(shift[0]), m.dy_mm + float(shift[1]), np.radians(m.dtheta_deg)
        return replace(m, dx_mm=dx, dy_mm=dy, g_T_obj=self.model.g_T_obj(dx, dy, dth))

    def reference_pose(self, reference_g_T_obj) -> np.ndarray:
        """The reference in-hand pose of the correction: the taught one, or the bundle's nominal grasp."""
        return self.model.g_T_nominal if reference_g_T_obj is None else np.asarray(reference_g_T_obj, dtype=np.float64)

    def inspect(self, image: np.ndarray, *, reference_g_T_obj: np.ndarray | None = None) -> InspectionResult:
        """Inspect one grey frame; every failure is a reject with its ResultCode (never an exception)."""
        t0 = time.perf_counter()
        cam = self.model.camera
        problem = frame_size_problem(image, cam)
        if problem:
            return InspectionResult(ResultCode.CAMERA_FAULT, message=problem)
        frame = self.model.prepare(image)  # one pyramid for the search, the second opinion and the refit
        m = self.model.match(frame)
        timings = {"match_pyramid": frame.prepare_ms,
                   **{f"match_{k}": v for k, v in m.timings_ms.items() if k != "total"}, "match": _ms(t0)}
        if m.failure is MatchFailure.OUT_OF_RANGE:  # a pose was measured: its correction (result.py's rule)
            dx, dy, dth = planar_correction(self.reference_pose(reference_g_T_obj), m.g_T_obj, self.tcp_T_g)
            return InspectionResult(ResultCode.POSE_OUT_OF_RANGE, correction_dx_mm=dx, correction_dy_mm=dy,
                                    correction_dtheta_deg=dth, match_score=m.score,
                                    timings_ms={**timings, "total": _ms(t0)},
                                    message=out_of_range_reason(self.model, (m.dx_mm, m.dy_mm, np.radians(m.dtheta_deg))),
                                    g_T_obj=tuple(float(x) for x in m.g_T_obj.ravel()))
        if not m.found:
            return InspectionResult(ResultCode.PART_NOT_FOUND, match_score=m.score, timings_ms={**timings, "total": _ms(t0)},
                                    message=m.reason)
        # let the whole leads fix the pose before the pins are judged at it (a lead that disagrees with
        # the rest, a bent one, is left out of that fit)
        t = time.perf_counter()
        m = self.model.polish(frame, m)
        timings["polish"] = _ms(t)
        t = time.perf_counter()
        pins = self.check_pins(image, m)
        # the second opinion (see the module docstring); a part searched with its whole pins already has it
        if any(not p.ok for p in pins) and not self.model.whole_pins_first:
            t2 = time.perf_counter()
            second = self.model.polish(frame, self.model.match(frame, whole_pins=True))
            timings["second_opinion"] = _ms(t2)
            again = self.check_pins(image, second) if second.found else []
            if again and all(p.ok for p in again) and pins_agree(again, self.pins, guard_band_mm=self.guard_band_mm):
                m, pins = second, again
        if self.pin_reference == "pins":
            m = self.moved_to_the_pins(m, pins, image)
        timings["pins"] = _ms(t)
        failed = [p for p in pins if not p.ok]
        dx, dy, dth = planar_correction(self.reference_pose(reference_g_T_obj), m.g_T_obj, self.tcp_T_g)
        code = ResultCode.PIN_DEFECT if failed else ResultCode.ACCEPT
        message = "; ".join(
            f"pin {p.index} tip deviation {p.tip_deviation_mm:.3f} mm, limit {p.limit_mm:.3f} mm "
            f"(guard band {self.guard_band_mm:.3f} mm)" if p.observable
            else f"pin {p.index} not observable" for p in failed
        )
        timings["total"] = _ms(t0)
        return InspectionResult(
            code=code,
            correction_dx_mm=dx,
            correction_dy_mm=dy,
            correction_dtheta_deg=dth,
            match_score=m.score,
            worst_pin_score=worst_pin(pins, self.guard_band_mm),
            pins=tuple(pins),
            timings_ms=timings,
            message=message,
            g_T_obj=tuple(float(x) for x in m.g_T_obj.ravel()),
        )


def _ms(t0: float) -> float:
    return round(1000 * (time.perf_counter() - t0), 3)
