"""What the device saw, drawn on the frame: the picture a technician reads a reject from (OpenCV only).

On the frame's search window (the whole frame without a model): the found model's edges at the
measured pose (cyan dots), and per pin the straight pin the model expects (thin grey), the measured
centre line through its stations extrapolated to the tip (``check_pins``' line: the signed deviation
at the tip and the tilt along the pin, across the line of sight), the measured tip, and the circle the
tip must stay in (the accept limit: hole clearance minus the guard band, around the straight pin's
tip); green for a pin that passes, red for one that fails, a red cross on a pin that cannot be
observed.  A text band above says the result code, the correction, the match score, WORST_PIN and
the message.  Used by the daemon (the page, kept rejects) and ``pinspect inspect --overlay``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from service.core import transforms as T
from service.core.imaging import grey8
from service.vision.result import InspectionResult

WIDTH_PX = 900  # the drawn window is scaled up to about this width (never down)
GREEN, RED, CYAN, GREY, WHITE = (60, 200, 60), (40, 40, 230), (230, 200, 0), (150, 150, 150), (255, 255, 255)
_SHIFT = 4  # fractional bits of the drawing coordinates


def draw_overlay(frame: np.ndarray, result: InspectionResult, inspector=None) -> np.ndarray:
    """BGR picture of ``result`` on ``frame``; ``inspector`` a ``pipeline.Inspector`` (its model, pins and
    guard band), or anything without a ``model`` (then only the frame and the text band)."""
    model = getattr(inspector, "model", None)
    h, w = frame.shape[:2]
    u0, v0, u1, v1 = model.window if model is not None else (0, 0, w, h)
    s = max(1.0, WIDTH_PX / max(u1 - u0, 1))
    view = cv2.resize(grey8(frame)[v0:v1, u0:u1], None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
    img = cv2.cvtColor(view, cv2.COLOR_GRAY2BGR)

    def px(uv):
        return tuple(int(round(x)) for x in (np.asarray(uv, dtype=np.float64) - (u0, v0)) * s * 2**_SHIFT)

    if model is not None and result.g_T_obj is not None:
        g_T_obj = np.asarray(result.g_T_obj, dtype=np.float64).reshape(4, 4)
        _draw_model(img, (u0, v0), s, model, g_T_obj)
        _draw_pins(img, px, s, model, getattr(inspector, "pins", []), float(getattr(inspector, "guard_band_mm", 0.0)),
                   g_T_obj, result)
    return np.vstack([_band(result, img.shape[1]), img])


def _draw_model(img, origin, s, model, g_T_obj) -> None:
    pose = model.pose_of(g_T_obj)
    k = model.template_of(pose[2])
    rows = np.arange(model.offsets[k], model.offsets[k + 1])
    radius = max(1, int(round(0.6 * s * 2**_SHIFT)))
    uv = np.round((model.project(pose, model.model_points(rows, pose)) - origin) * s * 2**_SHIFT).astype(int)
    for point in map(tuple, uv.tolist()):  # a few thousand points: converted at once, drawn one call each
        cv2.circle(img, point, radius, CYAN, -1, cv2.LINE_AA, shift=_SHIFT)


def across_sight(centre_cam: np.ndarray, axis_cam: np.ndarray, camera) -> tuple[np.ndarray, float]:
    """The unit direction across the line of sight in which ``check_pins`` measures a pin's deviation at
    ``centre_cam`` (its positive side to the left of the projected pin, as the metric's profiles), and
    the pixels one mm along it moves the image point."""
    n = np.cross(centre_cam / np.linalg.norm(centre_cam), axis_cam)
    n /= np.linalg.norm(n)
    uv = camera.project(np.stack([centre_cam, centre_cam + 0.1 * axis_cam, centre_cam + 0.01 * n]))
    along = (uv[1] - uv[0]) / max(np.linalg.norm(uv[1] - uv[0]), 1e-12)
    seen = float(np.dot(uv[2] - uv[0], (-along[1], along[0])))
    return n * math.copysign(1.0, seen), abs(seen) / 0.01


def _draw_pins(img, px, s, model, pins, guard_band_mm, g_T_obj, result) -> None:
    cam, cam_T_obj = model.camera, model.cam_T_g @ g_T_obj
    verdicts = {v.index: v for v in result.pins}
    thick = max(2, int(round(1.5 * s)))
    for pin in pins:
        v = verdicts.get(pin.index)
        if v is None:
            continue
        base, tip = T.apply(cam_T_obj, np.stack([pin.base_mm, pin.tip_mm]))
        axis = (tip - base) / np.linalg.norm(tip - base)
        colour = GREEN if v.ok else RED
        uv_base, uv_tip = cam.project(np.stack([base, tip]))
        cv2.line(img, px(uv_base), px(uv_tip), GREY, 1, cv2.LINE_AA, shift=_SHIFT)
        n_tip, px_per_mm = across_sight(tip, axis, cam)
        accept_mm = max(pin.limit_mm - guard_band_mm, 0.0)
        cv2.circle(img, px(uv_tip), int(round(accept_mm * px_per_mm * s * 2**_SHIFT)), colour, max(1, int(s)),
                   cv2.LINE_AA, shift=_SHIFT)
        signed, tilt = v.scores.get("signed_mm"), v.scores.get("tilt")
        if not v.observable or signed is None or tilt is None:
            if v.observable or "stations" in v.scores:  # a checked pin this frame cannot see (not one excluded at set-up)
                d = int(round(6 * s * 2**_SHIFT))
                c = np.asarray(px(uv_tip))
                for a, b in ((c - d, c + d), (c + (d, -d), c + (-d, d))):
                    cv2.line(img, tuple(a), tuple(b), RED, thick, cv2.LINE_AA, shift=_SHIFT)
            continue
        length = pin.length_mm
        ends = []
        for frac in (0.15, 1.0):  # the measured stations start at 15 % of the length; the line runs on to the tip
            point = base + frac * length * axis
            n, _ = across_sight(point, axis, cam)
            ends.append(cam.project((point + (signed + tilt * (frac - 1.0) * length) * n)[None])[0])
        cv2.line(img, px(ends[0]), px(ends[1]), colour, thick, cv2.LINE_AA, shift=_SHIFT)
        cv2.circle(img, px(ends[1]), int(round(2.5 * s * 2**_SHIFT)), colour, -1, cv2.LINE_AA, shift=_SHIFT)
        label = f"{pin.index}: {v.tip_deviation_mm:.2f}/{accept_mm:.2f}" if v.tip_deviation_mm is not None else f"{pin.index}"
        cv2.putText(img, label, tuple(int(x) + 8 for x in np.asarray(px(ends[1])) // 2**_SHIFT),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)


def _band(result: InspectionResult, width: int) -> np.ndarray:
    verdict = "ACCEPT" if result.accept else f"REJECT {result.code.name}"
    lines = [f"{verdict} (RESULT_CODE {int(result.code)})   match score {result.match_score:.3f}   "
             f"WORST_PIN {result.worst_pin_score:.2f}   failed pins {list(result.failed_pins) or 'none'}",
             f"correction dx {result.correction_dx_mm:+.3f} mm   dy {result.correction_dy_mm:+.3f} mm   "
             f"dtheta {result.correction_dtheta_deg:+.3f} deg"]
    if result.message:
        lines.append(result.message[:160])
    band = np.zeros((22 * len(lines) + 10, width, 3), np.uint8)
    band[:] = (40, 90, 40) if result.accept else (40, 40, 120)
    for i, text in enumerate(lines):
        cv2.putText(band, text, (8, 22 * i + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, WHITE, 1, cv2.LINE_AA)
    return band


def encode(picture: np.ndarray, ext: str = ".png", quality: int = 85) -> bytes:
    """PNG (lossless) or JPEG bytes of a picture; raises OSError if OpenCV cannot encode it."""
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, data = cv2.imencode(ext, picture, params)
    if not ok:
        raise OSError(f"{ext} encoding failed")
    return data.tobytes()
