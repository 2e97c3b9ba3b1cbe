"""A pin as the set-up describes it (``PinModel``) and the smoothed part of a frame that holds the pins
(``Crop``): what the metric check (``pins.metric``) and the paper's scores (``pins.scores``) both read."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.imaging import levels8
from service.vision.pins.occlusion import BodyOutline

PROFILE_STEP_MM = 0.02  # sampling of the bar's template across the pin
SEARCH_MM = 1.5  # the check's search across each pin (mm beyond its width)
_SMOOTH_PX = 1.0


@dataclass(frozen=True)
class PinModel:
    """One pin in the object frame (mm), its limit, and how it looks.

    ``bar_polarity`` +1: the pin shows brighter than what is beside it, -1 darker;
    ``bar_width_mm``: the bar's width at half height (a round lead under coaxial light shows a
    highlight narrower than its diameter); ``bar_contrast``: its height in 8-bit grey levels at
    nominal exposure.  All three are measured on the part's own render at set-up.
    ``bar_offset_mm``, ``bar_reference_deg``, ``bar_slopes_mm_per_deg``: where the bar sits beside the
    projected axis (mm at the pin's depth, across it): the offset at the reference view angles plus the
    slopes times the angles' difference from them (the ``VIEW_ANGLES`` of ``view_angles``); fitted at
    set-up on renders at the inspection pose, so a turned square lead or an off-axis highlight is not a bend.
    ``bar_profile``: the bar's template across the pin (polarity applied, background 0, grey levels,
    ``PROFILE_STEP_MM`` apart, centred on the projected axis), taken on the part's own clean render at
    the inspection pose; the stations find it by matched filtering.
    ``inspect`` False: no in-hand state of the chosen pose shows the pin (set-up); it is not checked.
    Every other pin is checked in every frame; a frame that hides it (``pins.occlusion``) cannot observe it.
    """

    index: int
    base_mm: np.ndarray
    tip_mm: np.ndarray
    diameter_mm: float
    limit_mm: float
    bar_polarity: int = 1
    bar_width_mm: float | None = None
    bar_contrast: float | None = None
    bar_profile: tuple[float, ...] | None = None
    bar_offset_mm: float = 0.0
    bar_reference_deg: tuple[float, ...] | None = None
    bar_slopes_mm_per_deg: tuple[float, ...] | None = None
    inspect: bool = True

    @classmethod
    def from_manifest(cls, d: dict) -> PinModel:
        return cls(
            index=int(d["index"]),
            base_mm=np.asarray(d["base_mm"], dtype=np.float64),
            tip_mm=np.asarray(d["tip_mm"], dtype=np.float64),
            diameter_mm=float(d["diameter_mm"]),
            limit_mm=float(d["allowed_deviation_mm"]),
            bar_polarity=int(d.get("bar_polarity") or 1),
            bar_width_mm=d.get("bar_width_mm"),
            bar_contrast=d.get("bar_contrast"),
            bar_profile=_floats(d.get("bar_profile")),
            bar_offset_mm=float(d.get("bar_offset_mm", 0.0)),
            bar_reference_deg=_floats(d.get("bar_reference_deg")),
            bar_slopes_mm_per_deg=_floats(d.get("bar_slopes_mm_per_deg")),
            inspect=bool(d.get("inspect", True)),
        )

    @cached_property
    def length_mm(self) -> float:  # cached: the check asks for it dozens of times per frame
        return float(np.linalg.norm(self.tip_mm - self.base_mm))

    @property
    def width_mm(self) -> float:
        return float(self.bar_width_mm or self.diameter_mm)

    def bar_offset(self, angles_rad: np.ndarray) -> np.ndarray:
        """Predicted bar offset (mm, across the pin) at stations seen at ``angles_rad`` ((N, 5), ``view_angles``)."""
        if self.bar_reference_deg is None or self.bar_slopes_mm_per_deg is None:
            return np.full(len(angles_rad), self.bar_offset_mm)
        d = np.degrees(angles_rad) - np.asarray(self.bar_reference_deg)
        d = (d + 180.0) % 360.0 - 180.0
        return self.bar_offset_mm + d @ np.asarray(self.bar_slopes_mm_per_deg)


def _floats(v) -> tuple[float, ...] | None:
    return None if v is None else tuple(float(x) for x in v)


@dataclass(frozen=True)
class Crop:
    """The smoothed part of a frame that holds every pin (8-bit grey scale, float32) and its origin (u, v)."""

    image: np.ndarray
    u0: int
    v0: int
    unseen: np.ndarray | None = None  # same crop, True where the fingers or the body hide the pins (``pins.occlusion``)


def pin_crop(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
             reach_mm: float, unseen: np.ndarray | None = None, body: BodyOutline | None = None) -> Crop:
    """Crop around the projected pins plus ``reach_mm`` (and a smoothing margin), smoothed; its unseen mask
    is ``unseen`` (the finger mask, (H, W) bool) with the ``body`` at ``cam_T_obj`` filled in."""
    ends = np.concatenate([np.stack([p.base_mm, p.tip_mm]) for p in pins]) if pins else np.zeros((1, 3))
    cam = T.apply(cam_T_obj, ends)
    uv = camera.project(cam)
    reach_px = reach_mm * camera.K[0, 0] / max(float(cam[:, 2].min()), 1e-6) + 8
    h, w = image.shape
    u0, v0 = (int(max(0, np.floor(x - reach_px))) for x in uv.min(axis=0))
    u1, v1 = (int(min(m, np.ceil(x + reach_px) + 1)) for x, m in zip(uv.max(axis=0), (w, h)))
    u1, v1 = max(u1, u0 + 1), max(v1, v0 + 1)
    crop = cv2.GaussianBlur(levels8(image[v0:v1, u0:u1]), (0, 0), _SMOOTH_PX)
    hidden = None if unseen is None else unseen[v0:v1, u0:u1].copy()
    if body is not None:
        hidden = body.fill(np.zeros((v1 - v0, u1 - u0), bool) if hidden is None else hidden, camera, cam_T_obj, (u0, v0))
    return Crop(crop, u0, v0, hidden)


def inspection_crop(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
                    unseen: np.ndarray | None = None, body: BodyOutline | None = None,
                    search_mm: float = SEARCH_MM) -> Crop:
    """The crop the pin check and the scores share: the pins to inspect plus ``search_mm`` beyond their width."""
    active = [p for p in pins if p.inspect]
    return pin_crop(image, camera, cam_T_obj, active, reach_mm=search_mm + max((p.width_mm for p in active), default=0.0),
                    unseen=unseen, body=body)
