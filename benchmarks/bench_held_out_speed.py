"""Speed on a held-out look (issue 30): the pose and the whole inspection on one core, how often each
fallback runs, and the accuracy beside the times, against an earlier commit on the same frames.

Per part: a bundle built with the cell's own look (or ``--bundle PART=PATH``, e.g. the commissioned
bundle), and a set rendered with the ``heldout`` shading (Oren-Nayar + GGX, ring lights: no set-up
step renders with it), random materials, background and lights per frame, and the standard
disturbances (noise sigma 3, blur sigma 1 px, exposure +-30 %).  Each run is a fresh process of this
file's ``worker`` on the tree's code and on the ``--baseline`` commit's (a temporary git worktree,
``benchmarks/baseline.py``), taking turns A B A B, pinned to one core: ``taskset -c CPU`` with
``NUMBA_NUM_THREADS=OMP_NUM_THREADS=OPENBLAS_NUM_THREADS=1`` (OpenCV's threads follow the affinity).
The worker waits for the compiled kernels, decodes the frames beforehand, inspects each once
untimed (one-off costs) and then times ``Inspector.inspect``: the pose (the search, its fallbacks,
the whole-pin refit, the pins' second opinion: ``match`` + ``second_opinion`` + ``polish``) and the
whole inspection (``total``), as the device's own ``timings_ms`` report them.

Fallbacks, counted per frame from the stages present in ``timings_ms``: ``match_second_search``
(the other kind of search after the first), ``second_opinion`` (the whole-pin search the pin check
asks for), ``match_without_one_pin`` (refits without each lead), ``match_second_hypothesis`` (a
second start refined); a stage an older commit does not report reads "-".  The machine is shared:
the wall times carry the neighbours' load, the thread's CPU times (``time.thread_time``; the pose
alone in a second pass: ``prepare`` + ``match`` + ``polish``) do not.  Accuracy: the largest pin-tip error of the pose against
the truth (mm; p50 / max), parts not found, decisions against the truth (a pin over its allowed
deviation: reject).  No plain LINE-2D + least-squares matcher lives in benchmarks/ to compare with.

Usage: python benchmarks/bench_held_out_speed.py [--parts led5mm header_1x4 dsub9] [--frames 100] [--runs 3]
       [--baseline 59deff9] [--cpu 0] [--bundle PART=PATH ...] [--commissioning-cell] [--out .cache/bench_held_out_speed]
       python benchmarks/bench_held_out_speed.py worker BUNDLE SET [--frames N]   (one run: a JSON line)
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

FALLBACKS = ("match_second_search", "second_opinion", "match_without_one_pin", "match_second_hypothesis")
POSE_STAGES = ("match", "second_opinion", "polish")
HOLES = {"led5mm": 0.9, "header_1x4": 1.2, "dsub9": 1.1}  # the paper's holes (as bench_matching)
COMMISSIONING_TURN_DEG, COMMISSIONING_SEED = (2.0, -1.5), 27  # bench_commission's defaults: its real cell
ONE_CORE = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def prepare(name: str, out: Path, frames: int, seed: int, bundle: Path | None, cell_of_commissioning: bool = False) -> tuple[Path, Path]:
    """(bundle, set folder) of a part: built and rendered once, reused while they exist.  ``cell_of_commissioning``:
    the frames of bench_commission's real cell instead (its one held-out look, the camera turned 2 / -1.5 deg,
    the standard disturbances; this bench's seed), the cell a bundle it commissioned was commissioned for."""
    from setup_tools.build.bundle_builder import build_bundle
    from setup_tools.cell.description import default_cell
    from setup_tools.cell.grasp import default_grasp
    from setup_tools.parts import make_part
    from setup_tools.sim.appearance import AppearanceRange
    from setup_tools.sim.sensor import DisturbanceRange
    from setup_tools.sim.simulate import SimulationSpec, simulate_set

    part, cell = make_part(name), default_cell()
    grasp = default_grasp(part, cell.gripper)
    root = out / name
    if bundle is None:
        bundle = root / f"{name}.pinb"
        if not bundle.exists():
            build_bundle(part, cell, grasp, bundle, hole_diameter_mm=HOLES.get(name))
    set_dir = root / f"{'commissioning_cell' if cell_of_commissioning else 'heldout'}_{frames}_{seed}"
    if not (set_dir / "set.json").exists():
        if cell_of_commissioning:
            from bench_commission import real_cell

            from setup_tools.build.pin_models import STANDARD_DISTURBANCES

            cell = real_cell(name, cell, part, grasp, COMMISSIONING_TURN_DEG, COMMISSIONING_SEED, ())
            spec = SimulationSpec(frames=frames, seed=seed, disturbances=STANDARD_DISTURBANCES, shading="heldout",
                                  camera_turn_deg=COMMISSIONING_TURN_DEG)
        else:
            spec = SimulationSpec(frames=frames, seed=seed, disturbances=DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0,
                                  exposure=0.3), appearance=AppearanceRange(), shading="heldout")
        simulate_set(part, cell, grasp, spec, set_dir, overwrite=True, show_progress=False)
    return bundle, set_dir


def worker(bundle_path: str, set_dir: str, frames: int) -> dict:
    """One timed pass over a set on whatever tree's code is first on the path (only what every recent
    commit has: ``read_bundle``, ``Inspector``, ``wait_for_compiled``); per frame the times, the
    fallbacks that ran, the code, the tip error and whether the decision matches the truth."""
    import cv2

    from service.bundle.archive import read_bundle
    from service.vision.kernels import wait_for_compiled
    from service.vision.pipeline import Inspector
    from service.vision.result import ResultCode

    bundle = read_bundle(bundle_path)
    inspector = Inspector(bundle)
    compiled = wait_for_compiled(600)
    truths = [json.loads(p.read_text()) for p in sorted(Path(set_dir).glob("frame_*.json"))[:frames]]
    images = [cv2.imread(str(Path(set_dir) / t["image"]), cv2.IMREAD_UNCHANGED) for t in truths]
    allowed = {p["index"]: p["allowed_deviation_mm"] for p in bundle.manifest["pins"]}
    tips = np.array([p["tip_mm"] for p in bundle.manifest["pins"]], dtype=np.float64)
    for image in images:  # one-off costs (first calls, caches) belong to the start, not to a frame
        inspector.inspect(image)
    rows = []
    for truth, image in zip(truths, images):
        t = time.thread_time()
        r = inspector.inspect(image)
        cpu_ms = 1000 * (time.thread_time() - t)
        found = r.code not in (ResultCode.PART_NOT_FOUND, ResultCode.POSE_OUT_OF_RANGE)
        row = {"pose_ms": sum(r.timings_ms.get(k, 0.0) for k in POSE_STAGES), "inspect_ms": r.timings_ms["total"],
               "inspect_cpu_ms": cpu_ms, "timings": r.timings_ms, "code": r.code.name, "found": found,
               "decision_ok": (not r.accept) == any(p["tip_deviation_mm"] > allowed[p["index"]] for p in truth["pins"])}
        if found:
            g_est, g_true = np.asarray(r.g_T_obj).reshape(4, 4), np.asarray(truth["g_T_obj"])
            est = tips @ g_est[:3, :3].T + g_est[:3, 3]
            true = tips @ g_true[:3, :3].T + g_true[:3, 3]
            row["tip_err_mm"] = float(np.max(np.linalg.norm(est - true, axis=1)))
        rows.append(row)
    model = inspector.model
    for row, image in zip(rows, images):  # the pose alone once more in the thread's CPU time (no second opinion)
        t = time.thread_time()
        frame = model.prepare(image)
        model.polish(frame, model.match(frame))
        row["pose_cpu_ms"] = 1000 * (time.thread_time() - t)
    source = inspect.getsource(sys.modules[Inspector.__module__]) + inspect.getsource(sys.modules[type(model).__module__])
    return {"compiled": compiled, "frames": rows,  # the fallbacks this code would report as stages when they run
            "reports": [k for k in FALLBACKS if f'"{k.removeprefix("match_")}"' in source]}


def summary(runs: list[dict]) -> dict:
    """Medians over runs of each run's p50 / p99; fallback shares and accuracy from the first run (the
    code is deterministic: every run decides alike)."""
    def pct(key, q):
        return float(np.median([np.percentile([f[key] for f in r["frames"]], q) for r in runs]))

    frames = runs[0]["frames"]
    reported = set().union(*(f["timings"] for f in frames))  # every stage that ran
    tip = [f["tip_err_mm"] for f in frames if "tip_err_mm" in f]
    stages = sorted(reported, key=lambda k: -sum(f["timings"].get(k, 0.0) for f in frames))
    return {"pose_p50": pct("pose_ms", 50), "pose_p99": pct("pose_ms", 99), "inspect_p50": pct("inspect_ms", 50),
            "inspect_p99": pct("inspect_ms", 99), "pose_cpu_p50": pct("pose_cpu_ms", 50),
            "pose_cpu_p99": pct("pose_cpu_ms", 99), "inspect_cpu_p50": pct("inspect_cpu_ms", 50),
            "stages": {k: float(np.mean([f["timings"].get(k, 0.0) for f in frames])) for k in stages if k != "total"},
            "runs_pose_p50": [float(np.percentile([f["pose_ms"] for f in r["frames"]], 50)) for r in runs],
            "runs_inspect_p50": [float(np.percentile([f["inspect_ms"] for f in r["frames"]], 50)) for r in runs],
            "runs_pose_cpu_p50": [float(np.percentile([f["pose_cpu_ms"] for f in r["frames"]], 50)) for r in runs],
            "fallbacks": {k: float(np.mean([k in f["timings"] for f in frames])) if k in runs[0]["reports"] else None
                          for k in FALLBACKS},
            "tip_p50": float(np.median(tip)) if tip else float("nan"), "tip_max": float(np.max(tip)) if tip else float("nan"),
            "not_found": sum(not f["found"] for f in frames), "decisions_ok": sum(f["decision_ok"] for f in frames),
            "frames": len(frames), "compiled": all(r["compiled"] for r in runs)}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        ap = argparse.ArgumentParser(prog="bench_held_out_speed.py worker")
        ap.add_argument("worker")
        ap.add_argument("bundle")
        ap.add_argument("set")
        ap.add_argument("--frames", type=int, default=100)
        a = ap.parse_args()
        print(json.dumps(worker(a.bundle, a.set, a.frames)))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["led5mm", "header_1x4", "dsub9"])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=30)
    ap.add_argument("--runs", type=int, default=3, help="fresh processes per code and part, taken in turns")
    ap.add_argument("--baseline", metavar="REV", default="59deff9", help="the earlier commit timed beside the tree ('' none)")
    ap.add_argument("--cpu", default="0", help="the one core (taskset -c)")
    ap.add_argument("--bundle", nargs="*", default=[], metavar="PART=PATH",
                    help="a part's bundle instead of the one built here (e.g. the commissioned bundle)")
    ap.add_argument("--commissioning-cell", action="store_true",
                    help="frames of bench_commission's real cell (for the bundles it commissioned), not random looks")
    ap.add_argument("--prepare-only", action="store_true", help="build the bundles and render the sets, then stop")
    ap.add_argument("--out", type=Path, default=Path(".cache/bench_held_out_speed"))
    args = ap.parse_args()
    given = dict(b.split("=", 1) for b in args.bundle)
    data = {n: prepare(n, args.out, args.frames, args.seed, Path(given[n]) if n in given else None, args.commissioning_cell)
            for n in args.parts}
    if args.prepare_only:
        return
    from baseline import REPO, commit_of, pair_ratio, run_json, worktree

    os.environ.update(ONE_CORE)
    results = []
    with contextlib.ExitStack() as stack:
        trees = {"current": REPO}
        if args.baseline:
            trees["baseline"] = stack.enter_context(worktree(args.baseline))
        names = {k: commit_of(t) for k, t in trees.items()}
        for name, (bundle, set_dir) in data.items():
            per = {k: [] for k in trees}
            for _ in range(args.runs):
                for k, tree in trees.items():
                    per[k].append(run_json(tree, [str(Path(__file__).resolve()), "worker", str(bundle.resolve()),
                                                  str(set_dir.resolve()), "--frames", str(args.frames)], args.cpu))
            row = {"part": name, **{k: summary(v) for k, v in per.items()}}
            if args.baseline:
                row["speedup_pose_p50"] = pair_ratio(row["baseline"]["runs_pose_p50"], row["current"]["runs_pose_p50"])
                row["speedup_inspect_p50"] = pair_ratio(row["baseline"]["runs_inspect_p50"], row["current"]["runs_inspect_p50"])
                row["speedup_pose_cpu_p50"] = pair_ratio(row["baseline"]["runs_pose_cpu_p50"], row["current"]["runs_pose_cpu_p50"])
            results.append(row)
            print(f"{name}: " + json.dumps({k: {q: row[k][q] for q in ("pose_p50", "pose_p99", "inspect_p50")} for k in trees}),
                  file=sys.stderr, flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"commits": names, "rows": results}, indent=1))
    print_tables(results, names, args)


def print_tables(results: list[dict], names: dict, args) -> None:
    codes = list(names)
    print(f"held-out look, {args.frames} frames per part (seed {args.seed}); {', '.join(f'{k} {v}' for k, v in names.items())}; "
          f"`taskset -c {args.cpu}`, numba/OpenMP/BLAS threads 1; {args.runs} fresh processes per code, in turns; "
          "medians over runs\n")
    head = ["pose p50 / p99 (ms)", "pose CPU p50 / p99 (ms)", "inspection p50 / p99 (ms)", "inspection CPU p50 (ms)"]
    speed_ups = ["speed-up pose p50 / CPU p50", "speed-up inspection p50"] if len(codes) > 1 else []
    cols = [f"{h} {c}" for h in head for c in codes] + speed_ups
    print("| part | " + " | ".join(cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for row in results:
        cells = [f"{row[c]['pose_p50']:.1f} / {row[c]['pose_p99']:.1f}" for c in codes]
        cells += [f"{row[c]['pose_cpu_p50']:.1f} / {row[c]['pose_cpu_p99']:.1f}" for c in codes]
        cells += [f"{row[c]['inspect_p50']:.1f} / {row[c]['inspect_p99']:.1f}" for c in codes]
        cells += [f"{row[c]['inspect_cpu_p50']:.1f}" for c in codes]
        if len(codes) > 1:
            cells += [f"{row['speedup_pose_p50']:.2f}x / {row['speedup_pose_cpu_p50']:.2f}x", f"{row['speedup_inspect_p50']:.2f}x"]
        print(f"| {row['part']} | " + " | ".join(cells) + " |")
    print("\nfallbacks (share of frames) and accuracy (tip error: the largest over the pins, mm)\n")
    cols = ["code"] + [k.removeprefix("match_") for k in FALLBACKS] + ["tip err p50 / max", "not found", "decisions right"]
    print("| part | " + " | ".join(cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for row in results:
        for c in codes:
            s = row[c]
            falls = ["-" if s["fallbacks"][k] is None else f"{100 * s['fallbacks'][k]:.0f} %" for k in FALLBACKS]
            print(f"| {row['part']} | {names[c]} | " + " | ".join(falls) + f" | {s['tip_p50']:.3f} / {s['tip_max']:.3f} | "
                  f"{s['not_found']} | {s['decisions_ok']}/{s['frames']} |")
    print("\nwhere the time goes: mean ms per frame of each stage of `timings_ms` (wall; `match` holds the match_ stages, "
          "`pins` the second opinion)\n")
    print("| part | code | stages |\n|---|---|---|")
    for row in results:
        for c in codes:
            print(f"| {row['part']} | {names[c]} | " + ", ".join(f"{k} {v:.1f}" for k, v in row[c]["stages"].items()) + " |")


if __name__ == "__main__":
    main()
