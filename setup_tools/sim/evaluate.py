"""Run the device's own pipeline on a simulated set and score it against the truth.

Pose error = truth minus estimate of the in-hand offset (mm, deg); pin-tip
error = distance between the tips predicted by the estimated and the true pose
(mm, straight pins); pin decisions against the truth (a pin counts as bent when
its true lateral tip deviation exceeds its allowed deviation).

Per pin method (the metric and the paper's four scores): the part's worst pin
against the truth.  A part is *bent* when a pin's tip deviation seen across the
line of sight (``in_view_mm``) exceeds its allowed deviation, *straight* when no
pin is bent at all; bends within the limit or hidden along the line of sight
are neither (reported apart).  Per method: the separation margin (the worst
straight part's score minus the best bent part's, so > 0 separates), ROC AUC
(Mann-Whitney), and the error rates at the bundle's cut-offs.  The metric's
score is the worst measured deviation over the pin's accept limit (limit minus
guard band): > 1 rejects, the same rule for every part; the paper's scores are
turned so that higher means straighter for all five.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from service.bundle.archive import Bundle
from service.bundle.contract import view_names
from service.core import transforms as T
from service.core.errors import UserError
from service.vision import kernels
from service.vision.pins.scores import METHODS
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.progress import progress

PIN_METHODS = ("metric",) + METHODS


def evaluate_set(bundle: Bundle, set_dir: str | Path, *, show_progress: bool = True) -> dict:
    """Per-frame results and the summary (mean/max errors, found rate, decisions, timings)."""
    set_dir = Path(set_dir)
    truths = sorted(set_dir.glob("frame_*.json"))
    if not truths:
        raise UserError(f"{set_dir}: no frame_*.json truth files (is this a simulated set?)")
    _check_same_part(bundle, set_dir)
    kernels.start_warm_up()  # the matcher's compiled kernels for the frames after the first few
    inspector = Inspector(bundle)
    pins = {p["index"]: p for p in bundle.manifest["pins"]}
    rows = []
    for tf in progress(truths, desc="evaluate", enabled=show_progress):
        truth = json.loads(tf.read_text())
        image = cv2.imread(str(set_dir / truth["image"]), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise UserError(f"{set_dir / truth['image']}: cannot read the frame")
        r = inspector.inspect(image)
        s = truth["in_hand"]
        found = r.code not in (ResultCode.PART_NOT_FOUND, ResultCode.POSE_OUT_OF_RANGE)
        row = {"index": truth["index"], "code": r.code.name.lower(), "found": found, "score": r.match_score,
               "ms": r.timings_ms.get("total", float("nan")), "pins_ms": r.timings_ms.get("pins"),
               # the pose's share of the cycle: the search, a second opinion, the final whole-pin fit
               "match_ms": sum(r.timings_ms.get(k, 0.0) for k in ("match", "second_opinion", "polish")),
               # the whole-pin search ran: the first found nothing, scored low, or the pins doubted it
               "second_search": "match_second_search" in r.timings_ms or "second_opinion" in r.timings_ms}
        true_bent = any(p["tip_deviation_mm"] > pins[p["index"]]["allowed_deviation_mm"] for p in truth["pins"])
        row["truth_reject"] = bool(true_bent)
        row["rejected"] = not r.accept
        if found:
            row["pins"] = pin_rows(bundle.manifest, truth, r)
        if found and r.g_T_obj is not None:
            g_est = np.asarray(r.g_T_obj).reshape(4, 4)
            g_true = np.asarray(truth["g_T_obj"])
            dx, dy, dtheta = inspector.model.pose_of(g_est)
            row["dx_err_mm"] = float(s["dx_mm"] - dx)
            row["dy_err_mm"] = float(s["dy_mm"] - dy)
            row["dtheta_err_deg"] = float(s["dtheta_deg"] - np.degrees(dtheta))
            row["pos_err_mm"] = float(np.hypot(row["dx_err_mm"], row["dy_err_mm"]))
            tips = np.array([p["tip_mm"] for p in bundle.manifest["pins"]])
            row["tip_err_mm"] = float(np.max(np.linalg.norm(T.apply(g_est, tips) - T.apply(g_true, tips), axis=1)))
        rows.append(row)
    return {"set": str(set_dir), "bundle": str(bundle.path), "frames": len(rows), "summary": summarise(rows), "frames_detail": rows}


def pin_rows(manifest: dict, truth: dict, result) -> list[dict]:
    """Per pin: the truth (tip deviation; its part seen across the pin in the image, ``in_view_mm``; the angle
    between the bend and the line of sight, deg, 0 = straight along it) beside what the device measured and scored."""
    cam_T_obj = np.asarray(truth["cam_T_g"]) @ np.asarray(truth["g_T_obj"])
    inspection = manifest["inspection"]  # a manifest the contract validated: every key is there
    verdicts = {v.index: v for v in result.pins}
    out = []
    for model, t in zip(manifest["pins"], truth["pins"]):
        base, tip = np.asarray(model["base_mm"]), np.asarray(model["tip_mm"])
        axis = (tip - base) / np.linalg.norm(tip - base)
        shift = np.asarray(t["tip_displacement_mm"], dtype=np.float64)
        lateral = shift - (shift @ axis) * axis
        # in the plane across the pin: n is seen sideways in the image, m is the line of sight's part there
        sight = cam_T_obj[:3, :3].T @ T.apply(cam_T_obj, tip[None])[0]
        n = np.cross(axis, sight)
        n /= np.linalg.norm(n)
        across, along = abs(float(lateral @ n)), abs(float(lateral @ np.cross(axis, n)))
        v = verdicts[model["index"]]
        accept = model["allowed_deviation_mm"] - inspection["guard_band_mm"]
        scores = {"metric": (v.tip_deviation_mm or 0.0) / max(accept, 1e-9) if v.observable else None}
        rejects = {"metric": not v.ok}
        for m in METHODS:
            value = v.scores.get(m)
            scores[m] = None if value is None else float(value)
            cut = None if inspection["cutoffs"] is None else inspection["cutoffs"][m]["cutoff"]
            rejects[m] = None if cut is None else (value is None or value < cut)
        out.append({
            "index": model["index"],
            "tip_deviation_mm": float(t["tip_deviation_mm"]),
            "in_view_mm": across,
            "sight_angle_deg": float(np.degrees(np.arctan2(across, along))) if across + along > 1e-9 else None,
            "allowed_mm": float(model["allowed_deviation_mm"]),
            "inspected": bool(model["inspect"]),
            "observable": bool(v.observable),
            "ok": bool(v.ok),
            "scores": scores,
            "rejects": rejects,
        })
    return out


def part_class(pins: list[dict]) -> str:
    """'bent' (a pin over its limit across the line of sight), 'straight' (no bend), or 'other'."""
    if any(p["in_view_mm"] > p["allowed_mm"] for p in pins if p["inspected"]):
        return "bent"
    return "straight" if all(p["tip_deviation_mm"] == 0 for p in pins) else "other"


def part_score(pins: list[dict], method: str) -> float:
    """The part's worst pin, turned so that higher is straighter for every method (a pin that could not
    be measured or has no visible model points counts as the worst possible)."""
    if method == "metric":
        return min(-np.inf if p["scores"][method] is None else -p["scores"][method] for p in pins if p["inspected"])
    return min(0.0 if p["scores"][method] is None else p["scores"][method] for p in pins if p["inspected"])


def roc_auc(straight, bent) -> float:
    """P(a straight part scores higher than a bent one), ties half (Mann-Whitney U / (n m))."""
    s, b = np.asarray(straight, dtype=np.float64), np.asarray(bent, dtype=np.float64)
    if not len(s) or not len(b):
        return float("nan")
    order = np.concatenate([s, b])
    ranks = np.empty(len(order))
    sorter = np.argsort(order, kind="mergesort")
    ranks[sorter] = np.arange(1, len(order) + 1)
    for v in np.unique(order):  # average ranks of ties
        tie = order == v
        ranks[tie] = ranks[tie].mean()
    return float((ranks[: len(s)].sum() - len(s) * (len(s) + 1) / 2) / (len(s) * len(b)))


def method_summary(rows: list[dict]) -> dict:
    """Per pin method over found frames: margin, AUC, error rates at the bundle's cut-offs; with counts."""
    parts = [(part_class(r["pins"]), r["pins"]) for r in rows if r.get("pins")]
    out = {"parts": {k: sum(c == k for c, _ in parts) for k in ("straight", "bent", "other")}}
    for m in PIN_METHODS:
        straight = [part_score(p, m) for c, p in parts if c == "straight"]
        bent = [part_score(p, m) for c, p in parts if c == "bent"]
        rejected = {c: [any(x["rejects"][m] for x in p if x["inspected"] and x["rejects"][m] is not None)
                        for k, p in parts if k == c] for c in ("straight", "bent")}
        margin = float(min(straight) - max(bent)) if straight and bent else None
        out[m] = {
            "margin": margin if margin is not None and np.isfinite(margin) else None,
            "auc": None if not (straight and bent) else roc_auc(straight, bent),
            "false_reject_rate": float(np.mean(rejected["straight"])) if straight else None,
            "miss_rate": float(np.mean(~np.asarray(rejected["bent"]))) if bent else None,
            "false_rejects": int(np.sum(rejected["straight"])),
            "misses": int(len(bent) - np.sum(rejected["bent"])),
        }
    return out


def summarise(rows: list[dict]) -> dict:
    found = [r for r in rows if r["found"]]
    pos = np.array([r["pos_err_mm"] for r in found]) if found else np.array([np.nan])
    ang = np.array([abs(r["dtheta_err_deg"]) for r in found]) if found else np.array([np.nan])
    tip = np.array([r["tip_err_mm"] for r in found]) if found else np.array([np.nan])
    ms = np.array([r["ms"] for r in rows])
    match_ms = np.array([r["match_ms"] for r in rows])
    within = sum(1 for r in found if r["pos_err_mm"] <= 0.2)
    tp = sum(r["rejected"] and r["truth_reject"] for r in rows)
    tn = sum(not r["rejected"] and not r["truth_reject"] for r in rows)
    return {
        "found_rate": len(found) / len(rows),
        "found_within_0.2mm_rate": within / len(rows),
        "pos_err_mean_mm": float(np.mean(pos)),
        "pos_err_max_mm": float(np.max(pos)),
        "angle_err_max_deg": float(np.max(ang)),
        "tip_err_max_mm": float(np.max(tip)),
        "decisions_correct": int(tp + tn),
        "false_accepts": int(sum(not r["rejected"] and r["truth_reject"] for r in rows)),
        "false_rejects": int(sum(r["rejected"] and not r["truth_reject"] for r in rows)),
        "match_ms_p50": float(np.percentile(match_ms, 50)),
        "match_ms_p99": float(np.percentile(match_ms, 99)),
        "cycle_ms_p50": float(np.percentile(ms, 50)),
        "not_found": int(len(rows) - len(found)),
        "second_search_rate": float(np.mean([r["second_search"] for r in rows])),
        "pin_methods": method_summary(rows),
    }


def _check_same_part(bundle: Bundle, set_dir: Path, *, tol_mm: float = 1e-3) -> None:
    """UserError where the set was rendered with another grasp, other pins or from other poses than ``bundle`` holds: its
    pose errors and decisions would measure the difference, not the bundle."""
    try:
        rendered = json.loads((set_dir / "set.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{set_dir}: no readable set.json (render the set with 'pinspect-setup simulate')") from None
    hint = f"render the set with 'pinspect-setup simulate PART --bundle {bundle.path}'"
    offset = np.asarray(rendered["grasp"]["g_T_obj"]) - np.asarray(bundle.manifest["grasp"]["g_T_obj"])
    if np.abs(offset[:3, 3]).max() > tol_mm or np.abs(offset[:3, :3]).max() > 1e-6:
        raise UserError(f"{set_dir}: rendered with another grasp than {bundle.path} "
                        f"({np.linalg.norm(offset[:3, 3]):.3f} mm off); {hint}")
    seen_from = [v["name"] for v in rendered.get("views") or [{"name": rendered.get("inspection_pose")}]]
    if seen_from != view_names(bundle.manifest):
        raise UserError(f"{set_dir}: rendered from pose {', '.join(map(str, seen_from))}, but {bundle.path} inspects from "
                        f"{', '.join(view_names(bundle.manifest))}; {hint}")
    mine = [(p["base_mm"], p["tip_mm"]) for p in bundle.manifest["pins"]]
    theirs = [(p["base_mm"], p["tip_mm"]) for p in rendered.get("pins", [])]
    if len(mine) != len(theirs) or np.abs(np.asarray(mine) - np.asarray(theirs)).max(initial=0.0) > tol_mm:
        raise UserError(f"{set_dir}: rendered with other pins ({len(theirs)}) than {bundle.path} ({len(mine)}); {hint}")
