"""Pin inspection (issue 6): the metric method and the paper's four scores on straight and bent pins.

Per part type: the bundle (its guard band and cut-offs derived at build), a set of straight parts
and a set with one pin bent per part (random pin, random direction, tip deviation from ~0.3x to
~4x the allowed deviation), all with the standard disturbances (noise sigma 3, blur sigma 1 px,
exposure +-30 %), run through the device pipeline (``setup_tools.sim.evaluate``).  Prints per method
the separation margin, ROC AUC and error rates at the bundle's cut-offs (per part and pooled: a
pooled margin > 0 means one cut-off separates every part), the metric's goals (false rejects,
misses among in-view bends over the limit, the smallest reliably detected bend), detection against
the angle between bend and line of sight (and what a second view turned 90 deg about the pins
would add), the pin-check time on the DE-9, and writes one scatter plot per method like the
paper's Fig. 8.  Frames the matcher does not find are counted apart (issue 5), never as pin verdicts.

With ``--poses NAME ...`` (or ``--poses all``: the default candidate poses) each part is built for
each of those inspection poses instead (issue 14) and one table per part x pose is printed: the
set-up's straight-pin RMS, guard band and accept limit, the straight pins' RMS measured at the
found pose, false rejects, misses among in-view bends over the limit, frames not found; a pose
that does not show every pin against background is listed with the build's reason.

Usage: python benchmarks/bench_pins.py [--straight 90] [--bent 80] [--parts led5mm header_1x4 dsub9 to220 cap_radial to92]
       python benchmarks/bench_pins.py --poses all --straight 30 --bent 30 --parts led5mm header_1x4 dsub9
Writes .cache/bench_pins/{results.json,scatter_*.png} (with --poses: .cache/bench_pins/poses.json).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from service.bundle.archive import read_bundle
from service.core.errors import UserError
from service.vision.pipeline import Inspector
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES
from setup_tools.cell.description import DEFAULT_VIEWS, default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.evaluate import PIN_METHODS, evaluate_set, method_summary, part_class, part_score
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set

HOLES = {"led5mm": 0.9, "header_1x4": 1.2, "dsub9": 1.1}  # the paper's holes; others: pin + 0.4 mm
PAPER = {"led5mm": (0.82, 0.96), "header_1x4": (0.49, 0.82), "dsub9": (0.0, 0.87)}  # gradient check: max bent / min straight
ANGLE_BINS = (0, 15, 30, 45, 60, 75, 90)


def bend_range_deg(manifest: dict) -> tuple[float, float]:
    """Angles whose tip deviation spans ~0.3x the smallest limit on the longest pin to ~4x on the shortest."""
    lengths = [float(np.linalg.norm(np.subtract(p["tip_mm"], p["base_mm"]))) for p in manifest["pins"]]
    limit = min(p["allowed_deviation_mm"] for p in manifest["pins"])
    return (math.degrees(math.asin(0.3 * limit / max(lengths))), math.degrees(math.asin(min(4 * limit / min(lengths), 0.9))))


def bent_pins(rows: list[dict], *, over_limit: bool = True) -> list[dict]:
    """Every bent pin (over its limit in total, unless ``over_limit`` is False) of the found frames, with
    whether its part was rejected (``part_rejected``) and whether it was among the failing pins (``named``)."""
    return [{**p, "part_rejected": any(not q["ok"] for q in r["pins"]), "named": not p["ok"]}
            for r in rows if r.get("pins") for p in r["pins"]
            if p["inspected"] and p["tip_deviation_mm"] > (p["allowed_mm"] if over_limit else 0.0)]


def gross(rows: list[dict], factor: float = 2.0) -> list[dict]:
    """The straight parts and the parts bent over ``factor`` x the limit in view (the paper's kind of bend)."""
    return [r for r in rows if part_class(r["pins"]) == "straight"
            or any(p["in_view_mm"] > factor * p["allowed_mm"] for p in r["pins"] if p["inspected"])]


def pin_check_speed(root: Path, frames: int, repeats: int = 5) -> dict:
    """Median time of the device's pin stage (``Inspector.check_pins``) on the part's frames, each at its found pose."""
    inspector = Inspector(read_bundle(root / f"{root.name}.pinb"))
    times, pipeline = [], []
    for png in sorted((root / "straight").glob("frame_*.png"))[:frames] + sorted((root / "bent").glob("frame_*.png"))[:frames]:
        image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        m = inspector.model.match(image)
        if not m.found:
            continue
        pipeline.append(inspector.inspect(image).timings_ms["pins"])
        for _ in range(repeats):
            t = time.perf_counter()
            inspector.check_pins(image, m)
            times.append(1000 * (time.perf_counter() - t))
    return {"frames": len(pipeline), "repeats": repeats, "median_ms": float(np.median(times)),
            "p99_ms": float(np.percentile(times, 99)), "pipeline_ms": pipeline}


def scatter(path: Path, parts: dict, method: str) -> None:
    """The paper's Fig. 8 for one method: x = part sample, y = the part's worst-pin score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.2), dpi=110)
    x0 = 0
    for name, d in parts.items():
        classes = [part_class(r["pins"]) for r in d["rows"]]
        y = np.array([part_score(r["pins"], method) for r in d["rows"]], dtype=np.float64)
        if method == "metric":
            y = np.clip(-y, 1e-3, 1e3)  # worst deviation / accept limit, unmeasurable pins at the top
        x = x0 + np.arange(len(y))
        for cls, style in (("straight", dict(marker="o", facecolors="none", edgecolors="green", s=16)),
                           ("other", dict(marker=".", color="0.6", s=10)),
                           ("bent", dict(marker="x", color="red", s=18))):
            sel = np.array([c == cls for c in classes], dtype=bool)
            ax.scatter(x[sel], y[sel], label=cls if x0 == 0 else None, linewidths=0.9, **style)
        cut = 1.0 if method == "metric" else d["cutoffs"].get(method, {}).get("cutoff")
        if cut is not None:
            ax.hlines(cut, x[0], x[-1], colors="black", linestyles="dashed", linewidth=0.8)
        ax.text(x0 + len(y) / 2, 1.02, name, transform=ax.get_xaxis_transform(), ha="center", fontsize=8)
        x0 += len(y) + 10
    if method == "metric":
        ax.set_yscale("log")
        ax.set_ylabel("worst tip deviation / (limit - guard band)")
    else:
        ax.set_ylabel(f"{method} score (worst pin)")
    ax.set_xlabel("part sample (straight, then bent sets, per part type)")
    ax.legend(["straight", "bent within limit / along sight", "bent over limit, in view"], loc="lower left", fontsize=7)
    ax.set_title(f"pin check: {method} (dashed: the bundle's cut-off)", fontsize=9, pad=14)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_part(name: str, k: int, cell, root: Path, args, pose: str | None = None) -> dict:
    """Build the part's bundle (for ``pose``, else the pose the build selects), render its straight and bent
    sets at that pose, and run the device pipeline on them."""
    part = make_part(name)
    grasp = default_grasp(part, cell.gripper)
    root.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    report = build_bundle(part, cell, grasp, root / f"{name}.pinb", hole_diameter_mm=HOLES.get(name), pose_name=pose)
    build_s = time.perf_counter() - t
    bundle = read_bundle(report.bundle)
    lo, hi = bend_range_deg(bundle.manifest)
    rows = []
    for kind, spec in (
        ("straight", SimulationSpec(frames=args.straight, seed=args.seed * 100 + 2 * k, disturbances=STANDARD_DISTURBANCES,
                                    pose=report.pose)),
        ("bent", SimulationSpec(frames=args.bent, seed=args.seed * 100 + 2 * k + 1, disturbances=STANDARD_DISTURBANCES,
                                bends=BendRange(fraction=1.0, pins=1, angle_deg=(lo, hi)), pose=report.pose)),
    ):
        simulate_set(part, cell, grasp, spec, root / kind, overwrite=True, show_progress=False)
        rows += evaluate_set(bundle, root / kind, show_progress=False)["frames_detail"]
    found = [r for r in rows if r.get("pins")]
    (root / "frames.json").write_text(json.dumps(rows))
    inspection = bundle.manifest["inspection"]
    accept = inspection["cutoffs"]["metric"]["accept_at_most_mm"]
    print(f"{name} ({report.pose}): build {build_s:.1f} s, guard band {inspection['guard_band_mm']:.4f} mm, "
          f"bends {lo:.2f}..{hi:.2f} deg, not found {len(rows) - len(found)}/{len(rows)}", flush=True)
    return {"rows": found, "not_found": len(rows) - len(found), "frames": len(rows), "build_s": build_s, "pose": report.pose,
            "cutoffs": inspection["cutoffs"], "guard_band_mm": inspection["guard_band_mm"],
            "setup_straight_rms_mm": inspection["setup"]["straight_rms_mm"], "accept_at_most_mm": min(accept.values()),
            "limit_mm": min(p["allowed_deviation_mm"] for p in bundle.manifest["pins"]), "bend_deg": (lo, hi),
            "summary": method_summary(found)}


def straight_rms_mm(rows: list[dict], guard_band_mm: float) -> float:
    """RMS of the deviation the device measured (and judged) on the pins of the straight parts, at the found pose."""
    dev = [p["scores"]["metric"] * (p["allowed_mm"] - guard_band_mm) for r in rows if part_class(r["pins"]) == "straight"
           for p in r["pins"] if p["inspected"] and p["scores"]["metric"] is not None and p["allowed_mm"] > guard_band_mm]
    return float(np.sqrt(np.mean(np.square(dev)))) if dev else float("nan")  # nan: no accept limit left to scale by


def per_pose(args, cell) -> None:
    """The issue-14 table: every part at every asked pose."""
    poses = [v[0] for v in DEFAULT_VIEWS] if args.poses == ["all"] else args.poses
    table = []
    print("| part | pose | set-up straight RMS mm | guard band mm | accept at most mm | straight RMS at found pose mm | "
          "false rejects | misses (in-view bends > limit) | not found |")
    print("|---|---|---|---|---|---|---|---|---|")
    for k, name in enumerate(args.parts):
        for pose in poses:
            try:
                d = run_part(name, k, cell, args.out / "poses" / name / pose, args, pose)
            except UserError as exc:
                table.append({"part": name, "pose": pose, "refused": str(exc)})
                print(f"| {name} | {pose} | build refused: {str(exc).splitlines()[0]} |||||||", flush=True)
                continue
            s = d["summary"]
            row = {"part": name, "pose": pose, "setup_straight_rms_mm": d["setup_straight_rms_mm"], "guard_band_mm": d["guard_band_mm"],
                   "accept_at_most_mm": d["accept_at_most_mm"], "straight_rms_mm": straight_rms_mm(d["rows"], d["guard_band_mm"]),
                   "false_rejects": s["metric"]["false_rejects"], "straight": s["parts"]["straight"],
                   "misses": s["metric"]["misses"], "bent_in_view": s["parts"]["bent"], "not_found": d["not_found"], "frames": d["frames"]}
            table.append(row)
            print(f"| {name} | {pose} | {row['setup_straight_rms_mm']:.4f} | {row['guard_band_mm']:.4f} | {row['accept_at_most_mm']:.3f} | "
                  f"{row['straight_rms_mm']:.4f} | {row['false_rejects']}/{row['straight']} | {row['misses']}/{row['bent_in_view']} | "
                  f"{row['not_found']}/{row['frames']} |", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "poses.json").write_text(json.dumps(table, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--straight", type=int, default=90, help="straight parts per part type")
    ap.add_argument("--bent", type=int, default=80, help="parts with one bent pin per part type")
    ap.add_argument("--parts", nargs="+", default=["led5mm", "header_1x4", "dsub9", "to220", "cap_radial", "to92"])
    ap.add_argument("--poses", nargs="+", help="inspection poses to build each part for ('all': the default candidates); "
                                               "prints the per part x pose table only")
    ap.add_argument("--out", type=Path, default=Path(".cache/bench_pins"))
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--speed-frames", type=int, default=50, help="DE-9 frames of each set for the speed section")
    args = ap.parse_args()
    cell = default_cell()
    if args.poses:
        per_pose(args, cell)
        return
    parts = {name: run_part(name, k, cell, args.out / name, args) for k, name in enumerate(args.parts)}

    every_row = [r for d in parts.values() for r in d["rows"]]
    pooled, pooled_gross = method_summary(every_row), method_summary(gross(every_row))
    print("\n| method | parts | margin (pooled) | ROC AUC (pooled) | false rejects at cut-off | misses at cut-off | "
          "margin per part | margin, bends > 2x limit (pooled) |")
    print("|---|---|---|---|---|---|---|---|")
    for m in PIN_METHODS:
        s = pooled[m]
        per = ", ".join(f"{n} {'n/a' if d['summary'][m]['margin'] is None else format(d['summary'][m]['margin'], '+.3f')}"
                        for n, d in parts.items())
        g = pooled_gross[m]["margin"]
        print(f"| {m} | {pooled['parts']['straight']} straight / {pooled['parts']['bent']} bent | "
              f"{'n/a' if s['margin'] is None else format(s['margin'], '+.3f')} | {s['auc']:.4f} | "
              f"{s['false_rejects']} ({100 * (s['false_reject_rate'] or 0):.1f} %) | {s['misses']} ({100 * (s['miss_rate'] or 0):.1f} %) | "
              f"{per} | {'n/a' if g is None else format(g, '+.3f')} |")

    print("\n| part | limit mm | guard band mm | straight: false rejects | in-view bends > limit: misses | bent pin named | "
          "smallest bend rejected every time (in view, mm) | largest in-view bend accepted (mm) | not found | build s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    goals = {}
    for name, d in parts.items():
        pins = bent_pins(d["rows"], over_limit=False)
        worst_accepted = max((p["in_view_mm"] for p in pins if not p["part_rejected"]), default=0.0)
        reliable = min((p["in_view_mm"] for p in pins if p["part_rejected"] and p["in_view_mm"] > worst_accepted), default=float("nan"))
        over = [p for p in pins if p["in_view_mm"] > p["allowed_mm"]]
        named = sum(p["named"] for p in over)
        s = d["summary"]
        goals[name] = {"false_rejects": s["metric"]["false_rejects"], "straight": s["parts"]["straight"],
                       "misses": s["metric"]["misses"], "bent_in_view": s["parts"]["bent"], "bent_pin_named": named,
                       "smallest_reliable_mm": reliable, "largest_accepted_mm": worst_accepted}
        print(f"| {name} | {d['limit_mm']:.3f} | {d['guard_band_mm']:.4f} | {s['metric']['false_rejects']}/{s['parts']['straight']} | "
              f"{s['metric']['misses']}/{s['parts']['bent']} | {named}/{len(over)} | {reliable:.3f} | {worst_accepted:.3f} | "
              f"{d['not_found']}/{d['frames']} | {d['build_s']:.1f} |")

    # detection against the angle between bend and line of sight (bends over the limit in total)
    every = [(p, d["guard_band_mm"]) for d in parts.values() for p in bent_pins(d["rows"])]
    print("\n| angle bend / line of sight (deg) | bends > limit | detected (one view) | with a second view at 90 deg |")
    print("|---|---|---|---|")
    directions = []
    for lo_deg, hi_deg in zip(ANGLE_BINS[:-1], ANGLE_BINS[1:]):
        sel = [(p, g) for p, g in every if lo_deg <= p["sight_angle_deg"] < hi_deg + (hi_deg == 90)]
        one = sum(p["part_rejected"] for p, _ in sel)
        # a second view turned 90 deg about the pins sees the component along the first line of sight
        two = sum(p["part_rejected"] or math.sqrt(max(p["tip_deviation_mm"] ** 2 - p["in_view_mm"] ** 2, 0.0)) > p["allowed_mm"] - g
                  for p, g in sel)
        directions.append({"bin_deg": [lo_deg, hi_deg], "bends": len(sel), "one_view": one, "two_views": two})
        print(f"| {lo_deg}-{hi_deg} | {len(sel)} | {one} ({100 * one / max(len(sel), 1):.0f} %) "
              f"| {two} ({100 * two / max(len(sel), 1):.0f} %) |")

    print("\nthe paper's gradient check (max bent / min straight): "
          + ", ".join(f"{n} {a:.2f} / {b:.2f}" for n, (a, b) in PAPER.items()))
    for name, d in parts.items():
        if name in PAPER:
            bent = [part_score(r["pins"], "gradient") for r in d["rows"] if part_class(r["pins"]) == "bent"]
            straight = [part_score(r["pins"], "gradient") for r in d["rows"] if part_class(r["pins"]) == "straight"]
            print(f"  ours {name}: {max(bent):.3f} / {min(straight):.3f}")

    speed = pin_check_speed(args.out / "dsub9", args.speed_frames) if "dsub9" in parts else {}
    if speed:
        print(f"\nDE-9 pin check (metric + four scores, all 9 pins, at the found pose): median {speed['median_ms']:.2f} ms, "
              f"p99 {speed['p99_ms']:.2f} ms over {speed['frames']} frames x {speed['repeats']}; "
              f"in the pipeline runs above (stage 'pins'): median {np.median(speed['pipeline_ms']):.2f} ms")

    args.out.mkdir(parents=True, exist_ok=True)
    for m in PIN_METHODS:
        scatter(args.out / f"scatter_{m}.png", parts, m)
    print(f"plots: {', '.join(str(args.out / f'scatter_{m}.png') for m in PIN_METHODS)}")
    results = {"pooled": pooled, "pooled_bends_over_2x_limit": pooled_gross, "goals": goals, "directions": directions, "speed": speed,
               "parts": {n: {k: v for k, v in d.items() if k != "rows"} for n, d in parts.items()}}
    (args.out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
