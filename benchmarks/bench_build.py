"""Set-up time per part, stage by stage (the paper's Table II), as an engineer runs it: CAD file -> bundle.

Each part is exported to STEP first, so every build loads CAD and runs the pin network; each build is
its own ``pinspect-setup build ... --json`` process (imports and the ONNX / EGL start-up included in
the process time).  Goal (issue 4): a whole build <= 10 s per part on the 2-core machine.
``--vendor N`` adds the first N vendor-like test meshes (``setup_tools.segmentation.vendor``; cached by
``pinspect-setup dataset``), written as PLY files that state no units and placed at random (issue 28:
the set-up finds their frame and units); a refused build is reported, not timed.  ``--views 2`` times
two-view builds (goal <= 20 s).  For the one-core goal run it as ``taskset -c 0 python benchmarks/bench_build.py``
and read the CPU time next to the wall time: on a shared machine the wall time carries the other jobs.
Usage: python benchmarks/bench_build.py [--parts led5mm header_1x4 dsub9] [--vendor N] [--views 1|2] [--runs 3]
[--out DIR]
Prints the median of the runs per stage next to the paper's figures (laptop i7-10610U), and the load
average, since the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from setup_tools.build.bundle_builder import BUILD_STAGES
from setup_tools.cad.export import export_mesh
from setup_tools.demo.insertion_demo import DEMO_PARTS
from setup_tools.parts import make_part

GOAL_S = 10.0
COLUMNS = (*BUILD_STAGES, "total", "process", "process_cpu")
# the paper's set-up times (s): segmentation, pose check, templates, total
PAPER_S = {
    "led5mm": {"segmentation": 6.1, "pose_selection": 11.6, "templates": 2.9, "total": 20.6},
    "header_1x4": {"segmentation": 6.0, "pose_selection": 29.9, "templates": 7.3, "total": 43.2},
    "dsub9": {"segmentation": 6.4, "pose_selection": 40.3, "templates": 7.6, "total": 54.3},
}


class BuildRefused(Exception):
    """The build exited with a refusal (its one-line message)."""


def build_once(step: Path, out: Path, hole_mm: float | None, views: int = 1) -> dict:
    """One build process; its stage times, the process's wall time and its CPU time (user + sys, s:
    unlike wall time it hardly grows with the other jobs on a shared machine).  BuildRefused if it fails."""
    cmd = [sys.executable, "-m", "setup_tools.cli", "build", str(step), "-o", str(out), "--version", "1", "--json",
           "--views", str(views)]
    if hole_mm is not None:
        cmd += ["--hole-diameter", str(hole_mm)]
    t, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall, after = time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if p.returncode != 0:
        raise BuildRefused(p.stderr.strip())
    report = json.loads(p.stdout)
    return {**report["stages_s"], "process": wall, "process_cpu": cpu, "pose": report["inspection_pose"]}


def table(medians: dict) -> str:
    """Markdown: one row per stage, per part our median and the paper's figure."""
    names = list(medians)
    head = "| stage | " + " | ".join(f"{n} (s) | paper" for n in names) + " |"
    lines = [head, "|---|" + "---|---|" * len(names)]
    for stage in COLUMNS:
        label = {"process": "whole process (imports, start-up)", "process_cpu": "its CPU time (user + sys)"}.get(
            stage, stage.replace("_", " "))
        cells = []
        for n in names:
            paper = PAPER_S.get(n, {}).get(stage)
            cells.append(f"{medians[n][stage]:.2f} | {'-' if paper is None else f'{paper:.1f}'}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--parts", nargs="+", default=[n for n, _ in DEMO_PARTS])
    parser.add_argument("--vendor", type=int, default=0, help="also the first N vendor-like test meshes")
    parser.add_argument("--views", type=int, choices=(1, 2), default=1)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(".cache/bench_build"))
    args = parser.parse_args()
    holes = dict(DEMO_PARTS)
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    runs, medians, refused = {}, {}, {}
    cad = [(name, export_mesh(make_part(name), args.out / f"{name}.step")) for name in args.parts]
    cad += vendor_files(args.vendor, args.out)
    for name, step in cad:
        try:
            runs[name] = [build_once(step, args.out / f"{name}.pinb", holes.get(name), args.views)
                          for _ in range(args.runs)]
        except BuildRefused as exc:
            if name in args.parts:
                raise SystemExit(f"{step}: build failed: {exc}") from None
            refused[name] = str(exc)
            print(f"{name}: refused: {exc}", flush=True)
            continue
        medians[name] = {k: float(np.median([r[k] for r in runs[name]])) for k in COLUMNS}
        print(f"{name}: pose {runs[name][0]['pose']}, total " + ", ".join(f"{r['total']:.2f}" for r in runs[name])
              + " s; process " + ", ".join(f"{r['process']:.2f}" for r in runs[name]) + " s", flush=True)
    load_after = os.getloadavg()
    print(table(medians))
    print(f"median of {args.runs} runs per part; load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
          f"(1 min) on {os.cpu_count()} cores")
    goal = GOAL_S * args.views  # per view: <= 10 s for one, <= 20 s for two
    for name, m in medians.items():
        verdict = "meets" if m["total"] <= goal else "MISSES"
        # on a shared machine the wall time carries the other jobs; the process's CPU time is what one free core needs
        cpu_verdict = "meets" if m["process_cpu"] <= goal else "misses"
        print(f"{name}: whole build {m['total']:.2f} s (process {m['process']:.2f} s, CPU {m['process_cpu']:.2f} s) "
              f"{verdict} the {goal:.0f} s goal (CPU time {cpu_verdict} it)")
    (args.out / "bench_build.json").write_text(json.dumps(
        {"runs": runs, "medians": medians, "refused": refused, "loadavg_before": load_before, "loadavg_after": load_after},
        indent=1) + "\n")


def vendor_files(count: int, out: Path) -> list:
    """[(name, PLY path)] of ``count`` labelled vendor-like test meshes, the first of each library in turn, each
    turned and moved at random (seeded) and written without units."""
    from setup_tools.segmentation import CACHE_DIR
    from setup_tools.segmentation.evaluate import random_placement
    from setup_tools.segmentation.vendor import VendorModel

    files = []
    rng = np.random.default_rng(0)
    libraries = [sorted(d.glob("*.npz")) for d in sorted((CACHE_DIR / "vendor").iterdir())] if count else []
    for path in (p for row in zip(*libraries) for p in row):  # one model of each library, then the next
        if len(files) == count:
            break
        model = VendorModel.from_npz(path)
        if model.labelled and model.pin_count:
            size = float(np.max(np.ptp(model.part.vertices_mm, axis=0)))
            files.append((model.name, export_mesh(model.part.transformed(random_placement(rng, size)),
                                                  out / f"{model.name}.ply")))
    return files


if __name__ == "__main__":
    main()
