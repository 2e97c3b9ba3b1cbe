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
    """One pin in the object frame (mm), its limit, and how it looks.

    ``bar_polarity`` +1: the pin shows brighter than what is beside it, -1 darker, 0 unknown;
    ``bar_width_mm``: the width of that bar (a round lead under coaxial light shows a highlight
    narrower than its diameter).  Both are measured on the part's own render at set-up.
    """

    index: int
    base_mm: np.ndarray
    tip_mm: np.ndarray
    diameter_mm: float
    limit_mm: float
    bar_polarity: int = 0
    bar_width_mm: float | None = None

    @classmethod
    def from_manifest(cls, d: dict) -> "PinModel":
        return cls(
            index=int(d["index"]),
            base_mm=np.asarray(d["base_mm"], dtype=np.float64),
            tip_mm=np.asarray(d["tip_mm"], dtype=np.float64),
            diameter_mm=float(d["diameter_mm"]),
            limit_mm=float(d["allowed_deviation_mm"]),
            bar_polarity=int(d.get("bar_polarity", 0)),
            bar_width_mm=d.get("bar_width_mm"),
        )


@dataclass(frozen=True)
class _Profiles:
    """Intensity profiles across one pin at its stations (rows), sampled at offsets ``t`` (px)."""

    s_mm: np.ndarray  # station distance from the base along the pin
    t: np.ndarray
    profiles: np.ndarray  # (stations, len(t)), NaN rows where the station leaves the image
    mm_per_px: np.ndarray
    tip_px: np.ndarray


def _profiles(img: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pin: PinModel, *,
              reach_mm: float, fractions=np.linspace(0.35, 0.95, _STATIONS)) -> _Profiles:
    length = float(np.linalg.norm(pin.tip_mm - pin.base_mm))
    axis = (pin.tip_mm - pin.base_mm) / length
    s = np.asarray(fractions) * length
    centres = T.apply(cam_T_obj, pin.base_mm + s[:, None] * axis)
    uv = camera.project(centres)
    along = camera.project(centres + 0.1 * T.rotate_vectors(cam_T_obj, axis[None])) - uv
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
    across = np.stack([-along[:, 1], along[:, 0]], 1)
    mm_per_px = centres[:, 2] / camera.K[0, 0]
    reach = float((reach_mm / mm_per_px).max())
    t = np.arange(-reach, reach + _STEP_PX, _STEP_PX)
    pts = uv[:, None, :] + t[None, :, None] * across[:, None, :]
    prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    h, w = img.shape
    inside = np.all((pts >= 1) & (pts < (w - 2, h - 2)), axis=(1, 2))
    prof[~inside] = np.nan
    tip = camera.project(T.apply(cam_T_obj, pin.tip_mm[None]))[0]
    return _Profiles(s, t, prof, mm_per_px, tip)


def calibrate_pin_look(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pin: PinModel) -> tuple[int, float]:
    """(polarity, bar width mm) of a straight pin on a clean render at the nominal pose."""
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    pr = _profiles(img, camera, cam_T_obj, pin, reach_mm=2 * pin.diameter_mm, fractions=(0.5, 0.65, 0.8))
    found = []
    for row, mpp in zip(pr.profiles, pr.mm_per_px):
        if np.all(np.isfinite(row)):
            bar = _bar(row, pr.t, pin.diameter_mm / mpp, polarity=0, tolerance=(0.15, 1.3), cost_width=False)
            if bar is not None:
                found.append((bar[1], bar[2] * mpp))
    if not found:
        return 0, pin.diameter_mm
    polarity = int(np.sign(np.sum([f[0] for f in found])) or 1)
    return polarity, float(np.median([w for p, w in found if p == polarity]))


def check_pins(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
               search_mm: float = 1.5) -> list[PinVerdict]:
    """Per pin: measured tip deviation (mm, image plane) against its limit; unobservable pins fail."""
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    verdicts = []
    for pin in pins:
        width_mm = pin.bar_width_mm or pin.diameter_mm
        pr = _profiles(img, camera, cam_T_obj, pin, reach_mm=search_mm + width_mm)
        measured = np.full(len(pr.s_mm), np.nan)
        for j, (row, mpp) in enumerate(zip(pr.profiles, pr.mm_per_px)):
            if np.all(np.isfinite(row)):
                bar = _bar(row, pr.t, width_mm / mpp, polarity=pin.bar_polarity)
                measured[j] = np.nan if bar is None else bar[0]
        ok_st = np.isfinite(measured)
        if ok_st.sum() < 4:
            verdicts.append(PinVerdict(index=pin.index, ok=False, observable=False, limit_mm=pin.limit_mm,
                                       scores={"stations": int(ok_st.sum())}))
            continue
        dev_mm = measured[ok_st] * pr.mm_per_px[ok_st]
        length = float(np.linalg.norm(pin.tip_mm - pin.base_mm))
        slope, offset = np.polyfit(pr.s_mm[ok_st], dev_mm, 1)
        tip_dev = abs(slope * length + offset)
        fit_rms = float(np.sqrt(np.mean((np.polyval((slope, offset), pr.s_mm[ok_st]) - dev_mm) ** 2)))
        verdicts.append(
            PinVerdict(
                index=pin.index,
                ok=bool(tip_dev <= pin.limit_mm),
                observable=True,
                tip_deviation_mm=float(tip_dev),
                limit_mm=pin.limit_mm,
                scores={"metric_mm": float(tip_dev), "fit_rms_mm": fit_rms, "stations": int(ok_st.sum()),
                        "tip_px": [float(pr.tip_px[0]), float(pr.tip_px[1])]},
            )
        )
    return verdicts


def _bar(profile: np.ndarray, t: np.ndarray, width_px: float, *, polarity: int, tolerance=(0.7, 1.4),
         cost_width: bool = True):
    """The bar of about ``width_px`` nearest t = 0: (centre, polarity, width) in t units, or None.

    A bright bar rises then falls along t, a dark one falls then rises; ``polarity`` 0 takes either.
    """
    d = np.gradient(profile, t)
    strength = np.abs(d).max()
    if strength < 2.0:
        return None
    mag = np.abs(d)
    peaks = np.flatnonzero((mag[1:-1] >= mag[:-2]) & (mag[1:-1] >= mag[2:]) & (mag[1:-1] > 0.25 * strength)) + 1
    best, best_cost = None, np.inf
    for a in peaks:
        for b in peaks:
            if t[b] <= t[a] or np.sign(d[a]) == np.sign(d[b]):
                continue
            sign = 1 if d[a] > 0 else -1
            if polarity and sign != polarity:
                continue
            sep = t[b] - t[a]
            if not tolerance[0] * width_px <= sep <= tolerance[1] * width_px:
                continue
            ca, cb = _peak(mag, t, a), _peak(mag, t, b)
            centre = 0.5 * (ca + cb)
            cost = abs(centre) + (2 * abs(sep - width_px) if cost_width else 0.0) - 0.1 * (mag[a] + mag[b]) / strength
            if cost < best_cost:
                best, best_cost = (centre, sign, cb - ca), cost
    return best


def _peak(mag: np.ndarray, t: np.ndarray, i: int) -> float:
    """Sub-sample position of the peak of ``mag`` at index i (parabola through its neighbours)."""
    a, b, c = mag[i - 1], mag[i], mag[i + 1]
    denom = a - 2 * b + c
    frac = 0.5 * (a - c) / denom if abs(denom) > 1e-12 else 0.0
    return float(t[i] + np.clip(frac, -0.5, 0.5) * (t[1] - t[0]))
