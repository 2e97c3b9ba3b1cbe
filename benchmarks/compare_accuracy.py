"""Accuracy of this tree against an earlier commit on the same simulated sets, in one run.

For a change that must not move accuracy (issue 19: same errors within 5 %, identical verdicts):
every set is evaluated by both codes (``evaluate_set`` in a fresh process each, the earlier commit
from a temporary git worktree, see ``benchmarks/baseline.py``), and per set the pose errors, the
decisions and how many frames' codes and pin verdicts differ are printed side by side.

Usage: python benchmarks/compare_accuracy.py --baseline REV SET_DIR [SET_DIR ...]
       (each SET_DIR a simulated set whose parent holds the bundle it was made for, as
       bench_matching.py and bench_pins.py leave them: .cache/bench_matching/PART/noisy,
       .cache/bench_pins/PART/straight, ...)
"""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

import numpy as np
from baseline import REPO, commit_of, run_inspector, worktree

FIGURES = (("pos_err_mean_mm", "{:.4f}"), ("pos_err_max_mm", "{:.4f}"), ("angle_err_max_deg", "{:.3f}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, metavar="REV")
    ap.add_argument("--cpus", default="0,1", help="taskset -c list for both codes")
    ap.add_argument("--json", type=Path, help="write every set's two summaries here")
    ap.add_argument("sets", nargs="+", type=Path)
    args = ap.parse_args()
    rows = []
    with contextlib.ExitStack() as stack:
        base = stack.enter_context(worktree(args.baseline))
        print(f"current {commit_of(REPO)} against baseline {commit_of(base)}; change = current / baseline - 1\n")
        print("| set | frames | pos mean (mm) | baseline | change | pos max (mm) | baseline | change | angle max (deg) | baseline | "
              "false rejects / accepts | baseline | codes differ | pin verdicts differ | max metric change |")
        print("|---" * 15 + "|")
        for set_dir in args.sets:
            bundle = next(set_dir.parent.glob("*.pinb"))
            cur, old = (run_inspector(tree, "evaluate", bundle, set_dir, args.cpus) for tree in (REPO, base))
            c, b = cur["summary"], old["summary"]
            codes = sum(x["code"] != y["code"] for x, y in zip(cur["frames"], old["frames"]))
            verdicts = sum(x["pins"] != y["pins"] for x, y in zip(cur["frames"], old["frames"]))
            metric = [abs(p - q) for x, y in zip(cur["frames"], old["frames"]) for p, q in zip(x["metric"], y["metric"])
                      if p is not None and q is not None]
            cells = []
            for key, fmt in FIGURES:
                cells += [fmt.format(c[key]), fmt.format(b[key])]
                if key != "angle_err_max_deg":
                    cells.append(f"{100 * (c[key] / b[key] - 1):+.1f} %" if b[key] else "-")
            cells += [f"{c['false_rejects']} / {c['false_accepts']}", f"{b['false_rejects']} / {b['false_accepts']}",
                      str(codes), str(verdicts), f"{max(metric, default=0.0):.2e}"]
            name = f"{set_dir.parent.name}/{set_dir.name}"
            print(f"| {name} | {len(cur['frames'])} | " + " | ".join(cells) + " |", flush=True)
            rows.append({"set": str(set_dir), "current": c, "baseline": b, "codes_differ": codes, "verdicts_differ": verdicts,
                         "max_metric_change": float(np.max(metric)) if metric else 0.0})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
