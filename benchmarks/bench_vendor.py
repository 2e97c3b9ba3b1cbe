"""Vendor-like CAD end to end through the command line only, as an integrator runs it: build -> simulate
--bundle (straight and bent, the bundle's own pins and grasp) -> evaluate.

Each mesh is one of the test split's vendor-like re-meshes (``setup_tools.segmentation.vendor``, cached by
``pinspect-setup dataset``), written as PLY without units and placed at random (``bench_build.vendor_files``),
so the set-up has to find its units, frame and pins itself.  Goal (issue 28): 0 false rejects, 0 missed bends
over the limit across the line of sight, pose <= 0.01 mm mean; a build that cannot work refuses in one line
(listed with its reason, not scored).
Usage: python benchmarks/bench_vendor.py [--count 15] [--frames 20] [--out DIR]
Prints one row per mesh and the counts.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench_build import vendor_files


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "setup_tools.cli", *map(str, args)], capture_output=True, text=True)


def end_to_end(mesh: Path, out: Path, frames: int, seed: int) -> dict:
    """One mesh through build, simulate --bundle and evaluate; the figures, or the step's one-line refusal."""
    bundle, frames_dir = out / f"{mesh.stem}.pinb", out / f"{mesh.stem}_set"
    started = time.perf_counter()
    steps = (("build", (mesh, "-o", bundle, "--version", "1", "--json")),
             ("simulate", (mesh, "--bundle", bundle, "--out", frames_dir, "--frames", frames, "--bent-fraction", 0.5,
                           "--seed", seed, "--overwrite", "--json")),
             ("evaluate", (bundle, frames_dir, "--json")))
    for step, args in steps:
        done = cli(step, *args)
        if done.returncode != 0:
            return {"refused": f"{step}: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}"}
    summary = json.loads(done.stdout)["summary"]
    metric = summary["pin_methods"]["metric"]
    return {"found": summary["found_rate"], "pose_mean_mm": summary["pos_err_mean_mm"], "pose_max_mm": summary["pos_err_max_mm"],
            "false_rejects": summary["false_rejects"], "straight": summary["pin_methods"]["parts"]["straight"],
            "bent": summary["pin_methods"]["parts"]["bent"], "missed": metric["misses"],
            "seconds": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=15, help="vendor-like meshes, one library after another")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path(".cache/bench_vendor"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name, mesh in vendor_files(args.count, args.out):
        rows[name] = r = end_to_end(mesh, args.out, args.frames, args.seed)
        print(f"{name}: " + (f"refused ({r['refused']})" if "refused" in r else
                             f"found {100 * r['found']:.0f} %, false rejects {r['false_rejects']}/{r['straight']}, "
                             f"missed {r['missed']}/{r['bent']}, pose mean {r['pose_mean_mm']:.4f} max "
                             f"{r['pose_max_mm']:.4f} mm ({r['seconds']:.0f} s)"), flush=True)
    built = {n: r for n, r in rows.items() if "refused" not in r}
    print("\n| part | found | false rejects | missed bends | pose mean / max (mm) |\n|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | " + (f"refused: {r['refused']} | | | |" if "refused" in r else
                                f"{100 * r['found']:.0f} % | {r['false_rejects']}/{r['straight']} | {r['missed']}/{r['bent']} | "
                                f"{r['pose_mean_mm']:.4f} / {r['pose_max_mm']:.4f} |"))
    print(f"\n{len(built)}/{len(rows)} built; false rejects {sum(r['false_rejects'] for r in built.values())}, "
          f"missed {sum(r['missed'] for r in built.values())}, pose mean <= 0.01 mm on "
          f"{sum(r['pose_mean_mm'] <= 0.01 for r in built.values())}/{len(built)}")
    (args.out / "bench_vendor.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
