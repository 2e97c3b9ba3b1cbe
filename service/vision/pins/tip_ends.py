"""Where each pin's tip end lies along the pin: the along-pin reading that the metric check (across the
pins only) does not take.

A camera turned about an axis across the pins (its elevation, for leads running down the image) shifts
what lies at other depths along the leads, which no across-pin reading sees; nor does a slip along them.
The tip end does: the lead's bar stops there against what lies beyond.  The intensity along the bar's
core (its middle half across, 9 samples) is sampled through the tip every quarter pixel, smoothed along
by 1 px (a lead's reading scattered 0.02-0.04 mm under the sensor's noise without it), and the end taken
at the steepest step from the bar to beyond it, refined with a parabola.  The straight tip's own end face is a disc (a square
for a square lead) that the ray sees at an angle: it reaches ``r |axis . ray|`` beyond the tip's centre
in the image (a DE-9 lead 8.9 mm below the view's centre: 0.03 mm), which the prediction includes, so a
straight tip at the pose reads 0 from any view.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.vision.pins.model import Crop, PinModel

_STEP_PX = 0.25
_CORE = 0.25  # the samples across the bar reach this share of the lead's width either side of its axis
_MIN_STEP = 0.3  # the tip end's step must be at least this share of the bar's contrast
_RIM = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)


def tip_ends(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
             reach_mm: float = 0.6) -> dict:
    """{pin index: mm along the pin (positive: further out) from where the straight pin at ``cam_T_obj``
    ends in the image to where the frame shows its end}, for the pins whose tip end the frame shows
    within ``reach_mm`` unhidden (``crop.unseen``) and with a step of at least ``_MIN_STEP`` of the bar's
    contrast.  crop: ``model.inspection_crop`` of the frame at the pose."""
    out = {}
    h, w = crop.image.shape
    for p in pins:
        axis = (p.tip_mm - p.base_mm) / p.length_mm
        tip = T.apply(cam_T_obj, p.tip_mm[None])[0]
        ax = T.rotate_vectors(cam_T_obj, axis[None])[0]
        uv = camera.project(tip[None])[0]
        along = camera.project((tip + 0.1 * ax)[None])[0] - uv
        mm_per_px = 0.1 / max(float(np.linalg.norm(along)), 1e-9)
        along /= np.linalg.norm(along)
        across = np.array([-along[1], along[0]])
        half = _CORE * p.width_mm / mm_per_px
        end_px = _end_face_reach(camera, tip, ax, 0.5 * p.diameter_mm, uv, along, across, half)
        reach = reach_mm / mm_per_px
        tau = np.arange(-np.ceil(reach / _STEP_PX), np.ceil(reach / _STEP_PX) + 1) * _STEP_PX
        kappa = np.linspace(-half, half, 9)
        pts = uv + (end_px + tau)[:, None, None] * along + kappa[None, :, None] * across - (crop.u0, crop.v0)
        if pts[..., 0].min() < 1 or pts[..., 1].min() < 1 or pts[..., 0].max() > w - 2 or pts[..., 1].max() > h - 2:
            continue
        if crop.unseen is not None:
            c = np.round(pts.reshape(-1, 2)).astype(int)
            if crop.unseen[c[:, 1], c[:, 0]].any():
                continue
        prof = cv2.remap(crop.image, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_CUBIC)
        prof = cv2.GaussianBlur(((p.bar_polarity or 1) * prof.mean(axis=1))[:, None].astype(np.float32), (1, 0), 1.0 / _STEP_PX)[:, 0]
        d = np.gradient(prof, _STEP_PX)
        k = int(np.argmin(d[1:-1])) + 1
        side = int(2 / _STEP_PX)
        if prof[max(k - side, 0)] - prof[min(k + side, len(prof) - 1)] < _MIN_STEP * float(p.bar_contrast or 0.0):
            continue
        den = d[k - 1] - 2 * d[k] + d[k + 1]
        sub = float(np.clip(0.5 * (d[k - 1] - d[k + 1]) / den, -0.5, 0.5)) if den > 1e-9 else 0.0
        out[p.index] = float((tau[k] + sub * _STEP_PX) * mm_per_px)
    return out


def _end_face_reach(camera: CameraModel, tip: np.ndarray, ax: np.ndarray, radius_mm: float, uv: np.ndarray,
                    along: np.ndarray, across: np.ndarray, half_px: float) -> float:
    """px along the projected pin beyond the tip's centre that its end face (a disc of ``radius_mm`` about
    the axis ``ax`` at ``tip``, camera frame) reaches within ``half_px`` across: the end the image shows."""
    e1 = np.cross(ax, [0.0, 0.0, 1.0] if abs(ax[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ax, e1)
    rim = tip + radius_mm * (np.cos(_RIM)[:, None] * e1 + np.sin(_RIM)[:, None] * e2)
    d = camera.project(rim) - uv
    core = np.abs(d @ across) <= half_px
    return float(max((d @ along)[core].max(initial=0.0), 0.0))
