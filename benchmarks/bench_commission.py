"""Commissioning from the cell's own frames (issue 27): a bundle built from geometry only, before and after.

Per part: a bundle built with the default cell file, which states the geometry (camera, fingers, grasp)
and a guess of the look; then the "real" cell, which the set-up never rendered: the held-out shading
(Oren-Nayar + GGX, ring lights), one random look for the cell (materials, background, lights:
``AppearanceRange``, drawn again while the leads or the body stand out by less than its min_contrast),
the camera turned ``--camera-turn`` degrees about the centre of its view (unknown to the bundle), the
standard disturbances per frame (noise 3, blur 1 px, exposure +-30 %).  Its seeds are the benchmark's
own; the set-up's are untouched.

- commissioning: ``--commission`` frames of straight parts written as a folder and run through
  ``pinspect-setup commission`` (the same function), timed;
- scoring, on other frames of the same cell (other seeds, disjoint): ``--straight`` straight parts
  (false rejects) and ``--bent`` parts with one pin bent over its limit (1.05..2.5 x the allowed
  deviation) at 15..90 deg from the line of sight, each inspected by the bundle before and after
  commissioning: missed bends among those whose part across the line of sight (what one view sees) is
  over the limit, and, for the others, how many were caught all the same; the pose error at the pin
  tips (max over the pins per frame: mean and max over the straight frames), the same for the correction
  once the reference is taught on one frame of a part at the nominal grasp (where the corrected tips go
  against where the taught part's went: what the robot gets, a camera's fixed bias cancelled), and the
  share of pins inspected (observable) on straight parts; on the straight frames, the pose's time (wall,
  this process, p50 / p99: a loaded machine's, for the one-core figures see bench_held_out_speed) and how
  often each fallback ran.

``--views``: the two-view bundle (``build --views 2``: the cell's pair the set-up ranks first, or ``--pose
A,B``), every camera of the real cell turned alike, the commissioning folder ``NAME.png`` + ``NAME.view1.png``,
each part inspected with both views (``MultiViewInspector``); the bends at 0..90 deg from the first view's
line of sight (every direction: each one over the limit counts), rejects as TILTED counted apart, and the
measured tilt of the straight parts (truth 0) as the tilt error.  ``--cell-look``: the real cell keeps the
cell file's materials and lights, only the shading model held out (and the cameras turned).

Usage: python benchmarks/bench_commission.py [--parts led5mm header_1x4 dsub9] [--commission 20]
       [--straight 500] [--bent 200] [--camera-turn 2,-1.5] [--view AZ,EL] [--seed 27] [--views [--pose A,B]] [--cell-look]
Writes .cache/bench_commission/results.json (results_views.json with --views; bundles and commissioning
folders beside it).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_held_out_speed import FALLBACKS, POSE_STAGES

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.core.errors import UserError
from service.vision.multi_view import MultiViewInspector
from service.vision.pipeline import Inspector
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions
from setup_tools.cell.description import InspectionPose, default_cell, view_pose
from setup_tools.cell.grasp import default_grasp
from setup_tools.commission.next_bundle import commission_bundle
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState, turn_camera
from setup_tools.sim.sensor import Sensor
from setup_tools.sim.simulate import SimulationSpec, simulate_set

HOLES = {"led5mm": 0.9, "header_1x4": 1.2, "dsub9": 1.1}
OUT = Path(".cache/bench_commission")
MAX_LOOKS = 20


def real_cell(name: str, cell, part, grasp, turn, seed: int, views: tuple):
    """The real cell: the cell with one random held-out look, drawn again while the simulator's measured
    contrast of a first frame is under min_contrast."""
    looks = AppearanceRange()
    rng = np.random.default_rng([seed, 1])
    for _ in range(MAX_LOOKS):
        real = replace(cell, lighting=looks.draw(rng, replace(cell.lighting, model="heldout")))
        folder = OUT / f"{name}.look"
        spec = SimulationSpec(frames=1, seed=seed, disturbances=STANDARD_DISTURBANCES, shading="heldout",
                              camera_turn_deg=turn, views=views)
        simulate_set(part, real, grasp, spec, folder, overwrite=True, show_progress=False)
        contrast = json.loads((folder / "frame_0000.json").read_text())["contrast"]
        if min(c for c in contrast.values() if c is not None) >= looks.min_contrast:
            return real
    raise UserError(f"{name}: no look with enough contrast in {MAX_LOOKS} draws")


class Scorer:
    """Straight and bent frames of the real cell (every view of one in-hand state), inspected by several bundles."""

    def __init__(self, real, part, grasp, poses, turn, renderer):
        self.scenes = [CellScene(real, part, grasp, turn_camera(p, *turn)) for p in poses]
        self.sensor = Sensor(real.camera.width, real.camera.height)
        self.real, self.part, self.grasp, self.renderer = real, part, grasp, renderer
        self.tips = np.array([p.tip_mm for p in part.pins])

    def frame(self, mesh, rng, state: InHandState | None = None):
        """(every view's image, true g_T_obj) of ``mesh`` at ``state`` (default: a random slip in the cell's range)."""
        r = self.real.in_hand_range
        if state is None:
            state = InHandState(float(rng.uniform(-r.dx_mm, r.dx_mm)), float(rng.uniform(-r.dy_mm, r.dy_mm)),
                                float(rng.uniform(-r.dtheta_deg, r.dtheta_deg)))
        g = state.g_T_obj(self.grasp)
        disturbance, seed = STANDARD_DISTURBANCES.draw(rng), int(rng.integers(2**31 - 1))
        images = []
        for k, scene in enumerate(self.scenes):
            res = self.renderer.render(scene.items(mesh, g), lighting=self.real.lighting)
            images.append(self.sensor.expose(res.gray, disturbance, bit_depth=8, rng=np.random.default_rng(seed if k == 0 else [seed, k]),
                                             content=res.content))
        return images, g


def score(name: str, inspectors: dict, scorer: Scorer, pose, args, limits: dict) -> dict:
    """Each bundle's inspection (``inspectors``: {label: images -> InspectionResult}) of the same straight and
    bent parts."""
    rng = np.random.default_rng([args.seed, 2])  # not the commissioning frames' seed
    out = {k: {"false_rejects": 0, "reject_codes": {}, "tip_err": [], "taught_err": [], "tilt": [], "pins_seen": 0,
               "pins": 0, "missed": 0, "missed_examples": [], "hidden_caught": 0, "pose_ms": [],
               "fallbacks": dict.fromkeys(FALLBACKS, 0)} for k in inspectors}
    visible = 0  # bent parts whose bend over the limit the bundle's views see (one view: across its line of sight)
    part = scorer.part
    # the integrator teaches the reference on one frame of a part at the nominal grasp (pinspect teach --frame):
    # the robot's correction is then taken against what this camera measured there
    images, g_ref = scorer.frame(part, rng, InHandState())
    taught = {k: ins(images).g_T_obj for k, ins in inspectors.items()}
    for _ in range(args.straight):
        images, g = scorer.frame(part, rng)
        truth = T.apply(g, scorer.tips)
        for k, ins in inspectors.items():
            r = ins(images)
            o = out[k]
            o["pose_ms"].append(sum(r.timings_ms.get(stage, 0.0) for stage in POSE_STAGES))
            for f in FALLBACKS:
                o["fallbacks"][f] += f in r.timings_ms
            if not r.accept:
                o["false_rejects"] += 1
                o["reject_codes"][r.code.name] = o["reject_codes"].get(r.code.name, 0) + 1
            if r.g_T_obj is not None:
                measured = np.reshape(r.g_T_obj, (4, 4))
                o["tip_err"].append(float(np.linalg.norm(T.apply(measured, scorer.tips) - truth, axis=1).max()))
                o["tilt"].append(r.tilt_deg)
                if taught[k] is not None:  # where the correction puts the tips against where the taught part's went
                    moved = np.reshape(taught[k], (4, 4)) @ T.invert(measured) @ g
                    o["taught_err"].append(float(np.linalg.norm(T.apply(moved, scorer.tips) - T.apply(g_ref, scorer.tips),
                                                                axis=1).max()))
            o["pins"] += len(part.pins)
            o["pins_seen"] += sum(p.observable for p in r.pins)
    low = 0.0 if args.views else 15.0  # one view: bends within 15 deg of the line of sight are its blind side
    for _ in range(args.bent):
        pin = part.pins[int(rng.integers(len(part.pins)))]
        phi = float(rng.uniform(low, 90))
        across = across_sight_directions(part, scorer.real, pose, scorer.grasp, pin)[int(rng.integers(2))]
        direction = across + float(rng.choice((-1.0, 1.0))) * (90.0 - phi)
        dev = float(rng.uniform(1.05, 2.5)) * limits[pin.index]
        angle = float(np.degrees(np.arcsin(min(dev / pin.length_mm, 0.99))))
        images, _ = scorer.frame(bend_pins(part, [PinBend(pin.index, angle, direction)]).mesh, rng)
        seen = (dev if args.views else dev * np.sin(np.radians(phi))) > limits[pin.index]
        visible += seen
        for k, ins in inspectors.items():
            accepted = ins(images).accept
            if not seen:
                out[k]["hidden_caught"] += not accepted
            elif accepted:
                out[k]["missed"] += 1
                if len(out[k]["missed_examples"]) < 5:
                    out[k]["missed_examples"].append({"pin": pin.index, "deviation_mm": round(dev, 3), "phi_deg": round(phi, 1)})
    table = {}
    for k, o in out.items():
        e = np.array(o["tip_err"]) if o["tip_err"] else np.array([np.nan])
        taught_e = np.array(o["taught_err"]) if o["taught_err"] else np.array([np.nan])
        table[k] = {"false_rejects": f"{o['false_rejects']}/{args.straight}", "reject_codes": o["reject_codes"],
                    "missed_bends": f"{o['missed']}/{visible}", "missed_examples": o["missed_examples"],
                    "caught_under_limit_across_sight": f"{o['hidden_caught']}/{args.bent - visible}",
                    "pose_mean_mm": round(float(np.nanmean(e)), 4), "pose_max_mm": round(float(np.nanmax(e)), 4),
                    "taught_mean_mm": round(float(np.nanmean(taught_e)), 4), "taught_max_mm": round(float(np.nanmax(taught_e)), 4),
                    "pins_inspected_pct": round(100 * o["pins_seen"] / max(o["pins"], 1), 1),
                    "pose_ms_p50": round(float(np.percentile(o["pose_ms"], 50)), 2) if o["pose_ms"] else None,
                    "pose_ms_p99": round(float(np.percentile(o["pose_ms"], 99)), 2) if o["pose_ms"] else None,
                    "fallbacks_pct": {f.removeprefix("match_"): round(100 * n / max(args.straight, 1), 1)
                                      for f, n in o["fallbacks"].items()}}
        line = (f"{name} {k:6s}: false rejects {table[k]['false_rejects']} {o['reject_codes']}, missed bends "
                f"{table[k]['missed_bends']}, pose mean {table[k]['pose_mean_mm']} max {table[k]['pose_max_mm']} mm, "
                f"after a teach {table[k]['taught_mean_mm']} / {table[k]['taught_max_mm']} mm, "
                f"pins inspected {table[k]['pins_inspected_pct']} %; pose {table[k]['pose_ms_p50']} / "
                f"{table[k]['pose_ms_p99']} ms p50 / p99 wall, fallbacks {table[k]['fallbacks_pct']} % of straight frames")
        if args.views and o["tilt"]:  # the straight parts' truth is 0
            t = np.abs(o["tilt"])
            table[k]["tilt_error_deg"] = {"median": round(float(np.median(t)), 3), "p95": round(float(np.percentile(t, 95)), 3),
                                          "max": round(float(t.max()), 3)}
            line += f", tilt error {table[k]['tilt_error_deg']} deg"
        print(line, flush=True)
    return table


def _build(name: str, cell, part, grasp, args):
    """The set-up's bundle (built once, kept beside the results) and its views' pose names."""
    stem = name + (f".view{args.view[0]:+g}{args.view[1]:+g}" if args.view else "")
    path = OUT / (f"{stem}.views2{'.' + args.pose.replace(',', '+') if args.pose else ''}.pinb" if args.views else f"{stem}.pinb")
    if not path.exists():
        build_bundle(part, cell, grasp, path, hole_diameter_mm=HOLES.get(name), version=1, views=2 if args.views else 1,
                     pose_name=args.pose)
    bundle = read_bundle(path)
    m = bundle.manifest
    return path, bundle, [m["inspection_pose"]["name"]] + [v["name"] for v in m["views"] or ()]


def _inspector(bundle):
    """images -> InspectionResult: the device's inspection with every view of ``bundle``."""
    if bundle.manifest["views"]:
        return MultiViewInspector(bundle).inspect
    one = Inspector(bundle)
    return lambda images: one.inspect(images[0])


def bench_part(name: str, args) -> dict:
    cell = default_cell()  # geometry, and a guess of the look the real cell does not share
    if args.view is not None:  # the cell's camera off the closing axis (a pose the set-up knows)
        cell = replace(cell, inspection_poses=(InspectionPose("off_axis", view_pose(*args.view)),))
    part = make_part(name)
    grasp = default_grasp(part, cell.gripper)
    path, before, names = _build(name, cell, part, grasp, args)
    views = tuple(names) if args.views else ()
    turn = tuple(args.camera_turn)
    real = (replace(cell, lighting=replace(cell.lighting, model="heldout")) if args.cell_look
            else real_cell(path.stem, cell, part, grasp, turn, args.seed, views))
    folder = OUT / f"{path.stem}.commission"
    spec = SimulationSpec(frames=args.commission, seed=args.seed, disturbances=STANDARD_DISTURBANCES, shading="heldout",
                          camera_turn_deg=turn, views=views)
    simulate_set(part, real, grasp, spec, folder, overwrite=True, show_progress=False)
    for f in [*folder.glob("frame_*.json"), folder / "set.json"]:  # the integrator's folder holds frames only
        f.unlink()
    out = {"part": name, "views": names, "view_deg": args.view, "look": real.lighting.to_dict(), "camera_turn_deg": list(turn)}
    t = time.perf_counter()
    try:
        report = commission_bundle(path, folder, OUT / f"{path.stem}.commissioned.pinb")
    except UserError as e:
        out["commission"] = {"refused": str(e), "seconds": round(time.perf_counter() - t, 2)}
        print(f"{name}: commissioning refused: {e}", flush=True)
        report = None
    else:
        out["commission"] = {**report, "seconds": round(time.perf_counter() - t, 2)}
        print(f"{name}: commissioned in {out['commission']['seconds']} s on {report['frames_used']}/{report['frames']} frames; "
              + "; ".join(report["changes"]), flush=True)
    inspectors = {"before": _inspector(before)}
    if report is not None:
        inspectors["after"] = _inspector(read_bundle(report["bundle"]))
    limits = {p["index"]: p["allowed_deviation_mm"] for p in before.manifest["pins"]}
    with Renderer(cell.camera) as renderer:
        scorer = Scorer(real, part, grasp, [cell.pose(n) for n in names], turn, renderer)
        out["scores"] = score(name, inspectors, scorer, cell.pose(names[0]), args, limits)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["led5mm", "header_1x4", "dsub9"])
    ap.add_argument("--commission", type=int, default=20, help="commissioning frames (straight parts)")
    ap.add_argument("--straight", type=int, default=500)
    ap.add_argument("--bent", type=int, default=200)
    ap.add_argument("--camera-turn", type=lambda s: [float(x) for x in s.split(",")], default=[2.0, -1.5],
                    metavar="AZ,EL", help="the real camera's turn off its calibrated pose, deg")
    ap.add_argument("--view", type=lambda s: [float(x) for x in s.split(",")], default=None, metavar="AZ,EL",
                    help="build and score at a camera this far off the closing axis (deg; default: the cell's first pose)")
    ap.add_argument("--seed", type=int, default=27)
    ap.add_argument("--views", action="store_true", help="two views: the pair the set-up ranks first (or --pose)")
    ap.add_argument("--pose", metavar="A,B", help="with --views: force this pair of poses")
    ap.add_argument("--cell-look", action="store_true",
                    help="the real cell keeps the cell file's materials and lights (only the shading held out), no random look")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    args.out = args.out or OUT / ("results_views.json" if args.views else "results.json")
    OUT.mkdir(parents=True, exist_ok=True)
    results = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "parts": [bench_part(p, args) for p in args.parts]}
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
