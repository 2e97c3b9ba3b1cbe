"""Pose accuracy and speed of the device matcher on simulated sets (issue 5), next to the paper.

Per part: (a) the paper's protocol (calibration pose + 12 known offsets), (b) random frames
clean, (c) random frames with noise sigma 3, blur sigma 1 px, exposure +-30 %, (d) the same with
a tilt of up to 1 deg out of the grasp plane (a violation of the model, reported, not hidden),
and 'not found' checks: frames of an empty gripper and of a different part.
Errors: truth minus estimate of the in-hand offset; pin-tip error from the two poses.

``--sweep`` instead runs each part over the real-cell grid (issue 14): the front view with the
set-up's look, randomised looks and the held-out shading; every default candidate pose; random
camera views within +-30 deg azimuth / +-20 deg elevation; lens distortion k1 = +-0.15 — each with
its own bundle built with the default look and test frames with randomised appearance, noise, blur
and exposure; last, the front view with random materials and background under the cell's own
lights (a cell whose lights its cell file describes).  A pose the build would refuse (a pin a
finger can cover, a pin it would measure poorly) is built anyway (``--allow-occluded --allow-poor-pins``) so that its pose is measured; the
row names the pins the build would have refused.

Usage: python benchmarks/bench_matching.py [--frames 200] [--parts led5mm header_1x4 dsub9 to220 cap_radial to92] [--reuse]
       python benchmarks/bench_matching.py --sweep [--frames 40] [--views 4] [--parts ...] [--only TEXT]
Writes .cache/bench_matching/results.json and prints a Markdown table.  ``--reuse`` keeps the bundles
and sets an earlier run left (same part, same seeds) and re-measures only the code that reads them.  ``--speed RUNS`` afterwards
re-times only the pose (search, second opinion, whole-pin refit) on the noisy sets, RUNS times.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
import tracemalloc
from pathlib import Path

import numpy as np
from baseline import REPO, commit_of, pair_ratio, run_inspector, worktree

from service.bundle.archive import read_bundle
from service.core.config_schema import validate
from service.core.errors import UserError
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.cell.description import CELL_SCHEMA, DEFAULT_VIEWS, cell_from_dict, default_cell
from setup_tools.cell.grasp import default_grasp, finger_mesh
from setup_tools.parts import make_part
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.evaluate import evaluate_set
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import DisturbanceRange, Sensor
from setup_tools.sim.simulate import SimulationSpec, simulate_set

NOISY = DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3)
HOLES = {"led5mm": 0.9, "header_1x4": 1.2, "dsub9": 1.1}  # the paper's holes; others: pin + 0.4 mm


def loaded_megabytes(bundle) -> float:
    """Memory the device holds for one loaded bundle: the Inspector's allocations (tracemalloc)."""
    tracemalloc.start()
    inspector = Inspector(bundle)
    size = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    del inspector
    return size / 1e6


def not_found_rate(bundle, part, other, cell, frames: int, seed: int) -> dict:
    """Share of 'found' answers on frames of an empty gripper and of a different part (both should be 0)."""
    inspector = Inspector(bundle)
    pose = cell.pose(bundle.manifest["inspection_pose"]["name"])
    grasp = default_grasp(part, cell.gripper)
    other_grasp = default_grasp(other, cell.gripper)
    sensor = Sensor(cell.camera.width, cell.camera.height)
    rng = np.random.default_rng(seed)
    found = {"empty": 0, "other": 0}
    scores = {"empty": [], "other": []}
    with Renderer(cell.camera) as r:
        fingers = [RenderItem(finger_mesh(cell.gripper, grasp.gap_mm), pose.cam_T_g)]
        scene = CellScene(cell, other, other_grasp, pose)
        for _ in range(frames):
            d = NOISY.draw(rng)
            for kind in found:
                if kind == "empty":
                    items = fingers
                else:
                    s = InHandState(rng.uniform(-2.5, 2.5), rng.uniform(-2.5, 2.5), rng.uniform(-10, 10))
                    items = scene.items(other, s.g_T_obj(other_grasp))
                image = sensor.expose(r.render(items, lighting=cell.lighting).gray, d, bit_depth=8, rng=rng)
                res = inspector.inspect(image)
                found[kind] += res.code not in (ResultCode.PART_NOT_FOUND, ResultCode.POSE_OUT_OF_RANGE)
                scores[kind].append(res.match_score)
    return {k: {"found": v, "frames": frames, "max_score": float(np.max(scores[k]))} for k, v in found.items()}


def speed(parts: list[str], out: Path, runs: int, baseline: str | None, cpus: list[str], frames: int) -> None:
    """Pose time per frame (search + second opinion + whole-pin refit) on the noisy sets a full run left
    in ``out``, each run a fresh process pinned to ``cpus`` (``benchmarks/run_inspector.py``): p50 / p99
    per run and their median over runs; with ``baseline`` the commit's code from a temporary worktree
    takes turns with this tree's, run by run, on the same frames, and the ratio is taken per pair."""
    results = []
    with contextlib.ExitStack() as stack:
        trees = {"current": REPO}
        if baseline:
            trees["baseline"] = stack.enter_context(worktree(baseline))
        names = {k: commit_of(t) for k, t in trees.items()}
        print(f"pose ms per frame; {', '.join(f'{k} {v}' for k, v in names.items())}; {runs} runs of {frames} frames, "
              "each a fresh process; medians over runs")
        for cpu in cpus:
            print(f"\n`taskset -c {cpu}`\n")
            cols = ["pose p50 / p99 (ms)", "pose CPU p50 / p99 (ms)", "inspection p50 / p99 (ms)", "inspection CPU p50 (ms)",
                    "pins p50 (ms)"]
            head = "| part | " + " | ".join(f"{c} | baseline" if baseline else c for c in cols)
            head += " | speed-up pose p50 / p99 | pose CPU | inspection |" if baseline else " |"
            print(head + "\n" + "|---" * (head.count("|") - 1) + "|")
            for name in parts:
                bundle, set_dir = out / name / f"{name}.pinb", out / name / "noisy"
                per = {k: [] for k in trees}
                for _ in range(runs):
                    for k, tree in trees.items():
                        per[k].append(run_inspector(tree, "time", bundle, set_dir, cpu, "--frames", str(frames),
                                                    "--hide", "scipy"))
                row = {"part": name, "cpus": cpu, **{k: _speed_summary(v) for k, v in per.items()}}
                results.append(row)
                figures = ["{p50:.1f} / {p99:.1f}", "{pose_cpu_p50:.1f} / {pose_cpu_p99:.1f}", "{inspect_p50:.1f} / {inspect_p99:.1f}",
                           "{inspect_cpu_p50:.1f}", "{pins_p50:.1f}"]
                cells = [f.format(**row[k]) for f in figures for k in trees]
                if baseline:
                    c, b = row["current"], row["baseline"]
                    row["speedup"] = {q: pair_ratio(b[f"runs_{q}"], c[f"runs_{q}"]) for q in ("p50", "p99", "pose_cpu", "inspect")}
                    cells += [f"{row['speedup']['p50']:.2f}x / {row['speedup']['p99']:.2f}x", f"{row['speedup']['pose_cpu']:.2f}x",
                              f"{row['speedup']['inspect']:.2f}x"]
                print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
        print("\nstart (fresh process, no scipy as on the device: imports, bundle load, the inspector; then until the "
              "compiled kernels are warm, in the background), memory: loaded inspector per bundle (tracemalloc, a "
              f"second bundle's inspector) and the process' RSS with one bundle loaded (`taskset -c {cpus[0]}` runs)\n")
        head = "| part | " + " | ".join(f"{c} | baseline" if baseline else c
                                        for c in ("start (s)", "kernels warm (s)", "loaded inspector (MB)", "process RSS (MB)")) + " |"
        print(head + "\n" + "|---" * (head.count("|") - 1) + "|")
        for row in results[: len(parts)]:
            cells = [f.format(**row[k]) for f in ("{start_s:.2f}", "{warm_s:.2f}", "{loaded_mb:.1f}", "{rss_loaded_mb:.0f}")
                     for k in trees]
            print(f"| {row['part']} | " + " | ".join(cells) + " |")
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed.json").write_text(json.dumps(results, indent=1))


def _speed_summary(runs: list[dict]) -> dict:
    """Medians over runs of each run's p50 / p99 (pose and whole inspection), start and memory."""
    p50 = [float(np.percentile(r["pose_ms"], 50)) for r in runs]
    p99 = [float(np.percentile(r["pose_ms"], 99)) for r in runs]
    inspect = [float(np.percentile(r["inspect_ms"], 50)) for r in runs]
    pose_cpu = [float(np.percentile(r["pose_cpu_ms"], 50)) for r in runs]
    return {"p50": float(np.median(p50)), "p99": float(np.median(p99)), "runs_p50": p50, "runs_p99": p99,
            "runs_inspect": inspect, "runs_pose_cpu": pose_cpu, "pose_cpu_p50": float(np.median(pose_cpu)),
            "pose_cpu_p99": float(np.median([np.percentile(r["pose_cpu_ms"], 99) for r in runs])),
            "inspect_p50": float(np.median(inspect)),
            "inspect_p99": float(np.median([np.percentile(r["inspect_ms"], 99) for r in runs])),
            "inspect_cpu_p50": float(np.median([np.percentile(r["inspect_cpu_ms"], 50) for r in runs])),
            "pins_p50": float(np.median([np.percentile(r["pins_ms"], 50) for r in runs])),
            "start_s": float(np.median([r["start_s"] for r in runs])),
            "warm_s": float(np.median([r.get("warm_s", 0.0) for r in runs])),
            "loaded_mb": float(np.median([r["loaded_mb"] for r in runs])),
            "rss_loaded_mb": float(np.median([r["rss_loaded_mb"] for r in runs])), "codes": runs[0]["codes"]}


def sweep_conditions(views: int, seed: int) -> list[dict]:
    """(name, cell overrides, forced pose, test look) of every sweep row."""
    rows = [{"name": "front, set-up look", "cell": {}, "pose": "front", "look": None, "shading": "phong"},
            {"name": "front, random look", "cell": {}, "pose": "front", "look": AppearanceRange(), "shading": "phong"},
            {"name": "front, held-out shading", "cell": {}, "pose": "front", "look": AppearanceRange(), "shading": "heldout"}]
    rows += [{"name": f"{name}, random look", "cell": {}, "pose": name, "look": AppearanceRange(), "shading": "phong"}
             for name, _, _ in DEFAULT_VIEWS[1:]]
    rng = np.random.default_rng(seed)
    for _ in range(views):
        az, el = float(rng.uniform(-30, 30)), float(rng.uniform(-20, 20))
        view = {"name": "view", "view": {"azimuth_deg": round(az, 1), "elevation_deg": round(el, 1), "distance_mm": 150.0}}
        rows.append({"name": f"view az {az:+.1f} el {el:+.1f}, random look", "cell": {"inspection_poses": [view]},
                     "pose": "view", "look": AppearanceRange(), "shading": "phong"})
    for k1 in (-0.15, 0.15):
        rows.append({"name": f"front, k1 {k1:+.2f}, random look", "cell": {"camera": {"dist": [k1, 0.0, 0.0, 0.0, 0.0]}},
                     "pose": "front", "look": AppearanceRange(), "shading": "phong"})
    # a commissioned cell whose lights the cell file describes: only materials, background and powers unknown
    rows.append({"name": "front, random materials, the cell's lights", "cell": {}, "pose": "front",
                 "look": AppearanceRange(light_cone_deg=None), "shading": "phong"})
    return rows


def sweep(parts: list[str], out: Path, frames: int, views: int, only: str | None = None) -> None:
    """The real-cell grid per part (see the module docstring); prints one table row per condition
    (``only``: the conditions whose name contains it; each keeps its own seed)."""
    results = []
    print("| part | condition | guard band (mm) | found | mean / max error (mm) | angle max (deg) | second search | false rejects |")
    print("|---|---|---|---|---|---|---|---|")
    for name in parts:
        part = make_part(name)
        for k, c in enumerate(sweep_conditions(views, seed=11)):
            if only and only not in c["name"]:
                continue
            cell = cell_from_dict(validate(CELL_SCHEMA, c["cell"], source="sweep"), source="sweep")
            grasp = default_grasp(part, cell.gripper)
            root = out / "sweep" / name / f"{k:02d}"
            row = {"part": name, "condition": c["name"]}
            try:
                report = build_bundle(part, cell, grasp, root / "b.pinb", pose_name=c["pose"], version=1,
                                      hole_diameter_mm=HOLES.get(name), allow_occluded=True, allow_poor_pins=True)
            except UserError as e:  # not even with the flags (no pin fully visible)
                row["refused"] = str(e)
                print(f"| {name} | {c['name']} | refused: {e} | | | | | |", flush=True)
                results.append(row)
                continue
            row["would_refuse"] = {"occluded_pins": report.uninspected_pins,
                                   "poor_pins": [p.index for p in report.poor_pins]}
            bundle = read_bundle(root / "b.pinb")
            spec = SimulationSpec(frames=frames, seed=100 + k, disturbances=NOISY, pose=c["pose"], appearance=c["look"],
                                  shading=c["shading"])
            simulate_set(part, cell, grasp, spec, root / "set", overwrite=True, show_progress=False)
            s = evaluate_set(bundle, root / "set", show_progress=False)["summary"]
            row.update(guard_band_mm=bundle.manifest["inspection"]["guard_band_mm"], **{key: s[key] for key in (
                "found_rate", "pos_err_mean_mm", "pos_err_max_mm", "angle_err_max_deg", "second_search_rate", "false_rejects")})
            results.append(row)
            flags = ", ".join(f"{kind.split('_')[0]} pins {v}" for kind, v in row["would_refuse"].items() if v)
            print(f"| {name} | {c['name']}{f' ({flags})' if flags else ''} | {row['guard_band_mm']:.4f} | {100 * s['found_rate']:.0f} % | "
                  f"{s['pos_err_mean_mm']:.4f} / {s['pos_err_max_mm']:.4f} | {s['angle_err_max_deg']:.3f} | "
                  f"{100 * s['second_search_rate']:.0f} % | {s['false_rejects']}/{frames} |", flush=True)
    (out / "sweep.json").write_text(json.dumps(results, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--not-found-frames", type=int, default=200)
    ap.add_argument("--parts", nargs="+", default=["led5mm", "header_1x4", "dsub9", "to220", "cap_radial", "to92"])
    ap.add_argument("--out", type=Path, default=Path(".cache/bench_matching"))
    ap.add_argument("--speed", type=int, metavar="RUNS", help="only time the pose on the noisy sets of an earlier run")
    ap.add_argument("--baseline", metavar="REV", help="with --speed: time this commit's code beside the tree's, in turns")
    ap.add_argument("--cpus", nargs="+", default=["0", "0,1"], help="with --speed: taskset -c lists, one table each")
    ap.add_argument("--speed-frames", type=int, default=200, help="with --speed: frames of each noisy set")
    ap.add_argument("--reuse", action="store_true", help="keep the bundles and sets of an earlier run")
    ap.add_argument("--sweep", action="store_true", help="the real-cell grid: poses, views, distortion, looks")
    ap.add_argument("--views", type=int, default=4, help="random camera views in the sweep (default 4)")
    ap.add_argument("--only", metavar="TEXT", help="sweep only the conditions whose name contains TEXT")
    args = ap.parse_args()
    if args.sweep:
        sweep(args.parts, args.out, args.frames, args.views, args.only)
        return
    if args.speed:
        speed(args.parts, args.out, args.speed, args.baseline, args.cpus, args.speed_frames)
        return
    cell = default_cell()
    results = {}
    for name in args.parts:
        part = make_part(name)
        grasp = default_grasp(part, cell.gripper)
        root = args.out / name
        t = time.perf_counter()
        bundle_path = root / f"{name}.pinb"
        reused = args.reuse and bundle_path.exists()
        if not reused:
            build_bundle(part, cell, grasp, bundle_path, hole_diameter_mm=HOLES.get(name))
        bundle = read_bundle(bundle_path)
        pose = bundle.manifest["inspection_pose"]["name"]
        row = {"build_s": None if reused else time.perf_counter() - t, "bundle_mb": bundle.nbytes() / 1e6,
               "loaded_mb": loaded_megabytes(bundle), "pose": pose}
        sets = {
            "paper": SimulationSpec(protocol="paper", pose=pose),
            "clean": SimulationSpec(frames=args.frames, seed=1, pose=pose),
            "noisy": SimulationSpec(frames=args.frames, seed=2, disturbances=NOISY, pose=pose),
            "tilt1deg": SimulationSpec(frames=args.frames, seed=3, disturbances=NOISY, tilt_deg=1.0, pose=pose),
        }
        for kind, spec in sets.items():
            if not (args.reuse and (root / kind).is_dir()):
                simulate_set(part, cell, grasp, spec, root / kind, overwrite=True, show_progress=False)
            row[kind] = evaluate_set(bundle, root / kind, show_progress=False)["summary"]
            s = row[kind]
            print(f"{name} {kind}: mean {s['pos_err_mean_mm']:.4f} max {s['pos_err_max_mm']:.4f} mm, "
                  f"angle max {s['angle_err_max_deg']:.4f} deg, tip max {s['tip_err_max_mm']:.4f} mm, "
                  f"found {100 * s['found_rate']:.1f} %, within 0.2 mm {100 * s['found_within_0.2mm_rate']:.1f} %, "
                  f"match p50 {s['match_ms_p50']:.1f} p99 {s['match_ms_p99']:.1f} ms", flush=True)
        other = make_part("dsub9" if name != "dsub9" else "led5mm")
        row["not_found"] = not_found_rate(bundle, part, other, cell, args.not_found_frames, seed=4)
        print(f"{name} not found: {row['not_found']}", flush=True)
        results[name] = row
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print("\n| part | set | mean / max error (mm) | angle max (deg) | tip max (mm) | found & <= 0.2 mm | match p50 / p99 (ms) |")
    print("|---|---|---|---|---|---|---|")
    for name, row in results.items():
        for kind in ("paper", "clean", "noisy", "tilt1deg"):
            s = row[kind]
            print(f"| {name} | {kind} | {s['pos_err_mean_mm']:.4f} / {s['pos_err_max_mm']:.4f} | {s['angle_err_max_deg']:.3f} | "
                  f"{s['tip_err_max_mm']:.3f} | {100 * s['found_within_0.2mm_rate']:.1f} % | "
                  f"{s['match_ms_p50']:.1f} / {s['match_ms_p99']:.1f} |")
    print("\n| part | pose | build (s) | bundle arrays (MB) | loaded inspector (MB) | empty gripper found | other part found |")
    print("|---|---|---|---|---|---|---|")
    for name, row in results.items():
        nf = row["not_found"]
        build = "reused" if row["build_s"] is None else f"{row['build_s']:.1f}"
        print(f"| {name} | {row['pose']} | {build} | {row['bundle_mb']:.1f} | {row['loaded_mb']:.1f} | "
              f"{nf['empty']['found']}/{nf['empty']['frames']} | "
              f"{nf['other']['found']}/{nf['other']['frames']} |")


if __name__ == "__main__":
    main()
