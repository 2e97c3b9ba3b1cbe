"""`make demo`: what the project can do today, run for real on the simulated cell.

Renders a production-like run for the three parts of the paper (LED, 1x4 pin
header, DE-9): per part 10 components, 5 with a bent pin, random in-hand
offsets, sensor noise, blur and exposure changes; writes each set with its
truth files and a contact sheet, and prints a summary table.  (Matching, pin
checks and the daemon join this flow as their issues land.)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from setup_tools.cell import default_cell
from setup_tools.contact_sheet import write_contact_sheet
from setup_tools.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sensor import DisturbanceRange
from setup_tools.simulate import BendRange, SimulationSpec, simulate_set

DEMO_PARTS = ("led5mm", "header_1x4", "dsub9")


def run_demo(out: Path, *, frames: int = 10, seed: int = 7) -> list[dict]:
    cell = default_cell()
    rows = []
    for k, name in enumerate(DEMO_PARTS):
        part = make_part(name)
        grasp = default_grasp(part, cell.gripper)
        spec = SimulationSpec(
            frames=frames,
            seed=seed + k,
            bends=BendRange(fraction=0.5, pins=1, angle_deg=(3.0, 12.0)),
            disturbances=DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3, vignetting=0.2),
        )
        summary = simulate_set(part, cell, grasp, spec, out / name, overwrite=True)
        sheet = write_contact_sheet(out / name, out / name / "contact_sheet.png", max_frames=frames)
        truths = [json.loads(p.read_text()) for p in sorted((out / name).glob("frame_*.json"))]
        deviations = [p["tip_deviation_mm"] for t in truths for p in t["pins"] if p["bent"]]
        rows.append(
            {
                "part": name,
                "frames": summary["frames"],
                "bent_parts": sum(t["any_bent"] for t in truths),
                "tip_deviation_mm": (min(deviations), max(deviations)) if deviations else (0.0, 0.0),
                "frames_per_s": summary["frames_per_s"],
                "contact_sheet": str(sheet),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pinspect-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(".cache/demo"))
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    rows = run_demo(args.out, frames=args.frames)
    print(f"{'part':<12} {'frames':>6} {'bent':>5} {'tip deviation (mm)':>20} {'frames/s':>9}  contact sheet")
    for r in rows:
        lo, hi = r["tip_deviation_mm"]
        print(f"{r['part']:<12} {r['frames']:>6} {r['bent_parts']:>5} {lo:>9.2f} .. {hi:<7.2f} {r['frames_per_s']:>9.1f}  {r['contact_sheet']}")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; sets with truth files under {args.out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
