"""Learn from the cell's own frames of good parts what no cell file describes, and write it into the bundle.

The set-up renders its pin models under the look the cell file states; a real cell's leads, plastic,
fingers and lights are whatever they are.  Frames of straight parts taken in the cell, unlabelled and
with their natural slips, show that look.  Commissioning measures them with the device's own inspection
(``service.vision.pipeline.Inspector``) and changes only values the device already reads:

- per pin, the bar's look (polarity, width, contrast, the template across the lead) measured on the
  cell's frames at each frame's found pose (median over the frames), where the render's look differs;
- per pin, the bar offset: the median signed tip deviation of the straight pins is a bias of the look
  (a highlight that sits beside the axis in this light), removed from ``bar_offset_mm``;
- the guard band from the straight scatter the cell really shows (``GUARD_SIGMAS`` x the worst pin's
  RMS, plus the set-up's limit-bend shortfall), hence each pin's accept limit;
- what the pins are read against: the pose, or the other pins where the cell's pose scatter leaves no
  accept margin and the pins' own does (``inspection.pin_reference``);
- the minimum score from the good parts' scores (lowered only, never above the build's), and the score
  under which the second search runs (``setup_tools.commission.search_gate``);
- the camera's turn off its calibrated pose, where the straight pins show one
  (``setup_tools.commission.camera_turn``), in ``inspection_pose.cam_T_g``.

Frames are not all good: one the bundle cannot find is listed and left out; a bent part among them
reads far from the other frames' distribution (robust: median and MAD over the frames, per pin, of the
signed deviation and of the tilt against the other pins) and is left out, never learned as straight.
Refused (``UserError``, one line) when too few frames remain, or when a pin's straight readings leave no
accept margin under its allowed deviation.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

from service import __version__
from service.bundle.archive import Bundle
from service.bundle.contract import SCHEMA_VERSION
from service.core.errors import UserError
from service.vision.match_parameters import DEFAULT
from service.vision.pins.metric import MIN_PINS_FOR_REFERENCE, against_the_others
from service.vision.pins.model import PinModel
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.pin_look import calibrate_pin_look
from setup_tools.build.pin_models import GUARD_SIGMAS
from setup_tools.commission.camera_turn import TURN_FRAMES, fit_camera_turn, turned
from setup_tools.commission.frames import Frame
from setup_tools.commission.readings import FIND_MIN_SCORE, Reading, lenient, read_all, with_manifest
from setup_tools.commission.search_gate import learn_second_search

MIN_FRAMES = 12  # frames found and straight that commissioning learns from, at least
SCORE_MARGIN = 0.1  # the learned minimum score sits this far below the good parts' lowest
BENT_SIGMAS = 6.0  # a pin this many robust sigmas from the frames' median reads bent ...
BENT_SHARE = 0.3  # ... if also this share of its allowed deviation away
_MIN_SIGMA_MM = 0.002  # a floor for the robust sigma (quantised readings on very clean frames)


@dataclass
class Commissioned:
    """The next bundle's manifest and arrays, and what changed (for the report)."""

    manifest: dict
    arrays: dict
    preview_png: bytes | None
    changes: list
    excluded: list
    figures: dict


def bent_frames(readings: list[Reading], allowed_mm: dict) -> dict:
    """{frame name: reason} for found frames with a pin that reads far from the other frames' distribution
    (the pin furthest beyond its threshold named)."""
    worst: dict = {}
    for key, what in (("signed", "tip deviation"), ("relative", "tilt against the other pins")):
        for index, allowed in allowed_mm.items():
            got = [(r.name, getattr(r, key)[index]) for r in readings if index in getattr(r, key)]
            if len(got) < 3:
                continue
            v = np.array([x for _, x in got])
            med = float(np.median(v))
            sigma = max(1.4826 * float(np.median(np.abs(v - med))), _MIN_SIGMA_MM)
            limit = max(BENT_SIGMAS * sigma, BENT_SHARE * allowed)
            for name, x in got:
                excess = abs(x - med) / limit
                if excess > 1 and excess > worst.get(name, (0.0, ""))[0]:
                    worst[name] = (excess, f"pin {index} reads bent: {what} {x:+.3f} mm, the frames' median {med:+.3f} mm "
                                           f"(robust sigma {sigma:.3f} mm)")
    return {name: why for name, (_, why) in worst.items()}


def straight_scatter(readings: list[Reading], bias: dict, inspected: list[int], *, against_pins: bool = False):
    """({pin: RMS}, {pin: largest reading}) of the straight pins' signed tip deviations, each pin's ``bias``
    removed, read against the pose or (``against_pins``) against the other pins as the device's ``pin_reference:
    pins`` reads them (``metric.against_the_others``); None against the pins for a part of too few pins."""
    if against_pins and len(inspected) < MIN_PINS_FOR_REFERENCE:
        return None
    values: dict = {i: [] for i in inspected}
    widest: dict = {i: 0.0 for i in inspected}
    for r in readings:
        d = {i: r.signed[i] - bias.get(i, 0.0) for i in inspected if i in r.signed}
        for i, v in (against_the_others(d) if against_pins else d).items():
            values[i].append(v)
            # against the pose the verdict also takes the tilt against the other pins
            widest[i] = max(widest[i], abs(v), 0.0 if against_pins else r.relative.get(i, 0.0))
    return {i: float(np.sqrt(np.mean(np.square(v)))) if v else 0.0 for i, v in values.items()}, widest


def learn_looks(frames: list[Frame], readings: list[Reading], inspector: Inspector, pins: list[dict]) -> dict:
    """{pin index: look} where the cell's frames show the pin's bar: polarity by majority, width, contrast
    and the template (element-wise median of the frames' templates, centred) over the frames."""
    by_name = {f.name: f for f in frames}
    looks: dict = {}
    for r in readings:
        image = by_name[r.name].images[0]
        cam_T_obj = inspector.model.cam_T_g @ r.g_T_obj
        for p in pins:
            if not p.get("inspect", True):
                continue
            look = calibrate_pin_look(image, inspector.model.camera, cam_T_obj, PinModel.from_manifest(p))
            if look["bar_profile"] is not None and look["bar_contrast"] > 0:
                looks.setdefault(p["index"], []).append(look)
    out = {}
    for index, got in looks.items():
        if len(got) < max(3, len(readings) // 2):
            continue  # the cell rarely shows a bar like this: keep the render's look
        polarity = 1 if sum(g["bar_polarity"] for g in got) >= 0 else -1
        got = [g for g in got if g["bar_polarity"] == polarity]
        half = max(len(g["bar_profile"]) for g in got) // 2
        profiles = np.zeros((len(got), 2 * half + 1))
        for row, g in enumerate(got):
            k = len(g["bar_profile"]) // 2
            profiles[row, half - k: half + k + 1] = g["bar_profile"]
        profile = np.median(profiles, axis=0)
        nz = np.flatnonzero(profile > 0)
        reach = max(half - nz[0], nz[-1] - half) if len(nz) else half
        out[index] = {"bar_polarity": polarity,
                      "bar_width_mm": float(np.median([g["bar_width_mm"] for g in got])),
                      "bar_contrast": float(np.median([g["bar_contrast"] for g in got])),
                      "bar_profile": [round(float(x), 3) for x in profile[half - reach: half + reach + 1]]}
    return out


def figures(readings: list[Reading], min_score: float, inspected: list[int]) -> dict:
    """Figures of a set of readings of good parts: accepted (at ``min_score``), scores, per pin median and
    max |tip deviation| and the share of frames that observed it."""
    n = max(len(readings), 1)
    accepted = sum(r.code == ResultCode.ACCEPT and r.score >= min_score for r in readings)
    pins = {}
    for i in inspected:
        d = [r.deviation[i] for r in readings if i in r.deviation]
        pins[str(i)] = {"observed": round(len(d) / n, 3),
                        "median_mm": round(float(np.median(d)), 4) if d else None,
                        "max_mm": round(float(np.max(d)), 4) if d else None}
    scores = [r.score for r in readings if r.found]
    return {"frames": len(readings), "accepted": int(accepted),
            "score_min": round(float(min(scores)), 3) if scores else None,
            "score_median": round(float(np.median(scores)), 3) if scores else None, "pins": pins}


def enough(used: int, frames: int, why: str) -> None:
    if used < MIN_FRAMES:
        raise UserError(f"{used} of {frames} frames show a straight part the bundle finds ({why}); commissioning "
                        f"needs at least {MIN_FRAMES}")


def commission(bundle: Bundle, frames: list[Frame], *, bundle_sha256: str = "") -> Commissioned:
    """The next version of a one-view ``bundle`` commissioned on ``frames`` (good parts in the cell; several
    views: ``setup_tools.commission.views``); ``UserError`` when the frames cannot support it."""
    m0 = bundle.manifest
    pins0 = m0["pins"]
    inspected = [p["index"] for p in pins0 if p.get("inspect", True)]
    allowed = {p["index"]: float(p["allowed_deviation_mm"]) for p in pins0 if p.get("inspect", True)}
    finder = Inspector(with_manifest(bundle, lenient(m0)))
    readings = read_all(finder, frames)
    excluded = [{"frame": r.name, "reason": f"part not found: {r.message or r.code.name.lower()}"}
                for r in readings if not r.found]
    found = [r for r in readings if r.found]
    bent = bent_frames(found, allowed)
    excluded += [{"frame": name, "reason": why} for name, why in bent.items()]
    good = [r for r in found if r.name not in bent]
    enough(len(good), len(frames), f"{len(readings) - len(found)} not found, {len(bent)} bent")
    before = figures(good, m0["search"]["min_score"], inspected)
    changes = []
    good_frames = [f for f in frames if f.name in {r.name for r in good}]

    # the camera's turn off its calibrated pose, where the straight pins show one
    turn, was, now = fit_camera_turn(bundle, good_frames[:TURN_FRAMES], good[:TURN_FRAMES])
    m1 = turned(m0, turn)
    if turn != (0.0, 0.0):
        changes.append(f"camera turned {turn[0]:+.2f} deg azimuth, {turn[1]:+.2f} deg elevation about the centre of its "
                       f"view (straight pins' mean |tip deviation| {was:.3f} -> {now:.3f} mm)")
        finder = Inspector(with_manifest(bundle, lenient(m1)))
        good = read_all(finder, good_frames)

    # the bar's look the cell shows, where it differs from the render's
    looks = learn_looks(frames, good, finder, pins0)
    pins = m1["pins"]
    for p in pins:
        if p["index"] in looks:
            new = looks[p["index"]]
            if new["bar_polarity"] != p.get("bar_polarity", 1):
                changes.append(f"pin {p['index']}: bar polarity {p.get('bar_polarity', 1):+d} -> {new['bar_polarity']:+d}")
            changes.append(f"pin {p['index']}: bar look from the cell (width {p.get('bar_width_mm') or 0:.3f} -> "
                           f"{new['bar_width_mm']:.3f} mm, contrast {p.get('bar_contrast') or 0:.0f} -> "
                           f"{new['bar_contrast']:.0f} grey levels)")
            p.update(new)

    # the bias of the look: what straight pins read, median over the frames; and their scatter about it
    second = read_all(Inspector(with_manifest(bundle, lenient(m1))), good_frames)
    # a bend that the camera's turn or the render's look hid reads out now
    later = bent_frames(second, allowed)
    if later:
        excluded += [{"frame": name, "reason": why} for name, why in later.items()]
        second = [r for r in second if r.name not in later]
        good_frames = [f for f in good_frames if f.name not in later]
        enough(len(second), len(frames), f"{len(excluded)} left out")
    bias = {}
    for p in pins:
        d = [r.signed[p["index"]] for r in second if p["index"] in r.signed]
        if d:
            bias[p["index"]] = float(np.median(d))
            p["bar_offset_mm"] = float(p.get("bar_offset_mm", 0.0) + bias[p["index"]])
            if abs(bias[p["index"]]) >= 0.001:
                changes.append(f"pin {p['index']}: bar offset {bias[p['index']]:+.3f} mm (straight pins' median reading)")
    # a bar offset moves every station's centre alike: the tip reading by just as much
    pin_rms, largest = straight_scatter(second, bias, inspected)
    shortfall = float((m0["inspection"].get("setup") or {}).get("limit_bend_shortfall_mm", 0.0))

    def margin(scatter) -> bool:  # the guard band this scatter needs leaves every straight pin inside its accept limit
        rms, big = scatter
        guard = GUARD_SIGMAS * max(rms.values()) + shortfall
        return all(big[i] + guard < allowed[i] for i in rms)

    # against the other pins only where the pose leaves no margin: that reference gives up the tilt check
    # and, of two leads, which one is bent (an LED read so, though its pose left a margin, missed 4 of 148
    # bends at the limit against 1 read against the pose)
    against_pins = straight_scatter(second, bias, inspected, against_pins=True)
    if against_pins and not margin((pin_rms, largest)) and margin(against_pins):
        changes.append(f"pins read against the other pins, not the pose (worst straight RMS "
                       f"{max(pin_rms.values()):.4f} -> {max(against_pins[0].values()):.4f} mm: the pose scatters more than the pins)")
        pin_rms = against_pins[0]
        m1["inspection"]["pin_reference"] = "pins"
    rms = max(pin_rms.values())
    guard = GUARD_SIGMAS * rms + shortfall
    worst = max(inspected, key=lambda i: GUARD_SIGMAS * pin_rms[i] + shortfall - allowed[i])
    if guard >= allowed[worst]:
        raise UserError(f"pin {worst}: straight scatter {GUARD_SIGMAS * pin_rms[worst] + shortfall:.3f} mm in this cell "
                        f"({GUARD_SIGMAS:g} x its RMS {pin_rms[worst]:.4f} mm + the set-up's limit-bend shortfall), "
                        f"allowed {allowed[worst]:.3f} mm: no accept margin")
    old_guard = float(m0["inspection"]["guard_band_mm"])
    changes.append(f"guard band {old_guard:.4f} -> {guard:.4f} mm ({GUARD_SIGMAS:g} x the worst pin's straight RMS "
                   f"{rms:.4f} mm in this cell + the set-up's limit-bend shortfall {shortfall:.4f} mm)")
    m1["inspection"]["guard_band_mm"] = guard
    m1["inspection"]["guard_band_rule"] = (
        f"commissioned: {GUARD_SIGMAS:g} x the largest per-pin RMS tip deviation of the straight pins on "
        f"{len(second)} frames of the cell + the set-up's limit-bend shortfall")
    cutoffs = m1["inspection"].get("cutoffs") or {}
    if "metric" in cutoffs:
        cutoffs["metric"] = {"accept_at_most_mm": {str(p["index"]): p["allowed_deviation_mm"] - guard for p in pins}}
    # the good parts' scores: the minimum score, lowered where the cell's look scores lower than the render's
    scores = [r.score for r in second if r.found]
    min_score = float(min(m0["search"]["min_score"], max(FIND_MIN_SCORE, min(scores) - SCORE_MARGIN)))
    if min_score < m0["search"]["min_score"]:
        changes.append(f"minimum score {m0['search']['min_score']:.2f} -> {min_score:.2f} (good parts' lowest "
                       f"{min(scores):.2f} in this cell)")
    m1["search"]["min_score"] = min_score
    gate, gate_figures = learn_second_search(with_manifest(bundle, m1), good_frames)
    if gate is not None:
        changes.append(f"second search below score {gate:.3f}, was {DEFAULT.second_search_below:.2f} (good parts' lowest "
                       f"first-search score {gate_figures['first_score_min']:.3f}; the second search was "
                       f"needed on {gate_figures['second_search_needed']} of {gate_figures['frames']}, worsened "
                       f"{gate_figures['second_search_worsened']})")
    m1["search"]["second_search_below"] = gate

    # the commissioned bundle on the same frames, as the device runs it
    final = read_all(Inspector(with_manifest(bundle, m1)), good_frames)
    per_pin = {}
    for i in inspected:
        signed = np.array([r.signed[i] for r in final if i in r.signed])
        dev = np.array([r.deviation[i] for r in final if i in r.deviation])
        per_pin[i] = {"seen": len(dev) / len(final), "rms": float(np.sqrt(np.mean(signed**2))) if len(signed) else 0.0,
                      "max": float(dev.max()) if len(dev) else 0.0}
        if per_pin[i]["max"] + guard >= allowed[i]:
            raise UserError(f"pin {i}: straight scatter {per_pin[i]['max'] + guard:.3f} mm in this cell (largest straight "
                            f"reading {per_pin[i]['max']:.3f} mm + guard band {guard:.3f} mm), allowed "
                            f"{allowed[i]:.3f} mm: no accept margin")
    after = figures(final, min_score, inspected)

    m1["schema_version"] = SCHEMA_VERSION
    m1["part"]["version"] = int(m0["part"]["version"]) + 1
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    m1["created"], m1["tool_version"] = now, __version__
    m1["commissioning"] = {
        "from_version": int(m0["part"]["version"]),
        "from_sha256": bundle_sha256,
        "created": now,
        "frames": len(frames),
        "frames_used": len(second),
        "frame_sha256": [s for f in frames for s in f.sha256],
        "excluded": excluded,
        "camera_turn_deg": [round(turn[0], 4), round(turn[1], 4)],
        "pins": [{"index": i, "seen_share": round(per_pin[i]["seen"], 4), "bias_mm": round(bias.get(i, 0.0), 5),
                  "straight_rms_mm": round(per_pin[i]["rms"], 5), "straight_max_mm": round(per_pin[i]["max"], 5)}
                 for i in inspected],
        "before": before,
        "after": after,
    }
    return Commissioned(m1, bundle.arrays, bundle.preview_png, changes, excluded, {"before": before, "after": after})
