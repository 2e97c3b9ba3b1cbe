"""Metric pin check: measure each pin's centre line in the image and its tip's lateral deviation in mm.

At the refined pose every pin's straight model (base, axis) is projected through the full camera
model; at stations along the pin the intensity profile across it is sampled and the pin's bar (a
bright or dark bump, as the set-up measured it on the part's own render) is located by the
centroid of its part above half its height: every sample of the bar votes, so the centre is good
to a few hundredths of a pixel under sensor noise, where an edge pair on a 3-px highlight is not.
Each station's centre is taken against the projected straight pin at that station and converted
to mm at the station's depth (a displacement perpendicular to the line of sight), so a straight pin
measures zero from any view; a robust line through the stations, extrapolated to the tip, gives
the tip's deviation.  Only the deviation across the line of sight is observable from one view.

Where the bar sits on a lead depends on the view: a square lead seen turned shows one face bright
and one dim (at 30 deg the bar is 0.1 mm beside the axis), the highlight on a round one follows
the half-vector between light and ray.  The set-up learns, per pin, the bar's offset from the axis
and how it moves with the view (``bar_model``: the optical axis and the ray in the pin's own frame
and the pin's turn in the image, see ``_view_angles``) on renders at this inspection pose; every
station's centre has its predicted offset removed.  This holds for dark-on-bright (backlight) bars
alike.

A pose that is turned a little tilts every pin alike, a bent pin tilts alone: with two or more
pins, each pin's tilt against its projection is also measured against the median of the others'
(``_relative_tilts``; the tilts are residuals against each pin's own projected line, so parallel
pins converging in perspective have equal ones), and the larger of the two deviations counts.

The rule (ISO 14253-1 style): a pin passes when its measured deviation is at most its allowed
deviation (hole clearance, (hole - pin) / 2) minus the guard band, the measurement uncertainty the
set-up derived from simulated straight pins of this part; a bend just above the limit is then
never accepted.  A pin the set-up excluded (``inspect: false``: no pose sees it) is reported, never
checked; a pin this frame cannot observe fails.  The paper's four scores come from
``service.vision.pins.scores`` at the same pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.imaging import levels8
from service.vision.pins.scores import score_pins
from service.vision.result import PinVerdict

FRACTIONS = np.linspace(0.15, 0.95, 48)  # stations along the pin, share of its length from the base (~3-8 px apart)
MIN_STATIONS = 18  # fewer measured stations than this, or none beyond 60 % of the length: not observable
PROFILE_STEP_MM = 0.02  # sampling of the bar's template across the pin
_MIN_AMPLITUDE = 0.4  # a station's bar must show at least this share of its pin's contrast in the frame
_MIN_FRAME_AMPLITUDE = 0.1  # ... and of the template's: the light may dim the bar, not make it vanish
_MIN_SIMILARITY = 0.7  # normalised correlation of the station's profile with the template at its peak
_STEP_PX = 0.5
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
    slopes times the angles' difference from them (the ``VIEW_ANGLES`` of ``_view_angles``); fitted at
    set-up on renders at the inspection pose, so a turned square lead or an off-axis highlight is not a bend.
    ``bar_profile``: the bar's template across the pin (polarity applied, background 0, grey levels,
    ``PROFILE_STEP_MM`` apart, centred on the projected axis), taken on the part's own clean render at
    the inspection pose; the stations find it by matched filtering.
    ``inspect`` False: the set-up found no pose that sees the pin; it is not checked.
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
    def from_manifest(cls, d: dict) -> "PinModel":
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
        """Predicted bar offset (mm, across the pin) at stations seen at ``angles_rad`` ((N, 5), ``_view_angles``)."""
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
    unseen: np.ndarray | None = None  # same crop of the unseen (finger) mask, True = unseen


def pin_crop(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
             reach_mm: float, unseen: np.ndarray | None = None) -> Crop:
    """Crop around the projected pins plus ``reach_mm`` (and a smoothing margin), smoothed."""
    ends = np.concatenate([np.stack([p.base_mm, p.tip_mm]) for p in pins]) if pins else np.zeros((1, 3))
    cam = T.apply(cam_T_obj, ends)
    uv = camera.project(cam)
    reach_px = reach_mm * camera.K[0, 0] / max(float(cam[:, 2].min()), 1e-6) + 8
    h, w = image.shape
    u0, v0 = (int(max(0, np.floor(x - reach_px))) for x in uv.min(axis=0))
    u1, v1 = (int(min(m, np.ceil(x + reach_px) + 1)) for x, m in zip(uv.max(axis=0), (w, h)))
    u1, v1 = max(u1, u0 + 1), max(v1, v0 + 1)
    crop = cv2.GaussianBlur(levels8(image[v0:v1, u0:u1]), (0, 0), _SMOOTH_PX)
    return Crop(crop, u0, v0, None if unseen is None else unseen[v0:v1, u0:u1])


@dataclass(frozen=True)
class _Stations:
    """Profiles across every pin at its stations: rows = (pin, station), sampled at offsets ``t`` (px)."""

    pin_row: np.ndarray  # (R,) position of the row's pin in the pin list
    s_mm: np.ndarray  # (R,) station distance from the base along the pin
    mm_per_px: np.ndarray  # (R,) mm across the line of sight at the station's depth per pixel across the projected pin
    t: np.ndarray  # (S,)
    profiles: np.ndarray  # (R, S) polarity * grey (the bar is a bump upwards), NaN off the crop
    valid: np.ndarray  # (R,) whole profile in the crop, station not on an unseen region
    angles: np.ndarray  # (R, 5) the station's view angles, radians (``_view_angles``)
    centres_cam: np.ndarray  # (R, 3) the straight pin's point at the station, camera frame, mm
    axis_cam: np.ndarray  # (R, 3) its axis
    e1_cam: np.ndarray  # (R, 3) its cross-section reference (``_cross_reference``)
    n_cam: np.ndarray  # (R, 3) the direction across the line of sight that the profile sees (unit)


def _stations(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
              reach_mm: float, fractions=FRACTIONS) -> _Stations:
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
    if crop.unseen is not None:
        c = np.clip(np.round(uv - (crop.u0, crop.v0)).astype(int), 0, (w - 1, h - 1))
        valid &= ~crop.unseen[c[:, 1], c[:, 0]]
    polarity = np.repeat([p.bar_polarity or 1 for p in pins], len(fr)).astype(np.float32)
    pin_row = np.repeat(np.arange(len(pins)), len(fr))
    return _Stations(pin_row, s, mm_per_px, t, prof * polarity[:, None], valid, _view_angles(axis_cam, e1_cam, centres, along),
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


def _bent_angles(st: _Stations, camera: CameraModel, tilt: np.ndarray) -> np.ndarray:
    """The view angles of each station on the pin bent about its base by ``tilt`` (R,) (mm across the
    line of sight per mm along the pin, as measured): a bent lead turns its faces against the view too,
    which the bar model must follow or it reads a bend short (5-10 % of it at 20 deg elevation)."""
    axis = st.axis_cam + tilt[:, None] * st.n_cam
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    centres = st.centres_cam + st.s_mm[:, None] * (axis - st.axis_cam)
    along = camera.project(centres + 0.1 * axis) - camera.project(centres)
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-12)
    e1 = st.e1_cam - np.einsum("ij,ij->i", st.e1_cam, axis)[:, None] * axis
    return _view_angles(axis, e1 / np.linalg.norm(e1, axis=1, keepdims=True), centres, along)


VIEW_ANGLES = ("optical_azimuth", "optical_elevation", "image_turn", "ray_azimuth", "ray_elevation")


def _cross_reference(axis: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors perpendicular to each pin ``axis`` (object frame), fixed to the part: the pin's
    own frame in which its look (faces of a square lead, a highlight) is described."""
    ref = np.eye(3)[np.argmin(np.abs(axis), axis=1)]
    e1 = ref - np.einsum("ij,ij->i", ref, axis)[:, None] * axis
    return e1 / np.linalg.norm(e1, axis=1, keepdims=True)


def _view_angles(axis_cam: np.ndarray, e1_cam: np.ndarray, centres_cam: np.ndarray, along_px: np.ndarray) -> np.ndarray:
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


def _bars(st: _Stations, min_contrast: np.ndarray):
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


def calibrate_pin_look(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pin: PinModel) -> dict:
    """How a straight pin looks on a clean render at ``cam_T_obj``: ``bar_polarity``, ``bar_width_mm`` (at half
    height), ``bar_contrast`` (grey levels) and ``bar_profile`` (the template, see ``PinModel``)."""
    reach = 1.5 * pin.diameter_mm
    crop = pin_crop(image, camera, cam_T_obj, [pin], reach_mm=reach)
    best = {"bar_polarity": 1, "bar_width_mm": pin.diameter_mm, "bar_contrast": 0.0, "bar_profile": None}
    for polarity in (1, -1):
        probe = PinModel(pin.index, pin.base_mm, pin.tip_mm, pin.diameter_mm, pin.limit_mm, bar_polarity=polarity)
        st = _stations(crop, camera, cam_T_obj, [probe], reach_mm=reach, fractions=np.linspace(0.3, 0.9, 25))
        centre, width, contrast = _bars(st, np.full(len(st.s_mm), 2.0))
        # the bar of this polarity must sit on the pin (within a quarter of its diameter)
        on_pin = np.abs(centre) * st.mm_per_px < 0.25 * pin.diameter_mm
        if on_pin.sum() >= 3 and np.nanmedian(contrast[on_pin]) > best["bar_contrast"]:
            best = {"bar_polarity": polarity, "bar_width_mm": float(np.nanmedian(width[on_pin] * st.mm_per_px[on_pin])),
                    "bar_contrast": float(np.nanmedian(contrast[on_pin])), "bar_profile": _template(st, on_pin)}
    return best


def _template(st: _Stations, rows: np.ndarray) -> list[float]:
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
                search_mm: float = 1.5) -> tuple[_Stations, np.ndarray]:
    """The stations of every pin and each one's raw bar centre (mm across the projected straight pin at
    the station's depth, NaN where no bar like the template is found), before any bar offset.

    Matched filtering: the centre is where the profile correlates best with the pin's template (the
    correlation peak nearest the projected pin with at least ``_MIN_AMPLITUDE`` of its contrast and
    ``_MIN_SIMILARITY`` of its shape).  The correlation of a blurred profile with the template is the
    blur applied to the template's autocorrelation, symmetric whatever the bar's shape: lens blur,
    exposure and a background offset do not move the peak, even on the lopsided bar of a turned
    square lead.  Pins without a template (older bundles) use the centroid of the bar's upper half.
    """
    st = _stations(crop, camera, cam_T_obj, pins, reach_mm=search_mm + max(p.width_mm for p in pins))
    contrast = np.array([0.4 * (p.bar_contrast or 25.0) for p in pins])[st.pin_row]
    centre, width, _ = _bars(st, contrast)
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


def _matched(st: _Stations, rows: np.ndarray, templates: np.ndarray) -> np.ndarray:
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
    median = _row_medians(heights, seen)[:, 0]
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


def measure_pins(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
                 search_mm: float = 1.5) -> list[dict]:
    """Per pin: signed tip deviation (mm, across the projected pin, perpendicular to the line of sight at
    the pin's depth, each station's predicted bar offset removed), tilt against the projection, line-fit
    RMS (mm), stations used; ``deviation_mm`` None where the pin cannot be observed."""
    if not pins:
        return []
    st, centre_mm = bar_centres(crop, camera, cam_T_obj, pins, search_mm=search_mm)
    shape = (len(pins), len(FRACTIONS))
    s = st.s_mm.reshape(shape)
    angles = st.angles
    for _ in range(2):  # the straight pin's view, then the view of the pin as bent as it measured
        predicted = np.empty(len(centre_mm))
        for k, pin in enumerate(pins):
            rows = st.pin_row == k
            predicted[rows] = pin.bar_offset(angles[rows])
        dev = (centre_mm - predicted).reshape(shape)
        slope, intercept, used, rms = _robust_lines(s, dev)
        angles = _bent_angles(st, camera, slope[st.pin_row])
    reach = np.where(used, s, 0.0).max(axis=1)
    out = []
    for i, pin in enumerate(pins):
        n = int(used[i].sum())
        if n < MIN_STATIONS or reach[i] < 0.6 * pin.length_mm:
            out.append({"deviation_mm": None, "stations": int(np.isfinite(dev[i]).sum())})
            continue
        out.append({"deviation_mm": float(slope[i] * pin.length_mm + intercept[i]), "tilt": float(slope[i]),
                    "fit_rms_mm": float(rms[i]), "stations": n})
    return out


def _lines(s: np.ndarray, y: np.ndarray, used: np.ndarray):
    """Least-squares lines y = a s + b per row over its ``used`` entries: (a, b)."""
    w = used.astype(np.float64)
    y = np.where(used, y, 0.0)
    n, sx, sy = w.sum(1), (w * s).sum(1), (w * y).sum(1)
    den = n * (w * s * s).sum(1) - sx**2
    ok = np.abs(den) > 1e-12
    a = np.where(ok, (n * (w * s * y).sum(1) - sx * sy) / np.where(ok, den, 1.0), 0.0)
    return a, (sy - a * sx) / np.maximum(n, 1)


def _robust_lines(s: np.ndarray, y: np.ndarray):
    """Per row (pin): the line through its stations, refitted without stations over 3 robust sigmas
    (a station on a neighbour's bar, a glint): (a, b, used mask, RMS of the used residuals).  The first
    fit leaves out stations over 3 robust sigmas from the pin's median, so that a block of stations on
    a neighbour's bar cannot carry it (a bend's linear spread stays well inside that)."""
    finite = np.isfinite(y)
    med = _row_medians(y, finite)
    spread = _row_medians(np.abs(y - med), finite)
    used = finite & (np.abs(y - med) <= 3 * np.maximum(1.4826 * spread, 0.003))
    for _ in range(3):
        a, b = _lines(s, y, used)
        r = np.where(finite, np.abs(y - (a[:, None] * s + b[:, None])), np.inf)
        keep = r <= 3 * np.maximum(1.4826 * _row_medians(r, used), 0.003)
        if np.array_equal(keep, used):
            break
        used = keep
    a, b = _lines(s, y, used)
    r = np.where(used, y - (a[:, None] * s + b[:, None]), 0.0)
    return a, b, used, np.sqrt((r**2).sum(1) / np.maximum(used.sum(1), 1))


def _row_medians(y: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """(R, 1) median of each row's ``finite`` entries (0 for a row with none); np.nanmedian is ~10x slower here."""
    v = np.sort(np.where(finite, y, np.inf), axis=1)
    n = finite.sum(axis=1)
    a = np.take_along_axis(v, np.maximum((n - 1) // 2, 0)[:, None], axis=1)
    b = np.take_along_axis(v, (n // 2)[:, None], axis=1)
    return np.where(n[:, None] > 0, 0.5 * (a + b), 0.0)


def check_pins(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
               edges: dict | None = None, unseen: np.ndarray | None = None, guard_band_mm: float = 0.0,
               search_mm: float = 1.5) -> list[PinVerdict]:
    """Per pin: measured tip deviation (mm, image plane) against its limit minus the guard band, and
    the paper's four scores in ``scores``; unobservable pins fail, excluded pins pass unchecked.

    image : (H, W) uint8 / uint16 grey frame; cam_T_obj : (4, 4) refined pose
    edges : {pin index: (points_obj (N, 3), tangents_obj (N, 3))} the pin's model edge points
    unseen : (H, W) bool, True where nothing can be seen (fingers)
    """
    active = [p for p in pins if p.inspect]
    crop = pin_crop(image, camera, cam_T_obj, active, reach_mm=search_mm + max((p.width_mm for p in active), default=0.0),
                    unseen=unseen)
    metric = dict(zip((p.index for p in active), measure_pins(crop, camera, cam_T_obj, active, search_mm=search_mm)))
    scores = score_pins(crop, camera, cam_T_obj, active, edges or {})
    relative = _relative_tilts(active, [metric[p.index] for p in active])
    verdicts = []
    for pin in pins:
        if not pin.inspect:
            verdicts.append(PinVerdict(index=pin.index, ok=True, observable=False, checked=False, limit_mm=pin.limit_mm,
                                       scores={"note": "excluded at set-up: no inspection pose sees this pin"}))
            continue
        m, sc = metric[pin.index], scores[pin.index]
        accept_mm = pin.limit_mm - guard_band_mm
        if m["deviation_mm"] is None:
            verdicts.append(PinVerdict(index=pin.index, ok=False, observable=False, limit_mm=pin.limit_mm,
                                       scores={**sc, "stations": m["stations"], "accept_mm": accept_mm}))
            continue
        rel, counts = relative.get(pin.index, (0.0, False))
        dev = max(abs(m["deviation_mm"]), rel if counts else 0.0)
        verdicts.append(PinVerdict(
            index=pin.index, ok=bool(dev <= accept_mm), observable=True, tip_deviation_mm=dev, limit_mm=pin.limit_mm,
            scores={"metric_mm": dev, **sc, "signed_mm": m["deviation_mm"], "tilt": m["tilt"], "relative_mm": rel, "fit_rms_mm": m["fit_rms_mm"],
                    "stations": m["stations"], "accept_mm": accept_mm},
        ))
    return verdicts


def _relative_tilts(pins: list[PinModel], metric: list[dict]) -> dict:
    """{pin index: (tilt against the other pins at its tip, mm; whether it counts for the pin)}.

    A pose that is turned a little tilts every pin alike; a bent pin tilts alone: its tilt minus the
    median tilt of the others, times its length, is its deviation whatever the pose's angle error.
    With two pins a disagreement cannot say which is bent: it counts for the one farther off the pose,
    at the longer pin's length (a lean of the pose can leave the bent pin nearer it: a cap's 20 mm lead
    bent 0.26 mm across the sight measured 0.09 mm, its straight 15 mm neighbour 0.12 mm).
    """
    seen = [(p, m) for p, m in zip(pins, metric) if m["deviation_mm"] is not None]
    if len(seen) < 2:
        return {}
    tilt = np.array([m["tilt"] for _, m in seen])
    rel = np.abs(tilt - _medians_of_the_others(tilt)) * [p.length_mm for p, _ in seen]
    if len(seen) == 2:
        worse = int(abs(seen[1][1]["deviation_mm"]) > abs(seen[0][1]["deviation_mm"]))
        r = abs(tilt[1] - tilt[0]) * max(p.length_mm for p, _ in seen)
        return {p.index: (r, k == worse) for k, (p, _) in enumerate(seen)}
    return {p.index: (float(r), True) for (p, _), r in zip(seen, rel)}


def _medians_of_the_others(x: np.ndarray) -> np.ndarray:
    """(n,) the median of ``x`` without its k-th entry, for every k (n >= 2): one sort, not n medians."""
    n = len(x)
    order = np.argsort(x, kind="stable")
    s = x[order]
    pos = np.empty(n, dtype=int)
    pos[order] = np.arange(n)  # where each entry sits in the sorted array

    def others(i):  # the i-th smallest of the n - 1 others of each entry
        return s[np.where(i < pos, i, i + 1)]

    return 0.5 * (others((n - 2) // 2) + others((n - 1) // 2))


def pins_agree(verdicts: list[PinVerdict], pins: list[PinModel], *, guard_band_mm: float = 0.0) -> bool:
    """True when at least two pins are checked, all observable, and each tilts as the others do (its
    relative tilt within half its accept limit): the pipeline keeps a second pose only for such pins.

    A bend over the limit shows a relative tilt near its deviation, far over half the limit, whatever
    the pose: it never agrees, so a second pose cannot explain it away.
    """
    checked = [(v, p) for v, p in zip(verdicts, pins) if p.inspect]
    if len(checked) < 2 or not all(v.observable for v, _ in checked):
        return False
    return all(v.scores["relative_mm"] <= 0.5 * (p.limit_mm - guard_band_mm) for v, p in checked)
