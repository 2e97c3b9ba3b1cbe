"""Where each pin's bar lies at its stations: profiles across the projected straight pin, sampled at
stations along it (``sample_stations``), the bar in each (``measure_bars``, ``bar_centres``: matched
filtering against the set-up's template) and the view angles the bar's offset is modelled on.  The
metric verdict (``pins.metric``) fits lines through them; see its docstring for the method."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.vision.pins.model import PROFILE_STEP_MM, Crop, PinModel
from service.vision.pins.occlusion import crossed_stations

FRACTIONS = np.linspace(0.15, 0.95, 48)  # stations along the pin, share of its length from the base (~3-8 px apart)
_MIN_AMPLITUDE = 0.4  # a station's bar must show at least this share of its pin's contrast in the frame
_MIN_FRAME_AMPLITUDE = 0.1  # ... and of the template's: the light may dim the bar, not make it vanish
_MIN_SIMILARITY = 0.7  # normalised correlation of the station's profile with the template at its peak
_STEP_PX = 0.5


@dataclass(frozen=True)
class Stations:
    """Profiles across every pin at its stations: rows = (pin, station), sampled at offsets ``t`` (px)."""

    pin_row: np.ndarray  # (R,) position of the row's pin in the pin list
    s_mm: np.ndarray  # (R,) station distance from the base along the pin
    mm_per_px: np.ndarray  # (R,) mm across the line of sight at the station's depth per pixel across the projected pin
    t: np.ndarray  # (S,)
    profiles: np.ndarray  # (R, S) polarity * grey (the bar is a bump upwards), NaN off the crop
    valid: np.ndarray  # (R,) whole profile in the crop, station not hidden (``pins.occlusion``)
    angles: np.ndarray  # (R, 5) the station's view angles, radians (``view_angles``)
    centres_cam: np.ndarray  # (R, 3) the straight pin's point at the station, camera frame, mm
    axis_cam: np.ndarray  # (R, 3) its axis
    e1_cam: np.ndarray  # (R, 3) its cross-section reference (``_cross_reference``)
    n_cam: np.ndarray  # (R, 3) the direction across the line of sight that the profile sees (unit)


def sample_stations(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
              reach_mm: float, fractions=FRACTIONS) -> Stations:
    """Sample the profiles of every pin's stations with one remap."""
    fr = np.asarray(fractions, dtype=np.float64)
    base = np.repeat(np.stack([p.base_mm for p in pins]), len(fr), axis=0)
    axis = np.repeat(np.stack([(p.tip_mm - p.base_mm) / p.length_mm for p in pins]), len(fr), axis=0)
    s = np.concatenate([fr * p.length_mm for p in pins])
    centres = T.apply(cam_T_obj, base + s[:, None] * axis)
    axis_cam, e1_cam = T.rotate_vectors(cam_T_obj, axis), T.rotate_vectors(cam_T_obj, _cross_reference(axis))
    uv, along, across, n_cam, mm_per_px = _across_sight(camera, centres, axis_cam)
    reach = float((reach_mm / mm_per_px).max())
    t = np.arange(-np.ceil(reach / _STEP_PX), np.ceil(reach / _STEP_PX) + 1) * _STEP_PX
    pts = uv[:, None, :] + t[None, :, None] * across[:, None, :] - (crop.u0, crop.v0)
    prof = cv2.remap(crop.image, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    h, w = crop.image.shape
    ends = pts[:, [0, -1]]  # a profile is a segment: inside the (convex) crop when both its ends are
    valid = np.all((ends >= 1) & (ends < (w - 2, h - 2)), axis=(1, 2))
    if crop.unseen is not None:  # behind a finger or the body, or seen against it
        c = np.clip(np.round(uv - (crop.u0, crop.v0)).astype(int), 0, (w - 1, h - 1))
        valid &= ~crop.unseen[c[:, 1], c[:, 0]]
    polarity = np.repeat([p.bar_polarity or 1 for p in pins], len(fr)).astype(np.float32)
    pin_row = np.repeat(np.arange(len(pins)), len(fr))
    valid &= ~crossed_stations(camera, cam_T_obj, pins, uv, pin_row, mm_per_px)
    return Stations(pin_row, s, mm_per_px, t, prof * polarity[:, None], valid, view_angles(axis_cam, e1_cam, centres, along),
                     centres, axis_cam, e1_cam, n_cam)


def _across_sight(camera: CameraModel, centres: np.ndarray, axis_cam: np.ndarray):
    """At points ``centres`` (N, 3) of pins along ``axis_cam`` (N, 3), camera frame, mm: pixels (N, 2), the unit
    image directions along and across the projected pin, the unit direction ``n_cam`` across the line of
    sight that a move across the projected pin sees (the signed deviation's direction) and mm of that move
    per pixel, through the full camera model."""
    uv = camera.project(centres)
    along = camera.project(centres + 0.1 * axis_cam) - uv
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
    across = np.stack([-along[:, 1], along[:, 0]], 1)
    n_cam = np.cross(centres / np.linalg.norm(centres, axis=1, keepdims=True), axis_cam)
    n_cam /= np.linalg.norm(n_cam, axis=1, keepdims=True)
    seen = np.einsum("ij,ij->i", camera.project(centres + 0.01 * n_cam) - uv, across)
    n_cam *= np.sign(seen)[:, None]
    return uv, along, across, n_cam, 0.01 / np.abs(seen)


def deviation_directions(camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel]) -> np.ndarray:
    """(P, 3) unit vectors, object frame: the direction each pin's signed tip deviation (``measure_pins``)
    is measured along at this pose: across the line of sight to the straight tip, perpendicular to the pin."""
    if not pins:
        return np.zeros((0, 3))
    tips = T.apply(cam_T_obj, np.stack([p.tip_mm for p in pins]))
    axis = T.rotate_vectors(cam_T_obj, np.stack([(p.tip_mm - p.base_mm) / p.length_mm for p in pins]))
    n_cam = _across_sight(camera, tips, axis)[3]
    return T.rotate_vectors(T.invert(cam_T_obj), n_cam)


def bent_angles(st: Stations, camera: CameraModel, tilt: np.ndarray) -> np.ndarray:
    """The view angles of each station on the pin bent about its base by ``tilt`` (R,) (mm across the
    line of sight per mm along the pin, as measured): a bent lead turns its faces against the view too,
    which the bar model must follow or it reads a bend short (5-10 % of it at 20 deg elevation)."""
    axis = st.axis_cam + tilt[:, None] * st.n_cam
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    centres = st.centres_cam + st.s_mm[:, None] * (axis - st.axis_cam)
    along = camera.project(centres + 0.1 * axis) - camera.project(centres)
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
    e1 = st.e1_cam - np.einsum("ij,ij->i", st.e1_cam, axis)[:, None] * axis
    return view_angles(axis, e1 / np.linalg.norm(e1, axis=1, keepdims=True), centres, along)


VIEW_ANGLES = ("optical_azimuth", "optical_elevation", "image_turn", "ray_azimuth", "ray_elevation")


def _cross_reference(axis: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors perpendicular to each pin ``axis`` (object frame), fixed to the part: the pin's
    own frame in which its look (faces of a square lead, a highlight) is described."""
    ref = np.eye(3)[np.argmin(np.abs(axis), axis=1)]
    e1 = ref - np.einsum("ij,ij->i", ref, axis)[:, None] * axis
    return e1 / np.linalg.norm(e1, axis=1, keepdims=True)


def view_angles(axis_cam: np.ndarray, e1_cam: np.ndarray, centres_cam: np.ndarray, along_px: np.ndarray) -> np.ndarray:
    """(N, 5) radians: how the camera sees each station, in the pin's frame (axis, e1, e2 = axis x e1).

    The camera's lights turn with it, so the bar's place follows the camera's orientation against the
    pin (the optical axis' azimuth about the pin and elevation off its cross-section, and the pin's
    turn in the image: ``image_turn``) and the ray to the station (its azimuth and elevation against the
    optical axis'): what a square lead shows of each face and where a highlight sits.
    """
    e2 = np.cross(axis_cam, e1_cam)

    def azimuth_elevation(v):
        return (np.arctan2(np.einsum("ij,ij->i", v, e2), np.einsum("ij,ij->i", v, e1_cam)),
                np.arcsin(np.clip(np.einsum("ij,ij->i", v, axis_cam), -1.0, 1.0)))

    opt_az, opt_el = azimuth_elevation(np.broadcast_to([0.0, 0.0, -1.0], centres_cam.shape))
    ray_az, ray_el = azimuth_elevation(-centres_cam / np.linalg.norm(centres_cam, axis=1, keepdims=True))
    turn = np.arctan2(along_px[:, 0], along_px[:, 1])
    return np.stack([opt_az, opt_el, turn, np.angle(np.exp(1j * (ray_az - opt_az))), ray_el - opt_el], axis=1)


def measure_bars(st: Stations, min_contrast: np.ndarray):
    """Per row: (centre px, width at half height px, contrast) of the bar nearest t = 0, NaN where none.

    The bar is the nearest local maximum at least ``min_contrast`` above the profile's floor; its
    centre is the centroid of its contiguous part above half its height.
    """
    q = np.where(st.valid[:, None], st.profiles, np.nan)
    rows, n = q.shape
    floor = np.nanmin(q, axis=1, initial=np.inf) if rows else np.zeros(0)
    finite = np.isfinite(q).all(axis=1)
    q = np.where(finite[:, None], q, 0.0)
    floor = np.where(finite, floor, 0.0)
    idx = np.arange(n)
    peak_ok = np.zeros_like(q, dtype=bool)
    peak_ok[:, 1:-1] = (q[:, 1:-1] >= q[:, :-2]) & (q[:, 1:-1] > q[:, 2:])
    peak_ok &= (q - floor[:, None]) >= min_contrast[:, None]
    far = np.where(peak_ok, np.abs(st.t)[None, :], np.inf)
    k = np.argmin(far, axis=1)
    found = finite & np.isfinite(far[np.arange(rows), k])
    height = q[np.arange(rows), k] - floor
    half = floor + 0.5 * height
    below = q < half[:, None]
    left = np.where(below & (idx[None, :] < k[:, None]), idx[None, :], -1).max(axis=1)
    right = np.where(below & (idx[None, :] > k[:, None]), idx[None, :], n).min(axis=1)
    inside = (idx[None, :] > left[:, None]) & (idx[None, :] < right[:, None])
    w = np.where(inside, q - half[:, None], 0.0)
    total = w.sum(axis=1)
    centre = (w * st.t[None, :]).sum(axis=1) / np.maximum(total, 1e-9)
    closed = (left >= 0) & (right < n)  # the bar falls below half height on both sides inside the profile
    # width between the interpolated half-height crossings
    r0 = np.clip(left, 0, n - 2)
    r1 = np.clip(right, 1, n - 1)
    ql0, ql1 = q[np.arange(rows), r0], q[np.arange(rows), r0 + 1]
    qr0, qr1 = q[np.arange(rows), r1 - 1], q[np.arange(rows), r1]
    tl = st.t[r0] + _STEP_PX * (half - ql0) / np.where(ql1 != ql0, ql1 - ql0, 1.0)
    tr = st.t[r1 - 1] + _STEP_PX * (qr0 - half) / np.where(qr0 != qr1, qr0 - qr1, 1.0)
    ok = found & closed & (total > 0)
    nan = np.full(rows, np.nan)
    return np.where(ok, centre, nan), np.where(ok, tr - tl, nan), np.where(ok, height, nan)


def bar_template(st: Stations, rows: np.ndarray) -> list[float]:
    """The median profile of ``rows`` (background removed) on a grid of ``PROFILE_STEP_MM`` centred on the
    projected axis, cut where it has fallen to the background on both sides."""
    half = float((np.abs(st.t).max() * st.mm_per_px[rows]).min())
    grid = np.arange(-np.floor(half / PROFILE_STEP_MM), np.floor(half / PROFILE_STEP_MM) + 1) * PROFILE_STEP_MM
    q = st.profiles[rows] - np.median(st.profiles[rows], axis=1, keepdims=True)
    f = np.median([np.interp(grid, st.t * m, row) for row, m in zip(q, st.mm_per_px[rows])], axis=0)
    mid = len(grid) // 2
    low = f <= 0.03 * f[mid - 2:mid + 3].max()  # the bar is the contiguous bump on the axis, not a neighbour's
    left = mid - int(np.argmax(low[mid::-1])) if low[:mid + 1].any() else 0
    right = mid + int(np.argmax(low[mid:])) if low[mid:].any() else len(f) - 1
    reach = max(mid - left, right - mid)
    f = np.pad(np.where((np.arange(len(f)) >= left) & (np.arange(len(f)) <= right), np.clip(f, 0.0, None), 0.0), reach)
    mid += reach
    return [round(float(x), 3) for x in f[mid - reach:mid + reach + 1]]


def bar_centres(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
                search_mm: float = 1.5) -> tuple[Stations, np.ndarray]:
    """The stations of every pin and each one's raw bar centre (mm across the projected straight pin at
    the station's depth, NaN where no bar like the template is found), before any bar offset.

    Matched filtering: the centre is where the profile correlates best with the pin's template (the
    correlation peak nearest the projected pin with at least ``_MIN_AMPLITUDE`` of its contrast and
    ``_MIN_SIMILARITY`` of its shape).  The correlation of a blurred profile with the template is the
    blur applied to the template's autocorrelation, symmetric whatever the bar's shape: lens blur,
    exposure and a background offset do not move the peak, even on the lopsided bar of a turned
    square lead.  Pins without a template (older bundles) use the centroid of the bar's upper half.
    """
    st = sample_stations(crop, camera, cam_T_obj, pins, reach_mm=search_mm + max(p.width_mm for p in pins))
    contrast = np.array([0.4 * (p.bar_contrast or 25.0) for p in pins])[st.pin_row]
    centre, width, _ = measure_bars(st, contrast)
    expected = np.array([p.width_mm for p in pins])[st.pin_row] / st.mm_per_px
    centre = np.where((width > 0.5 * expected) & (width < 2.0 * expected), centre, np.nan)
    having = [k for k, p in enumerate(pins) if p.bar_profile is not None]
    if having:
        half = max(len(pins[k].bar_profile) // 2 for k in having)
        templates = np.zeros((len(having), 2 * half + 1))  # each pin's template, centred
        for row, k in enumerate(having):
            profile = pins[k].bar_profile
            templates[row, half - len(profile) // 2 : half - len(profile) // 2 + len(profile)] = profile
        rows = np.flatnonzero(np.isin(st.pin_row, having))
        centre[rows] = _matched(st, rows, templates[np.searchsorted(having, st.pin_row[rows])])
    return st, centre * st.mm_per_px


def _matched(st: Stations, rows: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Centre (px from the projected pin) of the template's best match in each of ``rows``' profiles, NaN where
    none; ``templates`` (len(rows), K): each row's pin template (odd K, centred)."""
    q = st.profiles[rows]
    ok = st.valid[rows] & np.isfinite(q).all(axis=1)
    q = np.where(ok[:, None], q, 0.0)
    q = q - np.median(q, axis=1, keepdims=True)
    k = templates.shape[1]
    x = st.t[None, :] * st.mm_per_px[rows, None] / PROFILE_STEP_MM + (k - 1) // 2  # template index
    i = np.clip(np.floor(x).astype(int), 0, k - 2)
    lo_v, hi_v = np.take_along_axis(templates, i, axis=1), np.take_along_axis(templates, i + 1, axis=1)
    f = np.where((x >= 0) & (x <= k - 1), lo_v + (x - i) * (hi_v - lo_v), 0.0)
    n = len(st.t)
    support = np.flatnonzero(f.any(axis=0))
    if not len(support):
        return np.full(len(rows), np.nan)
    lo, hi = support[0], support[-1] + 1
    f = f[:, lo:hi]
    lags = np.arange(-lo, n - hi + 1)  # shifts that keep the template inside the profile
    windows = np.lib.stride_tricks.sliding_window_view(q, hi - lo, axis=1)  # (R, len(lags), hi - lo)
    energy = (f * f).sum(axis=1)
    c = np.einsum("rls,rs->rl", windows, f) / np.maximum(energy, 1e-9)[:, None]  # amplitude at each lag
    # each window's energy from running sums (float64: differences of sums of squares)
    run = np.concatenate([np.zeros((len(q), 1)), np.cumsum(q.astype(np.float64) ** 2, axis=1)], axis=1)
    window_energy = np.maximum(run[:, hi - lo:] - run[:, : len(lags)], 0.0)
    similarity = c * np.sqrt(energy)[:, None] / np.maximum(np.sqrt(window_energy), 1e-9)
    # the template's contrast and polarity are the set-up render's: this frame's light and materials
    # may show the bar dimmer, brighter or inverted.  Each pin takes the sign under which more of its
    # stations show a bar like the template, and its bars must reach a share of its own median
    # contrast in this frame (a neighbour's or a glint's weaker echo stays out).  Rows come pin by pin,
    # every pin with its len(FRACTIONS) stations: (pins, stations) views do each pin's part at once
    stations = len(FRACTIONS)
    same, other = (_peaks(sign * c, sign * similarity, _MIN_FRAME_AMPLITUDE) for sign in (1.0, -1.0))
    shown = same.any(axis=1).reshape(-1, stations).sum(axis=1), other.any(axis=1).reshape(-1, stations).sum(axis=1)
    flip = np.repeat(shown[1] > shown[0], stations)
    c, similarity = np.where(flip[:, None], -c, c), np.where(flip[:, None], -similarity, similarity)
    heights = np.where(np.where(flip[:, None], other, same), c, -np.inf).max(axis=1).reshape(-1, stations)
    seen = np.isfinite(heights)  # each station's strongest bar like the template
    median = row_medians(heights, seen)[:, 0]
    floor = np.repeat(np.where(seen.any(axis=1), np.maximum(_MIN_FRAME_AMPLITUDE, _MIN_AMPLITUDE * median),
                               _MIN_FRAME_AMPLITUDE), stations)
    peak = _peaks(c, similarity, floor[:, None])
    far = np.where(peak, np.abs(lags)[None, :], np.inf)
    j = np.argmin(far, axis=1)
    found = ok & np.isfinite(far[np.arange(len(rows)), j])
    j = np.clip(j, 1, len(lags) - 2)
    c0, c1, c2 = (c[np.arange(len(rows)), j + d] for d in (-1, 0, 1))
    curvature = c0 - 2 * c1 + c2
    sub = np.where(curvature < 0, 0.5 * (c0 - c2) / np.where(curvature < 0, curvature, -1.0), 0.0)
    return np.where(found, (lags[j] + sub) * _STEP_PX, np.nan)


def _peaks(c: np.ndarray, similarity: np.ndarray, min_amplitude) -> np.ndarray:
    """Local maxima of the correlation amplitude ``c`` that reach ``min_amplitude`` and the template's shape."""
    peak = np.zeros_like(c, dtype=bool)
    peak[:, 1:-1] = (c[:, 1:-1] >= c[:, :-2]) & (c[:, 1:-1] > c[:, 2:])
    return peak & (c >= min_amplitude) & (similarity >= _MIN_SIMILARITY)


def row_medians(y: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """(R, 1) median of each row's ``finite`` entries (0 for a row with none); np.nanmedian is ~10x slower here."""
    v = np.sort(np.where(finite, y, np.inf), axis=1)
    n = finite.sum(axis=1)
    a = np.take_along_axis(v, np.maximum((n - 1) // 2, 0)[:, None], axis=1)
    b = np.take_along_axis(v, (n // 2)[:, None], axis=1)
    return np.where(n[:, None] > 0, 0.5 * (a + b), 0.0)
