"""Two views per part (issue 16): bends in every direction, false rejects, the tilt, time per view.

Per part: a two-view bundle (``pinspect-setup build --views 2``: the pair the set-up ranks first),
then three sets rendered in memory, every view of the same in-hand state (random slip over the cell's
range, the standard disturbances: noise sigma 3, blur sigma 1 px, exposure +-30 %), each part
inspected by the device's one-view pipeline on the first view and by the two-view inspection:

- straight parts: false rejects (the goal: 0 on >= 1,000 with two views);
- one pin bent per part over its limit (tip deviation 1.05..2.5 x the allowed deviation), the bend at
  an angle phi to the first view's line of sight drawn uniformly from 0..90 deg (0: straight towards
  or away from the first camera, its blind direction): caught per 15-deg bin of phi (goal >= 99.5 %
  in every bin with two views);
- tilted parts (tilt out of the grasp plane uniform 0..``--max-tilt``, any axis): the error of the
  measured pose at the pin tips, max and 95th percentile (goal <= 0.03 mm at 2 deg with two views),
  and of the measured tilt;

and the time per view: the one-view cycle (``Inspector.inspect``), the two-view first step
(``measure``: the robot waits for VIEW_DONE) and the final step (``measure`` + ``combine``), medians.

``--random-looks``: every part under a random look (the set-up's bundle built with the cell's own).

``--pose a,b`` forces the pair (as ``pinspect-setup build --views 2 --pose a,b``).

Usage: python benchmarks/bench_views.py [--parts led5mm] [--straight 1000] [--bent 420] [--tilted 100] [--random-looks]
       [--pose A,B]
Writes .cache/bench_views/results.json (and the bundles beside it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.vision.multi_view import MultiViewInspector
from service.vision.pipeline import Inspector
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Sensor

HOLES = {"led5mm": 0.9, "header_1x4": 1.2, "dsub9": 1.1}
BINS = (0, 15, 30, 45, 60, 75, 90)
OUT = Path(".cache/bench_views")


def _bundle(name: str, cell, part, grasp, max_tilt_deg: float, pair: str | None = None):
    tag = f"views2.{pair.replace(',', '+')}" if pair else "views2"
    path = OUT / f"{name}.{tag}.pinb"
    if not path.exists():
        build_bundle(part, cell, grasp, path, views=2, pose_name=pair, hole_diameter_mm=HOLES.get(name),
                     max_tilt_deg=max_tilt_deg, sheet_png=OUT / f"{name}.{tag}.poses.png")
    return read_bundle(path)


class _Views:
    """Renders every view of one in-hand state, as the simulated cell's cameras see it."""

    def __init__(self, cell, part, grasp, names, renderer, looks: AppearanceRange | None = None):
        self.scenes = [CellScene(cell, part, grasp, cell.pose(n)) for n in names]
        self.sensor = Sensor(cell.camera.width, cell.camera.height)
        self.renderer, self.cell, self.grasp, self.looks = renderer, cell, grasp, looks

    def frames(self, mesh, state: InHandState, rng: np.random.Generator) -> list[np.ndarray]:
        d = STANDARD_DISTURBANCES.draw(rng)
        seed = int(rng.integers(0, 2**31 - 1))
        # one look per part, the same in every view (one cell, one light)
        lighting = self.cell.lighting if self.looks is None else self.looks.draw(rng, self.cell.lighting)
        out = []
        for k, scene in enumerate(self.scenes):
            r = self.renderer.render(scene.items(mesh, state.g_T_obj(self.grasp)), lighting=lighting)
            out.append(self.sensor.expose(r.gray, d, bit_depth=8, rng=np.random.default_rng([seed, k]), content=r.content))
        return out


def _state(rng, cell, tilt_max: float = 0.0) -> InHandState:
    r = cell.in_hand_range
    tilt = float(rng.uniform(0, tilt_max)) if tilt_max else 0.0
    return InHandState(float(rng.uniform(-r.dx_mm, r.dx_mm)), float(rng.uniform(-r.dy_mm, r.dy_mm)),
                       float(rng.uniform(-r.dtheta_deg, r.dtheta_deg)), tilt, float(rng.uniform(0, 360)) if tilt else 0.0)


def _run_two(mv: MultiViewInspector, frames):
    t0 = time.perf_counter()
    first = mv.measure(0, frames[0])
    t1 = time.perf_counter()
    rest = [mv.measure(k, f) for k, f in enumerate(frames[1:], start=1)]
    result = mv.combine([first, *rest])
    t2 = time.perf_counter()
    return result, 1000 * (t1 - t0), 1000 * (t2 - t1)


def bench_part(name: str, args) -> dict:
    cell = default_cell()
    part = make_part(name)
    grasp = default_grasp(part, cell.gripper)
    bundle = _bundle(name, cell, part, grasp, args.max_tilt_limit, args.pose)
    m = bundle.manifest
    names = [m["inspection_pose"]["name"]] + [v["name"] for v in m["views"]]
    one, two = Inspector(bundle), MultiViewInspector(bundle)
    rng = np.random.default_rng(args.seed)
    out = {"part": name, "views": names, "vector_guard_band_mm": m["inspection"]["vector_guard_band_mm"],
           "view_guard_bands_mm": [m["inspection"]["guard_band_mm"]] + [v["guard_band_mm"] for v in m["views"]]}
    times = {"one_view_cycle": [], "two_view_first_step": [], "two_view_final_step": []}
    with Renderer(cell.camera) as renderer:
        views = _Views(cell, part, grasp, names, renderer, AppearanceRange() if args.random_looks else None)
        # straight parts
        fr1 = fr2 = 0
        codes2: dict = {}
        t = time.perf_counter()
        for i in range(args.straight):
            frames = views.frames(part, _state(rng, cell), rng)
            t0 = time.perf_counter()
            r1 = one.inspect(frames[0])
            times["one_view_cycle"].append(1000 * (time.perf_counter() - t0))
            r2, a, b = _run_two(two, frames)
            times["two_view_first_step"].append(a)
            times["two_view_final_step"].append(b)
            fr1 += not r1.accept
            fr2 += not r2.accept
            if not r2.accept:
                codes2[r2.code.name] = codes2.get(r2.code.name, 0) + 1
                if args.verbose:
                    print(f"  straight {i}: two views {r2.code.name}: {r2.message}", flush=True)
        out["straight"] = {"parts": args.straight, "false_rejects_one_view": fr1, "false_rejects_two_views": fr2,
                           "two_view_reject_codes": codes2, "seconds": round(time.perf_counter() - t, 1)}
        print(f"{name}: straight {args.straight}: false rejects one view {fr1}, two views {fr2} {codes2}", flush=True)
        # bent parts, the bend at phi to the first view's line of sight
        caught = {b: [0, 0, 0] for b in BINS[:-1]}  # bin: [parts, caught one view, caught two views]
        pose0 = cell.pose(names[0])
        for _ in range(args.bent):
            pin = part.pins[int(rng.integers(len(part.pins)))]
            limit = next(p["allowed_deviation_mm"] for p in m["pins"] if p["index"] == pin.index)
            phi = float(rng.uniform(0, 90))
            across = across_sight_directions(part, cell, pose0, grasp, pin)[int(rng.integers(2))]
            direction = across + float(rng.choice((-1.0, 1.0))) * (90.0 - phi)
            dev = float(rng.uniform(1.05, 2.5)) * limit
            angle = float(np.degrees(np.arcsin(min(dev / pin.length_mm, 0.99))))
            mesh = bend_pins(part, [PinBend(pin.index, angle, direction)]).mesh
            frames = views.frames(mesh, _state(rng, cell), rng)
            r1 = one.inspect(frames[0])
            r2 = _run_two(two, frames)[0]
            b = max(x for x in BINS[:-1] if x <= phi)
            caught[b][0] += 1
            caught[b][1] += not r1.accept
            caught[b][2] += not r2.accept
            if r2.accept and args.verbose:
                print(f"  missed: pin {pin.index} dev {dev:.3f} mm phi {phi:.0f} deg: {[p.tip_deviation_mm for p in r2.pins]}",
                      flush=True)
        out["bent"] = {f"{b}-{b + 15}": {"parts": c[0], "caught_one_view": c[1], "caught_two_views": c[2]}
                       for b, c in caught.items()}
        for b, c in caught.items():
            print(f"{name}: bent phi {b:2d}-{b + 15:2d} deg: {c[0]:4d} parts, caught one view "
                  f"{100 * c[1] / max(c[0], 1):5.1f} %, two views {100 * c[2] / max(c[0], 1):5.1f} %", flush=True)
        # tilted parts: tip error of the measured pose
        two.max_tilt_deg = None  # the pose is what is measured here, not the reject
        tips = np.array([p.tip_mm for p in part.pins])
        e1, e2, et, rejected = [], [], [], {"one_view": {}, "two_views": {}}
        for i in range(args.tilted):
            state = _state(rng, cell, tilt_max=args.max_tilt)
            frames = views.frames(part, state, rng)
            truth = T.apply(state.g_T_obj(grasp), tips)
            r1 = one.inspect(frames[0])
            r2 = _run_two(two, frames)[0]
            for r, errs, key in ((r1, e1, "one_view"), (r2, e2, "two_views")):
                if r.g_T_obj is not None:  # every pose reported, accepted or not (the one view rejects most tilts)
                    errs.append(float(np.max(np.linalg.norm(T.apply(np.reshape(r.g_T_obj, (4, 4)), tips) - truth, axis=1))))
                if not r.accept:
                    rejected[key][r.code.name] = rejected[key].get(r.code.name, 0) + 1
                    if key == "two_views" and args.verbose:
                        print(f"  tilted {i}: two views {r.code.name} at tilt {state.tilt_deg:.2f} deg: {r.message}", flush=True)
            et.append(abs(r2.tilt_deg - state.tilt_deg))
        out["tilted"] = {"parts": args.tilted, "max_tilt_deg": args.max_tilt, "rejected": rejected,
                         "tip_error_mm_one_view": _stats(e1), "tip_error_mm_two_views": _stats(e2),
                         "tilt_error_deg": _stats(et)}
        print(f"{name}: tilted 0..{args.max_tilt} deg ({args.tilted}): tip error one view {out['tilted']['tip_error_mm_one_view']}, "
              f"two views {out['tilted']['tip_error_mm_two_views']}; tilt error {out['tilted']['tilt_error_deg']} deg; "
              f"rejected (straight, tilted parts) {rejected}", flush=True)
    out["time_ms"] = {k: round(float(np.median(v)), 1) for k, v in times.items() if v}
    if out["time_ms"]:
        t = out["time_ms"]
        print(f"{name}: time median: one-view cycle {t['one_view_cycle']} ms, two views: first step "
              f"{t['two_view_first_step']} ms, final step {t['two_view_final_step']} ms "
              f"({t['two_view_final_step'] / t['one_view_cycle']:.2f}x the one-view cycle)", flush=True)
    return out


def _stats(v) -> dict:
    if not v:
        return {}
    a = np.asarray(v)
    return {"mean": round(float(a.mean()), 4), "p95": round(float(np.percentile(a, 95)), 4), "max": round(float(a.max()), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["led5mm"])
    ap.add_argument("--straight", type=int, default=1000)
    ap.add_argument("--bent", type=int, default=420)
    ap.add_argument("--tilted", type=int, default=100)
    ap.add_argument("--max-tilt", type=float, default=2.0, help="tilted set: tilts drawn from 0..this, deg")
    ap.add_argument("--max-tilt-limit", type=float, default=2.5, help="the bundle's max_tilt_deg (reject above)")
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--random-looks", action="store_true",
                    help="render every part with a random look (materials, background, lights; AppearanceRange)")
    ap.add_argument("--pose", metavar="A,B", help="force this pair of poses (default: the pair the set-up ranks first)")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    results = {"args": vars(args), "parts": [bench_part(p, args) for p in args.parts]}
    (OUT / "results.json").write_text(json.dumps(results, indent=1))
    print(f"wrote {OUT / 'results.json'}")


if __name__ == "__main__":
    main()
