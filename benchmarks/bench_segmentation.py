"""Pin segmentation quality and speed: the shipped ONNX network on the held-out KiCad test split, on the
vendor-like meshes of those models (``setup_tools.segmentation.vendor``), and on the procedural test parts.

Goals (issues 3 and 15): point accuracy >= 99 %, pin precision and recall >= 97 %, exact pin count on >= 97.5 %
of the test models, >= 95 % of their vendor-like meshes and 100 % of the procedural LED, pin headers and D-Sub,
no pin spanning two leads; network + voting + instances <= 1 s per part (median) on the 2-core machine.
Needs the labelled clouds: ``pinspect-setup dataset`` (and ``make kicad-models``) first.
Usage: python benchmarks/bench_segmentation.py [--model FILE] [--runs N] [--output FILE.json]
Prints the metrics as a Markdown table for the README and the model card.

``--placements N`` (issue 28) instead segments every KiCad test model and its vendor-like mesh as it is
and under N random rigid placements (a turn about any axis, an offset up to the part's size, seeded):
exact pin counts (goal >= 99 %, the same as unmoved), and on the KiCad models every pin's axis and width
against the lead solid's own below the cut (goal 0.5 deg, 0.05 mm).  Needs only the test models' cached meshes and
vendor-like meshes (``--libraries`` / ``--per-library`` to run a subset).  SMD models (no lead below the
board: 0 pins by the label rule) count as exact when no pins are found; a run is refused where a build
would refuse its pins (``Segmentation.refusal``: "no through-hole leads", a phantom pin, no pins in the file's frame);
"exact THT" is the rate over the through-hole models alone, "THT refused" the runs refused on them (goal 0).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from setup_tools.segmentation import CACHE_DIR, DEFAULT_MODEL, SPLIT_FILE
from setup_tools.segmentation.dataset import load_split
from setup_tools.segmentation.evaluate import evaluate_split

ROWS = (("kicad_test", "KiCad test split"), ("vendor_test", "vendor-like test meshes"),
        ("procedural", "procedural test parts"),
        ("procedural_led_header_dsub", "procedural LED / headers / D-Sub"))


def table(result: dict) -> str:
    """The Markdown table of the pooled metrics."""
    header = ("| set | models | point acc. | pin precision | pin recall | pin IoU | exact count | pins spanning two leads "
              "| s/part median (max) |")
    lines = [header, "|---|---|---|---|---|---|---|---|---|"]
    for key, title in ROWS:
        m = result[key]
        lines.append(f"| {title} | {m['models']} | {100 * m['point_accuracy']:.2f} % | {100 * m['pin_precision']:.2f} % | "
                     f"{100 * m['pin_recall']:.2f} % | {m['pin_iou']:.3f} | {100 * m['exact_count_rate']:.1f} % | "
                     f"{m['pins_spanning_two_leads']} | "
                     f"{m['seconds_median']:.2f} ({m['seconds_max']:.2f}) |")
    return "\n".join(lines)


def placements(count: int, *, libraries=None, per_library: int | None = None, seed: int = 0) -> dict:
    """Pin counts, axes and widths under ``count`` random placements (see the module docstring)."""
    import numpy as np

    from service.core.errors import UserError
    from setup_tools.segmentation.dataset import kicad_model, split_models
    from setup_tools.segmentation.evaluate import pin_errors, random_placement, truth_pins
    from setup_tools.segmentation.instances import segment_part
    from setup_tools.segmentation.vendor import VendorModel

    rows, seen = [], {}
    for lib, path in split_models(load_split(SPLIT_FILE), "test"):
        if (libraries and lib not in libraries) or seen.setdefault(lib, 0) == per_library:
            continue
        seen[lib] += 1
        model = kicad_model(lib, path, cache_dir=CACHE_DIR)
        vendor_path = CACHE_DIR / "vendor" / lib / f"{path.stem}.npz"
        sets = [("kicad", model.part(), model.pin_count, truth_pins(model))] if model.labelled else []
        if vendor_path.exists():
            vendor = VendorModel.from_npz(vendor_path)
            if vendor.labelled:
                sets.append(("vendor", vendor.part, vendor.pin_count, None))
        for group, part, pin_count, truth in sets:
            size = float(np.max(np.ptp(part.vertices_mm, axis=0)))
            rng = np.random.default_rng([seed, len(rows)])
            for k in range(count + 1):
                a_T_obj = np.eye(4) if k == 0 else random_placement(rng, size)
                try:
                    seg = segment_part(part.transformed(a_T_obj))
                    found, seconds, refused = len(seg.pins), seg.seconds, seg.refusal() or ""
                except UserError as exc:
                    found, seconds, refused, seg = 0, 0.0, str(exc), None
                row = {"group": group, "library": lib, "name": part.name, "placement": k, "found": found,
                       "labelled": pin_count, "seconds": round(seconds, 3), "refused": refused}
                if truth is not None and seg is not None:
                    moved = [(a_T_obj[:3, :3] @ b + a_T_obj[:3, 3], a_T_obj[:3, :3] @ t + a_T_obj[:3, 3], w)
                             for b, t, w in truth]
                    angles, widths = pin_errors(list(seg.pins), moved)
                    row["axis_err_deg_max"] = round(max(angles, default=0.0), 3)
                    row["width_err_mm_max"] = round(max(widths, default=0.0), 4)
                rows.append(row)
                print(f"{group}/{lib}/{part.name} placement {k}: {found}/{pin_count} pins"
                      + (f"  axis {row.get('axis_err_deg_max')} deg  width {row.get('width_err_mm_max')} mm"
                         if truth is not None else "") + (f"  refused: {refused}" if refused else ""), flush=True)
    summary = {}
    for group in ("kicad", "vendor"):
        for moved, title in ((False, "unmoved"), (True, "moved")):
            r = [x for x in rows if x["group"] == group and (x["placement"] > 0) == moved]
            if not r:
                continue
            tht = [x for x in r if x["labelled"] > 0]
            summary[f"{group}_{title}"] = {
                "runs": len(r), "exact": round(float(np.mean([x["found"] == x["labelled"] for x in r])), 4),
                "exact_tht": round(float(np.mean([x["found"] == x["labelled"] for x in tht])), 4) if tht else None,
                "smd_runs": len(r) - len(tht), "smd_refused": sum(bool(x["refused"]) for x in r if x["labelled"] == 0),
                "tht_refused": sum(bool(x["refused"]) for x in tht),
                "axis_err_deg_max": max((x.get("axis_err_deg_max", 0.0) for x in r), default=None),
                "axis_within_0.5deg": round(float(np.mean([x.get("axis_err_deg_max", 0.0) <= 0.5 for x in r])), 4),
                "width_err_mm_max": max((x.get("width_err_mm_max", 0.0) for x in r), default=None),
                "width_within_0.05mm": round(float(np.mean([x.get("width_err_mm_max", 0.0) <= 0.05 for x in r])), 4),
                "seconds_median": round(float(np.median([x["seconds"] for x in r])), 3),
            }
    return {"summary": summary, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default=str(DEFAULT_MODEL))
    parser.add_argument("--runs", type=int, help="point clouds per part (default: by surface area)")
    parser.add_argument("--output", default=str(CACHE_DIR / "evaluation.json"))
    parser.add_argument("--placements", type=int, help="random rigid placements per model (issue 28's test)")
    parser.add_argument("--libraries", nargs="*", help="with --placements: only these libraries")
    parser.add_argument("--per-library", type=int, help="with --placements: at most this many models per library")
    args = parser.parse_args()
    if args.placements is not None:
        result = placements(args.placements, libraries=args.libraries, per_library=args.per_library)
        Path(args.output).write_text(json.dumps(result, indent=1) + "\n")
        print("| set | runs | exact count | exact THT | SMD runs refused | THT runs refused | axes within 0.5 deg (max) "
              "| widths within 0.05 mm (max) | s median |")
        print("|---|---|---|---|---|---|---|---|---|")
        for key, m in result["summary"].items():
            print(f"| {key} | {m['runs']} | {100 * m['exact']:.1f} % | {100 * m['exact_tht']:.1f} % | "
                  f"{m['smd_refused']}/{m['smd_runs']} | {m['tht_refused']} | {100 * m['axis_within_0.5deg']:.1f} % "
                  f"({m['axis_err_deg_max']}) | {100 * m['width_within_0.05mm']:.1f} % ({m['width_err_mm_max']}) | "
                  f"{m['seconds_median']} |")
        return
    result = evaluate_split(load_split(SPLIT_FILE), cache_dir=CACHE_DIR, model=args.model, runs=args.runs)
    Path(args.output).write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    print("\nparts over 1 s: " + ", ".join(f"{title} {result[key]['parts_over_1s']}" for key, title in ROWS))
    for title, key in (("KiCad test split", "by_library"), ("vendor-like meshes", "vendor_by_library")):
        print(f"\nper library ({title}):")
        for lib, m in result[key].items():
            print(f"  {lib:<28} models {m['models']:>2}  acc {m['point_accuracy']:.4f}  P {m['pin_precision']}  "
                  f"R {m['pin_recall']}  exact {m['exact_count_rate']:.2f}")
    misses = [r for r in result["models"] if r["pins_found"] != r["pins_labelled"]]
    print(f"\nmodels with a wrong pin count ({len(misses)}):")
    for r in misses:
        print(f"  {r['group']}/{r['name']}: {r['pins_found']} found, {r['pins_labelled']} labelled")


if __name__ == "__main__":
    main()
