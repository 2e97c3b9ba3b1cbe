"""What hides a pin in this frame, at the measured pose: the fingers, the part's body and the other pins.

The device decides visibility per frame, not once at set-up: a part that slips in the fingers can put a
lead behind a finger or the body in one frame and show it whole in the next.  Three things hide a
pin's station (a sample of its centre line, ``pins.stations``), all cheap enough for every trigger:

- the fingers: fixed in the image, the bundle's finger mask (``finger_mask_bits``);
- the body: moves with the part; the bundle's ``body_outline`` holds it as convex pieces (points in the
  object frame), whose projected convex hulls at the measured pose are filled into the crop's unseen
  mask.  A station there is either behind the body or seen against it: not against background, so
  not measured;
- another pin: a station whose corridor (the pin's diameter) touches another pin's projected straight
  corridor, in front or behind, sees two leads at once.

A pin left with too few stations is not observable (``pins.metric``): a reject, never a silent pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel

CORRIDOR_MARGIN_PX = 1.0  # two pins' corridors closer than their half diameters plus this touch


@dataclass(frozen=True)
class BodyOutline:
    """The part's body as convex pieces: each a (K, 3) float64 array of points, object frame, mm, whose
    projection's convex hull covers the piece's image (a concave body is covered by its pieces' hulls)."""

    pieces: tuple[np.ndarray, ...]

    @classmethod
    def from_manifest(cls, value) -> BodyOutline | None:
        """The manifest's ``body_outline`` (a list of point lists), or None for a bundle without one."""
        if not value:
            return None
        return cls(tuple(np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in value))

    def fill(self, mask: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
        """``mask`` (h, w) bool, a crop whose pixel (0, 0) is image pixel ``origin`` (u, v), with every
        piece's projected hull set True (in place; returned)."""
        canvas = mask.view(np.uint8)
        cam = T.apply(cam_T_obj, self._points)  # every piece in one projection: ~10 us a call
        uv = np.round((camera.project(cam) - origin) * 16).astype(np.int32)  # 4 fractional bits, as cv2 draws them
        for k in range(len(self.pieces)):
            part = slice(self._starts[k], self._starts[k + 1])
            if np.any(cam[part, 2] <= 1.0):  # a piece at or behind the camera: nothing sensible to project
                continue
            cv2.fillConvexPoly(canvas, cv2.convexHull(uv[part]), 1, lineType=cv2.LINE_8, shift=4)
        return mask

    @cached_property
    def _points(self) -> np.ndarray:
        return np.concatenate(self.pieces)

    @cached_property
    def _starts(self) -> np.ndarray:
        return np.cumsum([0] + [len(p) for p in self.pieces])


def crossed_stations(camera: CameraModel, cam_T_obj: np.ndarray, pins, uv: np.ndarray, pin_row: np.ndarray,
                     mm_per_px: np.ndarray) -> np.ndarray:
    """(R,) bool: stations (pixels ``uv`` (R, 2) of pin ``pin_row``, ``mm_per_px`` across it) whose corridor
    touches another pin's projected straight corridor (both diameters, plus ``CORRIDOR_MARGIN_PX``)."""
    if len(pins) < 2:
        return np.zeros(len(uv), dtype=bool)
    a = camera.project(T.apply(cam_T_obj, np.stack([p.base_mm for p in pins])))
    b = camera.project(T.apply(cam_T_obj, np.stack([p.tip_mm for p in pins])))
    ab = b - a
    t = np.einsum("rpk,pk->rp", uv[:, None, :] - a[None], ab) / np.maximum(np.einsum("pk,pk->p", ab, ab), 1e-12)
    nearest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    distance = np.linalg.norm(uv[:, None, :] - nearest, axis=2)
    diameter = np.array([p.diameter_mm for p in pins])
    reach = 0.5 * (diameter[pin_row][:, None] + diameter[None, :]) / mm_per_px[:, None] + CORRIDOR_MARGIN_PX
    touch = distance < reach
    touch[np.arange(len(uv)), pin_row] = False
    return touch.any(axis=1)
