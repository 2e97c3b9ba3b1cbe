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
and the pin's turn in the image, see ``stations.view_angles``) on renders at this inspection pose; every
station's centre has its predicted offset removed.  This holds for dark-on-bright (backlight) bars
alike.

A pose that is turned a little tilts every pin alike, a bent pin tilts alone: with two or more
pins, each pin's tilt against its projection is also measured against the median of the others'
(``_relative_tilts``; the tilts are residuals against each pin's own projected line, so parallel
pins converging in perspective have equal ones), and the larger of the two deviations counts.

What a pin's deviation is taken against (the bundle's ``inspection.pin_reference``): ``pose``, where the
found pose puts the straight pin (the set-up's rule); ``pins``, the other pins (``against_the_others``:
the median of the others' signed deviations; of two pins, the one nearer the pose).  Under a look the
set-up never rendered the pose can scatter by more than a tight pin's whole allowance (a DE-9's 0.05 mm)
while moving every lead alike; a lead bent alone still reads its bend, and leads bent all alike, like a
shifted part, are what the correction brings to the holes.  Commissioning chooses ``pins`` only where
the cell's pose scatter leaves no accept margin and the pins' own does.  Against the pins the tilt against the others
(above) does not count: a turned pose tilts every lead alike and so shifts their tips alike, which that
reading already takes out, and a short lead's tilt is the noisier measurement.

The rule (ISO 14253-1 style): a pin passes when its measured deviation is at most its allowed
deviation (hole clearance, (hole - pin) / 2) minus the guard band, the measurement uncertainty the
set-up derived from simulated straight pins of this part; a bend just above the limit is then
never accepted.  A pin the set-up excluded (``inspect: false``: no in-hand state of the pose shows it)
is reported, never checked; a pin this frame cannot observe fails: stations hidden at this pose by a
finger, the body or another pin (``pins.occlusion``) are not measured, and a pin left with fewer than
``MIN_STATIONS`` of them, or none beyond 60 % of its length, is not observable.  The paper's four scores come from
``service.vision.pins.scores`` at the same pose, reported beside the verdict, never part of it.
Stations and bars: ``pins.stations``; the pin and the crop: ``pins.model``.
"""

from __future__ import annotations

import numpy as np

from service.core.camera_model import CameraModel
from service.vision.pins.model import SEARCH_MM, Crop, PinModel
from service.vision.pins.stations import FRACTIONS, bar_centres, bent_angles, row_medians
from service.vision.result import PinVerdict

PIN_REFERENCES = ("pose", "pins")
MIN_PINS_FOR_REFERENCE = 2  # observed pins the "pins" reference needs
MIN_STATIONS = 18  # fewer measured stations than this, or none beyond 60 % of the length: not observable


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
        angles = bent_angles(st, camera, slope[st.pin_row])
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
    med = row_medians(y, finite)
    spread = row_medians(np.abs(y - med), finite)
    used = finite & (np.abs(y - med) <= 3 * np.maximum(1.4826 * spread, 0.003))
    for _ in range(3):
        a, b = _lines(s, y, used)
        r = np.where(finite, np.abs(y - (a[:, None] * s + b[:, None])), np.inf)
        keep = r <= 3 * np.maximum(1.4826 * row_medians(r, used), 0.003)
        if np.array_equal(keep, used):
            break
        used = keep
    a, b = _lines(s, y, used)
    r = np.where(used, y - (a[:, None] * s + b[:, None]), 0.0)
    return a, b, used, np.sqrt((r**2).sum(1) / np.maximum(used.sum(1), 1))


def check_pins(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel], *,
               guard_band_mm: float = 0.0, search_mm: float = SEARCH_MM, reference: str = "pose") -> list[PinVerdict]:
    """Per pin: measured tip deviation (mm, image plane) against its limit minus the guard band;
    unobservable pins fail, excluded pins pass unchecked.  The paper's scores are not part of the
    verdict: ``pins.scores.with_scores`` adds them.

    crop : ``model.inspection_crop`` of the frame at the pose; cam_T_obj : (4, 4) refined pose;
    reference : what a deviation is taken against (``PIN_REFERENCES``, the module docstring)
    """
    active = [p for p in pins if p.inspect]
    metric = dict(zip((p.index for p in active), measure_pins(crop, camera, cam_T_obj, active, search_mm=search_mm)))
    if reference == "pins":
        metric = _against_the_others(metric)
    relative = _relative_tilts(active, [metric[p.index] for p in active])
    verdicts = []
    for pin in pins:
        if not pin.inspect:
            verdicts.append(PinVerdict(index=pin.index, ok=True, observable=False, checked=False, limit_mm=pin.limit_mm,
                                       scores={"note": "excluded at set-up: no in-hand state of the pose shows this pin"}))
            continue
        m = metric[pin.index]
        accept_mm = pin.limit_mm - guard_band_mm
        if m["deviation_mm"] is None:
            verdicts.append(PinVerdict(index=pin.index, ok=False, observable=False, limit_mm=pin.limit_mm,
                                       scores={"stations": m["stations"], "accept_mm": accept_mm}))
            continue
        rel, counts = relative.get(pin.index, (0.0, False))
        against_pins = "pose_deviation_mm" in m  # too few observed pins: read against the pose, tilts counted
        dev = max(abs(m["deviation_mm"]), rel if counts and not against_pins else 0.0)
        verdicts.append(PinVerdict(
            index=pin.index, ok=bool(dev <= accept_mm), observable=True, tip_deviation_mm=dev, limit_mm=pin.limit_mm,
            scores={"metric_mm": dev, "signed_mm": m["deviation_mm"], "pose_signed_mm": m.get("pose_deviation_mm", m["deviation_mm"]),
                    "tilt": m["tilt"], "relative_mm": rel, "fit_rms_mm": m["fit_rms_mm"],
                    "stations": m["stations"], "accept_mm": accept_mm},
        ))
    return verdicts


def against_the_others(signed: dict) -> dict:
    """{pin: its signed deviation (mm) against the others'}: with three or more pins minus the median of
    the others'; with two the one nearer the pose is the other's reference (it reads 0, the other their
    difference: which of two parallel leads is bent one view cannot tell, the pair is judged whole); with
    one, as given."""
    if len(signed) < MIN_PINS_FOR_REFERENCE:
        return dict(signed)
    keys = list(signed)
    dev = np.array([signed[k] for k in keys])
    if len(keys) == 2:
        far = int(abs(dev[1]) > abs(dev[0]))
        return {keys[far]: float(dev[far] - dev[1 - far]), keys[1 - far]: 0.0}
    return {k: float(d - o) for k, d, o in zip(keys, dev, _medians_of_the_others(dev))}


def _against_the_others(metric: dict) -> dict:
    """``metric`` with each observed pin's signed deviation taken ``against_the_others`` (its pose-referenced
    one kept as ``pose_deviation_mm``); unchanged with fewer than ``MIN_PINS_FOR_REFERENCE`` observed pins."""
    seen = {i: m["deviation_mm"] for i, m in metric.items() if m["deviation_mm"] is not None}
    if len(seen) < MIN_PINS_FOR_REFERENCE:
        return metric
    out = dict(metric)
    for i, d in against_the_others(seen).items():
        out[i] = {**metric[i], "deviation_mm": d, "pose_deviation_mm": seen[i]}
    return out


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
