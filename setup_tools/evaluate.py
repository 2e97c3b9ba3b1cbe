"""Run the device's own pipeline on a simulated set and score it against the truth.

Pose error = truth minus estimate of the in-hand offset (mm, deg); pin-tip
error = distance between the tips predicted by the estimated and the true pose
(mm, straight pins); pin decisions against the truth (a pin counts as bent when
its true lateral tip deviation exceeds its allowed deviation).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from service import transforms as T
from service.bundle import Bundle
from service.errors import UserError
from service.pipeline import Inspector
from service.result import ResultCode
from setup_tools.progress import progress


def evaluate_set(bundle: Bundle, set_dir: str | Path, *, show_progress: bool = True) -> dict:
    """Per-frame results and the summary (mean/max errors, found rate, decisions, timings)."""
    set_dir = Path(set_dir)
    truths = sorted(set_dir.glob("frame_*.json"))
    if not truths:
        raise UserError(f"{set_dir}: no frame_*.json truth files (is this a simulated set?)")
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
               "ms": r.timings_ms.get("total", float("nan")), "match_ms": r.timings_ms.get("refine", 0.0)
               + r.timings_ms.get("coarse", 0.0) + r.timings_ms.get("mid", 0.0) + r.timings_ms.get("pyramid", 0.0)}
        true_bent = any(p["tip_deviation_mm"] > pins[p["index"]]["allowed_deviation_mm"] for p in truth["pins"])
        row["truth_reject"] = bool(true_bent)
        row["rejected"] = not r.accept
        if found and r.g_T_obj is not None:
            g_est = np.asarray(r.g_T_obj).reshape(4, 4)
            g_true = np.asarray(truth["g_T_obj"])
            off_est = g_est @ T.invert(inspector.model.g_T_nominal)
            row["dx_err_mm"] = float(s["dx_mm"] - off_est[0, 3])
            row["dy_err_mm"] = float(s["dy_mm"] - off_est[1, 3])
            row["dtheta_err_deg"] = float(s["dtheta_deg"] - np.degrees(np.arctan2(off_est[1, 0], off_est[0, 0])))
            row["pos_err_mm"] = float(np.hypot(row["dx_err_mm"], row["dy_err_mm"]))
            tips = np.array([p["tip_mm"] for p in bundle.manifest["pins"]])
            row["tip_err_mm"] = float(np.max(np.linalg.norm(T.apply(g_est, tips) - T.apply(g_true, tips), axis=1)))
        rows.append(row)
    return {"set": str(set_dir), "bundle": str(bundle.path), "frames": len(rows), "summary": summarise(rows), "frames_detail": rows}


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
    }
