"""Commissioning a bundle of several views: each view's look and scatter at the joint pose, and the views' fixed bias.

Each view of a multi-view bundle is a one-view bundle (``contract.view_manifest`` / ``view_arrays``)
with its own camera, and learns what ``learn`` learns for one view: each pin's bar look and bar
offset, its guard band, the minimum score.  It learns them at the pose the device judges the pins
at, the joint pose of all views (``service.vision.multi_view``), not at the view's own 3-DOF pose:
a turned view's own pose under a look the set-up never rendered is off by 0.1-0.6 mm at the tips in
a fifth of the LED's frames (right60), which reads as straight scatter and leaves no accept margin.
A frame any view reads bent at the joint pose, or that no view finds, is left out of every view.

In order: the first view's camera turn as one view fits it (``camera_turn``); the further views'
fixed bias against the first (``view_bias``: what makes straight parts read tilted); each view's bar
look; each view's bar offsets (the straight pins' median signed reading at the joint pose) and guard
band (``GUARD_SIGMAS`` x its worst pin's RMS about that median, plus its set-up limit-bend shortfall);
the vector guard band of the circle rule (``GUARD_SIGMAS`` x the worst pin's RMS deviation vector
length, from every view's reading less its offset, plus the largest shortfall); the minimum score.
Refused (``UserError``, one line) as for one view: too few frames, or no accept margin for a pin.
"""

from __future__ import annotations

import copy
import datetime as _dt
from dataclasses import dataclass, replace

import numpy as np

from service import __version__
from service.bundle.archive import Bundle
from service.bundle.contract import SCHEMA_VERSION, view_arrays, view_manifest
from service.core import transforms as T
from service.core.errors import UserError
from service.vision.multi_view import MultiViewInspector
from service.vision.pins.circle import deviation_vector
from service.vision.pins.stations import deviation_directions
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.pin_models import GUARD_SIGMAS
from setup_tools.commission.camera_turn import TURN_FRAMES, fit_camera_turn, turned
from setup_tools.commission.frames import Frame
from setup_tools.commission.learn import SCORE_MARGIN, Commissioned, bent_frames, enough, figures, learn_looks
from setup_tools.commission.readings import FIND_MIN_SCORE, Reading, lenient, read_all, with_manifest
from setup_tools.commission.view_bias import TILT_FRAMES, corrected, describe, untilt, untilted, view_offsets


@dataclass(frozen=True)
class JointReading:
    """One frame through every view at once: the joint reading (per pin the deviation vector's length, mm),
    the measured tilt (deg), each view's reading at the joint pose and its measuring directions (object frame)."""

    reading: Reading
    tilt_deg: float
    views: tuple = ()
    directions: tuple = ()


def view_bundle(bundle: Bundle, view: int) -> Bundle:
    """View ``view`` of ``bundle`` as a one-view bundle."""
    return replace(bundle, manifest={**view_manifest(bundle.manifest, view), "views": None},
                   arrays=view_arrays(bundle.arrays, view))


def view_frames(frames: list[Frame], view: int) -> list[Frame]:
    """The frames with view ``view``'s image alone."""
    return [Frame(f.name, (f.images[view],), (f.sha256[view],)) for f in frames]


def commission_views(bundle: Bundle, frames: list[Frame], *, bundle_sha256: str = "") -> Commissioned:
    """The next version of the several-view ``bundle`` commissioned on ``frames`` (good parts, every view
    of each); ``UserError`` when the frames cannot support it (see the module docstring)."""
    m0 = bundle.manifest
    names = [m0["inspection_pose"]["name"]] + [v["name"] for v in m0["views"]]
    allowed = {p["index"]: float(p["allowed_deviation_mm"]) for p in m0["pins"] if p.get("inspect", True)}
    readings = _read_joint(with_manifest(bundle, untilted(lenient(m0))), frames, per_view=True)
    before = _figures(readings, m0, allowed)
    excluded = [{"frame": j.reading.name, "reason": f"part not found: {j.reading.message or j.reading.code.name.lower()}"}
                for j in readings if not j.reading.found]
    found = [j for j in readings if j.reading.found]
    bent = _bent(found, allowed, names)
    excluded += [{"frame": name, "reason": why} for name, why in bent.items()]
    good = [f for f in frames if f.name in {j.reading.name for j in found} - set(bent)]
    enough(len(good), len(frames), f"{len(readings) - len(found)} not found, {len(bent)} bent")

    m1, turn, bias, changes = _camera_poses(bundle, good, names)
    changes += _learn_looks(bundle, m1, good, names)
    # each view's offset and scatter at the joint pose; a bend the render's look or the cameras hid reads out now
    second = _read_joint(with_manifest(bundle, untilted(lenient(m1))), good, per_view=True)
    if bias:
        changes.append(f"straight parts' median tilt {_median_tilt(readings):.2f} -> {_median_tilt(second):.2f} deg")
    later = _bent([j for j in second if j.reading.found], allowed, names)
    if later:
        excluded += [{"frame": name, "reason": why} for name, why in later.items()]
        second = [j for j in second if j.reading.name not in later]
        good = [f for f in good if f.name not in later]
        enough(len(good), len(frames), f"{len(excluded)} left out")
    per_view = [_learn_offsets(m0, m1, k, names[k], [j.views[k] for j in second if j.views], allowed, changes)
                for k in range(len(names))]
    vector_guard = _vector_guard(m0, m1, second, per_view, allowed, changes)
    scores = [j.reading.score for j in second if j.reading.found]
    min_score = float(min(m0["search"]["min_score"], max(FIND_MIN_SCORE, min(scores) - SCORE_MARGIN)))
    if min_score < m0["search"]["min_score"]:
        changes.append(f"minimum score {m0['search']['min_score']:.2f} -> {min_score:.2f} (good parts' lowest "
                       f"{min(scores):.2f} in this cell, the worse view's)")
    m1["search"]["min_score"] = min_score

    # the commissioned bundle on the same frames, as the device runs it
    final = _read_joint(with_manifest(bundle, m1), good)
    after = _figures(final, m1, allowed)
    for i, limit in allowed.items():
        top = after["pins"][str(i)]["max_mm"]
        if top is not None and top + vector_guard >= limit:
            raise UserError(f"pin {i}: straight scatter {top + vector_guard:.3f} mm in this cell (largest straight deviation "
                            f"vector {top:.3f} mm + vector guard band {vector_guard:.3f} mm), allowed {limit:.3f} mm: "
                            "no accept margin")
    m1["schema_version"] = SCHEMA_VERSION
    m1["part"]["version"] = int(m0["part"]["version"]) + 1
    created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    m1["created"], m1["tool_version"] = created, __version__
    views_record = [{"view": k, "name": names[k], "guard_band_mm": round(v["guard"], 5),
                     "pins": [{"index": i, "bias_mm": round(v["bias"][i], 5), "straight_rms_mm": round(v["rms"][i], 5)}
                              for i in allowed]} for k, v in enumerate(per_view)]
    for k, e in bias.items():
        shift, rot = describe(e)
        views_record[k]["fixed_bias"] = {"shift_mm": [round(float(x), 4) for x in shift],
                                         "turn_deg": [round(float(x), 4) for x in rot], "cam_T_g_times": np.round(e, 6).tolist()}
    lengths = {i: [j.reading.deviation[i] for j in final if i in j.reading.deviation] for i in allowed}
    m1["commissioning"] = {
        "from_version": int(m0["part"]["version"]), "from_sha256": bundle_sha256, "created": created,
        "frames": len(frames), "frames_used": len(good), "frame_sha256": [s for f in frames for s in f.sha256],
        "excluded": excluded, "camera_turn_deg": [round(turn[0], 4), round(turn[1], 4)],
        "pins": [{"index": i, "seen_share": after["pins"][str(i)]["observed"], "bias_mm": views_record[0]["pins"][n]["bias_mm"],
                  "straight_rms_mm": round(float(np.sqrt(np.mean(np.square(d)))), 5) if (d := lengths[i]) else 0.0,
                  "straight_max_mm": round(max(d), 5) if d else 0.0} for n, i in enumerate(allowed)],
        "before": before,
        "after": {**after, "views": views_record},
    }
    return Commissioned(m1, bundle.arrays, bundle.preview_png, changes, excluded, {"before": before, "after": after})


def _camera_poses(bundle: Bundle, good: list[Frame], names: list) -> tuple[dict, tuple, dict, list]:
    """(the manifest with the learned camera poses, the first view's turn, {view k >= 1: its fixed bias}, changes):
    the first view's camera turn as one view learns it, the further views' fixed bias against the first."""
    m0 = bundle.manifest
    first = view_bundle(bundle, 0)
    sample = view_frames(good[:TURN_FRAMES], 0)
    turn, was, now = fit_camera_turn(first, sample, read_all(Inspector(with_manifest(first, lenient(first.manifest))), sample))
    m1 = copy.deepcopy(m0)
    m1["inspection_pose"]["cam_T_g"] = turned(m0, turn)["inspection_pose"]["cam_T_g"]
    changes = []
    if turn != (0.0, 0.0):
        changes.append(f"view 0 ({names[0]}): camera turned {turn[0]:+.2f} deg azimuth, {turn[1]:+.2f} deg elevation about "
                       f"the centre of its view (straight pins' mean |tip deviation| {was:.3f} -> {now:.3f} mm)")
    offsets = view_offsets(with_manifest(bundle, m1), good)
    m1 = corrected(m1, offsets)
    turns = untilt(with_manifest(bundle, m1), good[:TILT_FRAMES])
    m1 = corrected(m1, turns)
    bias = {k: offsets.get(k, np.eye(4)) @ turns.get(k, np.eye(4)) for k in {*offsets, *turns}}
    for k, e in sorted(bias.items()):
        shift, rot = describe(e)
        changes.append(f"view {k} ({names[k]}): camera pose corrected by the views' fixed bias (shift {shift[0]:+.3f}, "
                       f"{shift[1]:+.3f}, {shift[2]:+.3f} mm, turn {rot[0]:+.3f}, {rot[1]:+.3f}, {rot[2]:+.3f} deg about the "
                       "grasp axes)")
    return m1, turn, bias, changes


def _learn_looks(bundle: Bundle, m1: dict, good: list[Frame], names: list) -> list:
    """Each view's bar look at the joint pose (``learn.learn_looks``), written into ``m1``; the changes."""
    joint = _read_joint(with_manifest(bundle, untilted(lenient(m1))), good, per_view=True)
    mv = MultiViewInspector(with_manifest(bundle, m1))
    changes = []
    for k, name in enumerate(names):
        looks = learn_looks(view_frames(good, k), [j.views[k] for j in joint], mv.views[k], view_manifest(m1, k)["pins"])
        for p in _pins(m1, k):
            new = looks.get(p["index"])
            if new is None:
                continue
            if new["bar_polarity"] != p.get("bar_polarity", 1):
                changes.append(f"view {k} ({name}): pin {p['index']}: bar polarity {p.get('bar_polarity', 1):+d} -> "
                               f"{new['bar_polarity']:+d}")
            changes.append(f"view {k} ({name}): pin {p['index']}: bar look from the cell (width "
                           f"{p.get('bar_width_mm') or 0:.3f} -> {new['bar_width_mm']:.3f} mm, contrast "
                           f"{p.get('bar_contrast') or 0:.0f} -> {new['bar_contrast']:.0f} grey levels)")
            p.update(new)
    return changes


def _learn_offsets(m0: dict, m1: dict, k: int, name: str, readings: list[Reading], allowed: dict, changes: list) -> dict:
    """View ``k``'s bar offsets and guard band from its straight readings at the joint pose, written into ``m1``:
    {"bias": {pin: mm}, "rms": {pin: mm}, "guard": mm, "shortfall": mm}."""
    bias, rms = {}, {}
    for i in allowed:
        d = np.array([r.signed[i] for r in readings if i in r.signed])
        bias[i] = float(np.median(d)) if len(d) else 0.0
        rms[i] = float(np.sqrt(np.mean((d - bias[i]) ** 2))) if len(d) else 0.0
    for p in _pins(m1, k):
        if p["index"] in allowed:
            p["bar_offset_mm"] = float(p.get("bar_offset_mm", 0.0) + bias[p["index"]])
            if abs(bias[p["index"]]) >= 0.001:
                changes.append(f"view {k} ({name}): pin {p['index']}: bar offset {bias[p['index']]:+.3f} mm (straight pins' "
                               "median reading at the joint pose)")
    where0, where1 = (m0["inspection"], m1["inspection"]) if k == 0 else (m0["views"][k - 1], m1["views"][k - 1])
    shortfall = float((where0.get("setup") or {}).get("limit_bend_shortfall_mm", 0.0))
    guard = GUARD_SIGMAS * max(rms.values()) + shortfall
    changes.append(f"view {k} ({name}): guard band {float(where0['guard_band_mm']):.4f} -> {guard:.4f} mm ({GUARD_SIGMAS:g} x "
                   f"the worst pin's straight RMS {max(rms.values()):.4f} mm at the joint pose + the set-up's limit-bend "
                   "shortfall)")
    where1["guard_band_mm"] = guard
    if k == 0:
        where1["guard_band_rule"] = (f"commissioned: {GUARD_SIGMAS:g} x the largest per-pin RMS tip deviation of the straight "
                                     f"pins at the joint pose on {len(readings)} frames of the cell + the set-up's limit-bend "
                                     "shortfall")
    return {"bias": bias, "rms": rms, "guard": guard, "shortfall": shortfall}


def _vector_guard(m0: dict, m1: dict, readings: list[JointReading], per_view: list, allowed: dict, changes: list) -> float:
    """The circle rule's guard band from the straight deviation vectors (every view's signed reading less its
    offset), written into ``m1``; ``UserError`` when it leaves a pin no accept margin."""
    pins = {p["index"]: p for p in m0["pins"] if p["index"] in allowed}
    lengths: dict = {i: [] for i in pins}
    for j in readings:
        for i, p in pins.items():
            s = np.array([v.signed.get(i, np.nan) - per_view[k]["bias"][i] for k, v in enumerate(j.views)])
            if len(s) and np.isfinite(s).all():
                dirs = np.stack([d[i] for d in j.directions])
                lengths[i].append(float(np.linalg.norm(deviation_vector(dirs, s, np.asarray(p["tip_mm"]) - np.asarray(p["base_mm"])))))
    rms = {i: float(np.sqrt(np.mean(np.square(v)))) if v else 0.0 for i, v in lengths.items()}
    shortfall = max(v["shortfall"] for v in per_view)
    guard = GUARD_SIGMAS * max(rms.values()) + shortfall
    worst = max(rms, key=lambda i: rms[i] - allowed[i] / GUARD_SIGMAS)
    if GUARD_SIGMAS * rms[worst] + shortfall >= allowed[worst]:
        raise UserError(f"pin {worst}: straight scatter of the tip's deviation vector {GUARD_SIGMAS * rms[worst] + shortfall:.3f} "
                        f"mm in this cell ({GUARD_SIGMAS:g} x its RMS {rms[worst]:.4f} mm over {len(per_view)} views + the "
                        f"set-up's limit-bend shortfall), allowed {allowed[worst]:.3f} mm: no accept margin")
    changes.append(f"vector guard band {m0['inspection']['vector_guard_band_mm'] or 0:.4f} -> {guard:.4f} mm ({GUARD_SIGMAS:g} x "
                   f"the worst pin's straight RMS deviation vector {max(rms.values()):.4f} mm in this cell + the set-up's "
                   "limit-bend shortfall)")
    m1["inspection"]["vector_guard_band_mm"] = guard
    cutoffs = m1["inspection"].get("cutoffs") or {}
    if "metric" in cutoffs:
        cutoffs["metric"] = {"accept_at_most_mm": {str(i): a - guard for i, a in allowed.items()}}
    return guard


def _pins(m: dict, view: int) -> list:
    """View ``view``'s pin entries of the several-view manifest ``m`` (view 0: the pins themselves)."""
    return m["pins"] if view == 0 else m["views"][view - 1]["pins"]


def _bent(readings: list[JointReading], allowed: dict, names: list) -> dict:
    """{frame: why} of the frames any view reads bent at the joint pose (``learn.bent_frames``)."""
    out: dict = {}
    for k, name in enumerate(names):
        for frame, why in bent_frames([j.views[k] for j in readings if j.views], allowed).items():
            out.setdefault(frame, f"view {k} ({name}): {why}")
    return out


def _read_joint(bundle: Bundle, frames: list[Frame], *, per_view: bool = False) -> list[JointReading]:
    """Every frame through the device's several-view inspection; ``per_view``: also each view's reading of
    the pins at the joint pose (``Reading``: signed, relative and tip deviation, that view's match score)."""
    mv = MultiViewInspector(bundle)
    out = []
    for f in frames:
        measured = [mv.measure(k, im) for k, im in enumerate(f.images)]
        r = mv.combine(measured)
        pose = None if r.g_T_obj is None else np.reshape(r.g_T_obj, (4, 4))
        deviation = {p.index: p.tip_deviation_mm for p in r.pins if p.observable and p.tip_deviation_mm is not None}
        reading = Reading(f.name, r.code, float(r.match_score), pose, deviation=deviation, message=r.message)
        views, directions = (), ()
        if per_view and pose is not None:
            views, directions = _at_pose(mv, measured, pose, f.name)
        out.append(JointReading(reading, float(r.tilt_deg), views, directions))
    return out


def _at_pose(mv: MultiViewInspector, measured, g_T_obj: np.ndarray, name: str) -> tuple[tuple, tuple]:
    """Per view (its ``Reading`` of the pins, {pin: measuring direction}) with the part at ``g_T_obj``, as
    ``MultiViewInspector`` measures the pins at the joint pose."""
    dx, dy, dth = T.in_hand_params(g_T_obj @ T.invert(mv.views[0].model.g_T_nominal))
    views, directions = [], []
    for v in measured:
        insp = mv.views[v.view]
        at = replace(v.match, dx_mm=dx, dy_mm=dy, dtheta_deg=float(np.degrees(dth)), g_T_obj=g_T_obj)
        signed, relative, deviation = {}, {}, {}
        for p in insp.check_pins(v.image, at):
            if p.observable and p.checked and p.tip_deviation_mm is not None:
                signed[p.index], relative[p.index] = p.scores["signed_mm"], p.scores["relative_mm"]
                deviation[p.index] = p.tip_deviation_mm
        views.append(Reading(name, ResultCode.ACCEPT, float(v.match.score), g_T_obj, signed, relative, deviation))
        directions.append(dict(zip((p.index for p in insp.pins),
                                   deviation_directions(insp.model.camera, insp.model.cam_T_g @ g_T_obj, insp.pins))))
    return tuple(views), tuple(directions)


def _median_tilt(readings: list[JointReading]) -> float:
    tilts = [j.tilt_deg for j in readings if j.reading.found]
    return float(np.median(tilts)) if tilts else 0.0


def _figures(readings: list[JointReading], manifest: dict, allowed: dict) -> dict:
    """``learn.figures`` of the joint readings (per pin the deviation vector's length) as the device decides with
    ``manifest`` (a tilt over its limit rejects), with the reject codes and the tilt."""
    limit = manifest["inspection"]["max_tilt_deg"]
    rs = [replace(j.reading, code=ResultCode.TILTED) if limit is not None and j.tilt_deg > limit
          and j.reading.code in (ResultCode.ACCEPT, ResultCode.PIN_DEFECT) else j.reading for j in readings]
    out = figures(rs, manifest["search"]["min_score"], list(allowed))
    tilts = [j.tilt_deg for j in readings if j.reading.found]
    codes: dict = {}
    for r in rs:
        codes[r.code.name] = codes.get(r.code.name, 0) + 1
    return {**out, "codes": codes, "tilt_median_deg": round(float(np.median(tilts)), 3) if tilts else None,
            "tilt_max_deg": round(float(np.max(tilts)), 3) if tilts else None}
