"""What the paper's pin scores look at, computed once per check: the pins' crop, its gradients and
edges, and where each pin's straight model lands in it (``PinView``).

A score method is a module in this package with ``NAME`` and ``score(view) -> (P,) array`` (one
value per pin, NaN where the pin offers nothing to score); ``service.vision.pins.scores`` lists
them.  Points outside the crop or on unseen regions (fingers) never count.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.vision.pins.model import Crop, PinModel

CANNY = (20, 50)  # hysteresis on the Sobel magnitude of the smoothed frame, 8-bit grey levels
_BAND = np.linspace(-0.3, 0.3, 5)  # across the projected pin, share of its bar width
_ALONG = np.linspace(0.15, 0.95, 24)  # along it, share of its length


@dataclass(frozen=True)
class Samples:
    """Image samples of the pins: ``owner`` (S,) position of each sample's pin in the pin list, its pixel
    (``iv``, ``iu``, crop rows/cols) and, for model edge points, the projected unit ``normal`` (S, 2)."""

    owner: np.ndarray
    iv: np.ndarray
    iu: np.ndarray
    uv: np.ndarray  # (S, 2) crop pixel, float
    normal: np.ndarray | None = None

    def per_pin(self, values: np.ndarray, n_pins: int) -> np.ndarray:
        """Mean of ``values`` per pin, NaN where a pin has no sample."""
        n = np.bincount(self.owner, minlength=n_pins)
        total = np.bincount(self.owner, weights=values.astype(np.float64), minlength=n_pins)
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


class PinView:
    """The smoothed crop around the pins at the refined pose, and the pins' model in it."""

    def __init__(self, crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], edges: dict):
        self.crop, self.camera, self.cam_T_obj, self.pins, self.edges = crop, camera, cam_T_obj, pins, edges
        self.image = crop.image
        self.origin = np.array([crop.u0, crop.v0], dtype=np.float64)

    @cached_property
    def grey(self) -> np.ndarray:
        return np.clip(self.image, 0, 255).astype(np.uint8)

    @cached_property
    def gradients(self) -> tuple[np.ndarray, np.ndarray]:
        return cv2.Sobel(self.image, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(self.image, cv2.CV_32F, 0, 1, ksize=3)

    @cached_property
    def edge_pixels(self) -> np.ndarray:
        """(H, W) bool Canny edges of the crop."""
        return cv2.Canny(self.grey, *CANNY, L2gradient=True) > 0

    def _seen(self, uv: np.ndarray, owner: np.ndarray, normal: np.ndarray | None = None) -> Samples:
        """The samples inside the crop and not on unseen regions."""
        h, w = self.image.shape
        p = uv - self.origin
        ok = (p[:, 0] >= 1) & (p[:, 1] >= 1) & (p[:, 0] < w - 2) & (p[:, 1] < h - 2)
        idx = np.flatnonzero(ok)
        iu, iv = np.round(p[idx, 0]).astype(int), np.round(p[idx, 1]).astype(int)
        if self.crop.unseen is not None:
            keep = ~self.crop.unseen[iv, iu]
            idx, iu, iv = idx[keep], iu[keep], iv[keep]
        return Samples(owner[idx], iv, iu, p[idx], None if normal is None else normal[idx])

    @cached_property
    def band(self) -> Samples:
        """Samples over each projected straight pin: a band of its bar width along 15-95 % of its length."""
        pins, cam_T_obj, camera = self.pins, self.cam_T_obj, self.camera
        base = np.repeat(np.stack([p.base_mm for p in pins]), len(_ALONG), axis=0)
        axis = np.repeat(np.stack([(p.tip_mm - p.base_mm) / p.length_mm for p in pins]), len(_ALONG), axis=0)
        length = np.repeat([p.length_mm for p in pins], len(_ALONG))
        centres = T.apply(cam_T_obj, base + (np.tile(_ALONG, len(pins)) * length)[:, None] * axis)
        uv_c = camera.project(centres)
        along = camera.project(centres + 0.1 * T.rotate_vectors(cam_T_obj, axis)) - uv_c
        along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
        half_px = np.repeat([p.width_mm for p in pins], len(_ALONG)) * camera.K[0, 0] / centres[:, 2]
        across = np.stack([-along[:, 1], along[:, 0]], 1)
        band = (uv_c[:, None, :] + (_BAND[None, :, None] * half_px[:, None, None]) * across[:, None, :]).reshape(-1, 2)
        return self._seen(band, np.repeat(np.arange(len(pins)), len(_ALONG) * len(_BAND)))

    @cached_property
    def edge_points(self) -> Samples:
        """Each pin's model edge points (``edges``: {pin index: (points_obj, tangents_obj)}) projected,
        with their normals; pins without them have no samples."""
        pins = self.pins
        having = [k for k, p in enumerate(pins) if p.index in self.edges and len(self.edges[p.index][0])]
        if not having:
            empty = np.zeros(0, dtype=int)
            return Samples(empty, empty, empty, np.zeros((0, 2)), np.zeros((0, 2)))
        pts = np.concatenate([self.edges[pins[k].index][0] for k in having])
        tangents = np.concatenate([self.edges[pins[k].index][1] for k in having])
        owner = np.repeat(having, [len(self.edges[pins[k].index][0]) for k in having])
        p_cam = T.apply(self.cam_T_obj, pts)
        uv = self.camera.project(p_cam)
        t = self.camera.project(p_cam + 0.05 * T.rotate_vectors(self.cam_T_obj, tangents)) - uv
        normal = np.stack([t[:, 1], -t[:, 0]], 1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        return self._seen(uv, owner, normal)
