"""Metric pin check: measure each pin's centre line in the image and its tip's lateral deviation in mm.

At the refined pose every pin's straight model (base, axis, diameter) is
projected; at stations along the pin the intensity profile across it is
searched for the pin's two edges (a rising and a falling edge about one pin
width apart, sub-pixel).  A line through the measured centres, extrapolated to
the tip, gives the tip's deviation from where a straight pin would be, in the
image plane, converted to mm at the pin's depth.  The limit is the hole
clearance, (hole diameter - pin diameter) / 2.  Only the deviation across the
line of sight is observable from one view.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service import transforms as T
from service.camera import CameraModel
from service.result import PinVerdict

_STATIONS = 9
_STEP_PX = 0.5


@dataclass(frozen=True)
class PinModel:
    """One pin in the object frame (mm) and its limit."""

    index: int
    base_mm: np.ndarray
    tip_mm: np.ndarray
    diameter_mm: float
    limit_mm: float

    @classmethod
    def from_manifest(cls, d: dict) -> "PinModel":
        return cls(
            index=int(d["index"]),
            base_mm=np.asarray(d["base_mm"], dtype=np.float64),
            tip_mm=np.asarray(d["tip_mm"], dtype=np.float64),
            diameter_mm=float(d["diameter_mm"]),
            limit_mm=float(d["allowed_deviation_mm"]),
        )


def check_pins(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
               search_mm: float = 1.5) -> list[PinVerdict]:
    """Per pin: measured tip deviation (mm, image plane) against its limit; unobservable pins fail."""
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    h, w = img.shape
    verdicts = []
    for pin in pins:
        length = float(np.linalg.norm(pin.tip_mm - pin.base_mm))
        axis = (pin.tip_mm - pin.base_mm) / length
        s = np.linspace(0.35, 0.95, _STATIONS) * length
        centres = T.apply(cam_T_obj, pin.base_mm + s[:, None] * axis)
        uv = camera.project(centres)
        uv_tip = camera.project(T.apply(cam_T_obj, pin.tip_mm[None]))[0]
        along = camera.project(centres + 0.1 * T.rotate_vectors(cam_T_obj, axis[None])) - uv
        along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
        across = np.stack([-along[:, 1], along[:, 0]], 1)
        mm_per_px = centres[:, 2] / camera.K[0, 0]
        width_px = pin.diameter_mm / mm_per_px
        reach = (search_mm / mm_per_px + width_px).max()
        inside = np.all((uv > reach + 2) & (uv < (w - reach - 2, h - reach - 2)), axis=1)
        measured = np.full(_STATIONS, np.nan)
        t = np.arange(-reach, reach + _STEP_PX, _STEP_PX)
        for j in np.flatnonzero(inside):
            pts = uv[j] + t[:, None] * across[j]
            prof = cv2.remap(img, pts[:, 0].astype(np.float32)[None], pts[:, 1].astype(np.float32)[None],
                             cv2.INTER_CUBIC).ravel()
            measured[j] = _bar_centre(prof, t, width_px[j])
        ok_st = np.isfinite(measured)
        if ok_st.sum() < 4:
            verdicts.append(PinVerdict(index=pin.index, ok=False, observable=False, limit_mm=pin.limit_mm,
                                       scores={"stations": int(ok_st.sum())}))
            continue
        dev_mm = measured[ok_st] * mm_per_px[ok_st]
        slope, offset = np.polyfit(s[ok_st], dev_mm, 1)
        tip_dev = abs(slope * length + offset)
        fit_rms = float(np.sqrt(np.mean((np.polyval((slope, offset), s[ok_st]) - dev_mm) ** 2)))
        verdicts.append(
            PinVerdict(
                index=pin.index,
                ok=bool(tip_dev <= pin.limit_mm),
                observable=True,
                tip_deviation_mm=float(tip_dev),
                limit_mm=pin.limit_mm,
                scores={"metric_mm": float(tip_dev), "fit_rms_mm": fit_rms, "stations": int(ok_st.sum()),
                        "tip_px": [float(uv_tip[0]), float(uv_tip[1])]},
            )
        )
    return verdicts


def _bar_centre(profile: np.ndarray, t: np.ndarray, width_px: float) -> float:
    """Centre (in t units) of the bar of about ``width_px`` nearest t = 0, bright or dark; NaN if none."""
    d = np.gradient(profile, t)
    strength = np.abs(d).max()
    if strength < 2.0:
        return np.nan
    peaks = [i for i in range(1, len(d) - 1) if abs(d[i]) >= abs(d[i - 1]) and abs(d[i]) >= abs(d[i + 1]) and abs(d[i]) > 0.25 * strength]
    best, best_cost = np.nan, np.inf
    for a in peaks:
        for b in peaks:
            if t[b] <= t[a] or np.sign(d[a]) == np.sign(d[b]):
                continue
            sep = t[b] - t[a]
            if not 0.6 * width_px <= sep <= 1.5 * width_px:
                continue
            ca, cb = _refine(d, t, a), _refine(d, t, b)
            centre = 0.5 * (ca + cb)
            cost = abs(centre) + 2 * abs(sep - width_px)
            if cost < best_cost:
                best, best_cost = centre, cost
    return best


def _refine(d: np.ndarray, t: np.ndarray, i: int) -> float:
    a, b, c = abs(d[i - 1]), abs(d[i]), abs(d[i + 1])
    denom = a - 2 * b + c
    frac = 0.5 * (a - c) / denom if abs(denom) > 1e-12 else 0.0
    return float(t[i] + np.clip(frac, -0.5, 0.5) * (t[1] - t[0]))
