"""The scaled system test (issue 9): >= 300 components over >= 6 part types through the daemon.

The demo's flow (bundles, a rendered production run with random in-hand offsets, disturbances and
one pin bent across the line of sight on half the parts, the daemon over Modbus TCP, plc-sim,
insertion of the true part after the reported correction) at scale.  Prints the confusion matrix
(truth bent / straight vs device reject / accept), the insertion success rate and the cycle-time
distribution (PLC trigger -> RESULT_VALID).

With ``--views`` the two-view run follows (``insertion_demo.run_demo(views=2)``: the LED with two views,
each bent pin bent along the first camera's line of sight, through the daemon view by view): its
table beside the one-view one, and what the first view alone decides on the same frames.

Usage: python benchmarks/bench_system.py [--components 50] [--out .cache/bench_system] [--views]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from setup_tools.demo.insertion_demo import format_table, format_views_table, run_demo

# two-row parts (header_2x5, dip8) need an oblique inspection pose, which the pose selection (issue 4)
# will choose; in the front view one row hides the other
PARTS = (("led5mm", 0.9), ("header_1x4", 1.2), ("dsub9", 1.1), ("to220", None), ("cap_radial", None), ("to92", None))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--components", type=int, default=50, help="per part (half get a bent pin)")
    ap.add_argument("--out", type=Path, default=Path(".cache/bench_system"))
    ap.add_argument("--views", action="store_true", help="also the two-view run (the LED)")
    args = ap.parse_args()
    report = run_demo(args.out, parts=PARTS, components=args.components, bent=args.components // 2, seed=101,
                      show_progress=False)
    comps = report["components"]
    bent = np.array([bool(c["bent_pins"]) for c in comps])
    rejected = np.array([c["cycle"]["code_name"] != "accept" for c in comps])
    fits = np.array([bool(c["insertion"]["fits"]) for c in comps])
    cycle_ms = np.array([c["cycle"]["trigger_to_valid_ms"] for c in comps])
    print(format_table(report))
    print(f"\n{len(comps)} components over {len(PARTS)} part types")
    print("| truth \\ device | rejected | accepted |")
    print("|---|---|---|")
    print(f"| bent | {int((bent & rejected).sum())} | {int((bent & ~rejected).sum())} |")
    print(f"| straight | {int((~bent & rejected).sum())} | {int((~bent & ~rejected).sum())} |")
    straight = ~bent
    print(f"insertion success (straight parts accepted and every pin in its hole): "
          f"{int((straight & ~rejected & fits).sum())}/{int(straight.sum())}")
    print(f"cycle time ms: p50 {np.percentile(cycle_ms, 50):.0f}, p90 {np.percentile(cycle_ms, 90):.0f}, "
          f"p99 {np.percentile(cycle_ms, 99):.0f}, max {cycle_ms.max():.0f}")
    print(f"timings s: {report['timings_s']}")
    if args.views:
        views = run_demo(args.out, views=2, components=args.components, bent=args.components // 2, seed=101,
                         show_progress=False)
        print()
        print(format_views_table(views))
    (args.out / "summary.json").write_text(json.dumps({"confusion": {"bent_rejected": int((bent & rejected).sum()),
        "bent_accepted": int((bent & ~rejected).sum()), "straight_rejected": int((~bent & rejected).sum()),
        "straight_accepted": int((~bent & ~rejected).sum())}, "cycle_ms_p50": float(np.percentile(cycle_ms, 50)),
        "cycle_ms_p99": float(np.percentile(cycle_ms, 99))}, indent=1))


if __name__ == "__main__":
    main()
