"""`make demo`: the paper's complete system test on the simulated cell, through the real daemon and Modbus.

Per part (5 mm LED, 1x4 pin header, DE-9; holes 0.9 / 1.2 / 1.1 mm as in the paper): build the
bundle; render a production run (10 components, 5 with one bent pin, random in-hand offsets, light
noise and blur); replay all of it, in production order, as the camera of the real daemon with Modbus
TCP on 127.0.0.1; drive it with the PLC simulator (recipe load per part, then the handshake per
component); then "insert": the robot moves by the correction it read from the registers, and every
true pin tip is checked against its hole.  A component the device rejects is not inserted.
Writes one picture per component, the device's own overlay (``service.vision.overlay``) with the holes
from the insertion pose on top, and ``index.html`` linking them; exit status 0 only if every decision is
correct.

Then the same flow with two views (``run_demo(views=2)``): bundles built with ``--views 2``, every component
rendered in both views of the same in-hand state, its bent pin bent towards or away from the first
camera (the direction one view cannot see), the daemon driven view by view (VIEW, VIEW_DONE); the
table puts beside each part what the first view alone decides on the same frames.
"""

from __future__ import annotations

import argparse
import asyncio
import html
import json
import math
import os
import shutil
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import yaml

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.core.errors import UserError
from service.daemon.config import load_config
from service.daemon.in_process import running
from service.modbus.plc_sim import run_plc_sim
from service.vision import overlay
from service.vision.pipeline import Inspector
from service.vision.result import InspectionResult
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.progress import progress
from setup_tools.sim.render import Lighting
from setup_tools.sim.sensor import DisturbanceRange
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set, view_image_name

# (part, hole diameter mm), as in the paper
DEMO_PARTS = (("led5mm", 0.9), ("header_1x4", 1.2), ("dsub9", 1.1))
# the two-view run: in the default cell only the LED has a pair of poses that sees every pin whole over the
# slip range (the header's and the DE-9's end leads go behind a finger at a slip corner in every turned view)
VIEWS_DEMO_PARTS = (("led5mm", 0.9),)
# One view sees only the part of a bend across its line of sight.  The camera looks along the
# grasp's z axis, which is obj +y for these parts (printed, computed from the pose), so bends are
# drawn towards obj +x or -x (bend direction 0 or 180 deg): fully visible, as in a production
# check that would be repeated from a second view for the other direction.
BEND_DIRECTIONS_DEG = (0.0, 180.0)
BEND_MAX_DEG = 12.0
BEND_MIN_DEG = 3.0
BEND_MARGIN = 1.5  # the smallest bend moves the tip by 1.5x the hole clearance: it misses the hole
LIGHT = DisturbanceRange(noise_sigma=2.0, blur_sigma_px=0.8, exposure=0.2, vignetting=0.1)
CYCLE_TIMEOUT_S = 10.0
HOLE_FITS, HOLE_COLLIDES = (0, 220, 255), (255, 0, 255)  # BGR: yellow, magenta (the device draws pins green / red)


@dataclass
class Component:
    """One component of the production run: its frame and truth, then what the PLC got and the insertion."""

    part: str
    number: int  # 1-based within its part
    frame: Path
    truth: dict
    cycle: dict | None = None
    insertion: dict | None = None
    overlay: str | None = None

    @property
    def bent(self) -> bool:
        return self.truth["any_bent"]

    @property
    def bent_pin_flagged(self) -> bool:
        """A bent component rejected as a pin defect with its bent pin(s) among the failed ones."""
        bent = {p["index"] for p in self.truth["pins"] if p["bent"]}
        return self.cycle["code_name"] == "pin_defect" and not bent & set(self.cycle["pins_ok"])

    @property
    def correct(self) -> bool:
        """Straight: accepted and every pin in its hole; bent: rejected."""
        if self.bent:
            return not self.cycle["accept"]
        return self.cycle["accept"] and self.insertion["fits"]


def bend_angles(pins: list[dict]) -> tuple[float, float]:
    """Bend angle range (deg) whose smallest bend moves even the shortest pin's tip BEND_MARGIN x its clearance."""
    need = max(BEND_MARGIN * p["allowed_deviation_mm"] / np.linalg.norm(np.subtract(p["tip_mm"], p["base_mm"])) for p in pins)
    lo = max(BEND_MIN_DEG, math.degrees(math.asin(min(need, 1.0))))
    if lo > BEND_MAX_DEG:
        raise UserError(f"pins too short for a bend of <= {BEND_MAX_DEG} deg to miss the hole (needs {lo:.1f} deg)")
    return lo, BEND_MAX_DEG


def line_of_sight_obj(manifest: dict) -> np.ndarray:
    """The camera's viewing direction in the object frame at the nominal grasp."""
    cam_T_obj = np.asarray(manifest["inspection_pose"]["cam_T_g"]) @ np.asarray(manifest["grasp"]["g_T_obj"])
    return cam_T_obj[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def render_run(part, cell, grasp, folder: Path, *, components: int, bent: int, angles, seed: int,
               directions_deg=BEND_DIRECTIONS_DEG, views: tuple = ()) -> list[tuple[Path, dict]]:
    """(frame, truth) in production order: straight and bent sub-sets (bends towards ``directions_deg``, by
    default obj +x / -x), shuffled; ``views``: every frame rendered in each of these poses too."""
    rng = np.random.default_rng(seed)
    directions = np.resize(directions_deg, bent)  # every direction in every run; the order is shuffled below
    subsets = [("straight", components - bent, BendRange(fraction=0.0))]
    subsets += [(f"bent_{d % 360:03.0f}deg", int(np.sum(directions == d)),
                 BendRange(fraction=1.0, pins=1, angle_deg=angles, direction_deg=d)) for d in directions_deg]
    frames = []
    for k, (name, n, bends) in enumerate(subsets):
        if n == 0:
            continue
        spec = SimulationSpec(frames=n, seed=seed * 10 + k, bends=bends, disturbances=LIGHT, views=tuple(views))
        simulate_set(part, cell, grasp, spec, folder / name, overwrite=True)
        frames += [(p.with_suffix(".png"), json.loads(p.read_text())) for p in sorted((folder / name).glob("frame_*.json"))]
    return [frames[i] for i in rng.permutation(len(frames))]


def replay_folder(components: list[Component], folder: Path) -> Path:
    """One replay set in production order (hard links to the rendered frames and their further views,
    truth files alongside)."""
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for i, c in enumerate(components):
        os.link(c.frame, folder / f"frame_{i:04d}.png")
        for k, v in enumerate(c.truth.get("views", [])[1:], start=1):
            os.link(c.frame.parent / v["image"], folder / view_image_name(i, k))
        (folder / f"frame_{i:04d}.json").write_text(json.dumps(c.truth))
    return folder


async def drive_daemon(config: dict, schedule: list[tuple[int, int]]) -> list[dict]:
    """Start the daemon, run plc-sim per (recipe, cycles), stop it; one plc-sim report per recipe."""
    runs = []
    async with running(config) as daemon:
        host, port = daemon.endpoint.tcp_address[:2]
        for recipe, cycles in schedule:
            out = await run_plc_sim(host, port, cycles=cycles, recipe=recipe, timeout_s=CYCLE_TIMEOUT_S)
            if not out["ok"] or not out["recipe_load"]["loaded"]:
                raise UserError(f"plc-sim, recipe {recipe}: {out.get('error') or out['recipe_load']['error_name']}")
            runs.append(out)
    return runs


def correction_in_g(cycle: dict, manifest: dict) -> np.ndarray:
    """The gripper's motion C (grasp frame) from the registers' (dx, dy, dtheta), given in the TCP frame."""
    tcp_T_g = np.asarray(manifest["grasp"].get("tcp_T_g") or np.eye(4), dtype=np.float64)
    c_tcp = T.in_hand_offset(cycle["dx_mm"], cycle["dy_mm"], math.radians(cycle["dtheta_deg"]))
    return T.invert(tcp_T_g) @ c_tcp @ tcp_T_g


def insertion(truth: dict, c_g: np.ndarray, manifest: dict) -> dict:
    """Where every true pin tip lands against its hole once the gripper has moved by C.

    The taught insertion puts a part held at the reference pose (the nominal grasp) with its straight
    pin tips in the hole centres; after the correction the part sits at C @ g_T_obj_true (grasp frame
    of the insertion pose).  The error that decides fit is lateral, across the insertion direction
    (the pins' nominal axis); a pin fits within (hole - pin diameter) / 2.
    """
    g_T_ref = np.asarray(manifest["grasp"]["g_T_obj"])
    g_T_true = np.asarray(truth["g_T_obj"])
    tips_true = {p["index"]: np.asarray(p["tip_obj_mm"]) for p in truth["pins"]}
    pins = []
    for p in manifest["pins"]:
        axis = T.rotate_vectors(g_T_ref, np.subtract(p["tip_mm"], p["base_mm"])[None])[0]
        axis /= np.linalg.norm(axis)
        hole = T.apply(g_T_ref, np.asarray(p["tip_mm"])[None])[0]
        tip = T.apply(c_g @ g_T_true, tips_true[p["index"]][None])[0]
        err = tip - hole
        lateral = float(np.linalg.norm(err - (err @ axis) * axis))
        pins.append({"index": p["index"], "lateral_mm": lateral, "allowed_mm": p["allowed_deviation_mm"],
                     "fits": lateral <= p["allowed_deviation_mm"]})
    return {"fits": all(p["fits"] for p in pins), "pins": pins, "worst_mm": max(p["lateral_mm"] for p in pins)}


def pose_error_mm(truth: dict, g_T_meas: np.ndarray, manifest: dict) -> float:
    """Mean distance of the nominal pin tips placed at the measured and at the true in-hand pose (mm)."""
    tips = np.array([p["tip_mm"] for p in manifest["pins"]])
    return float(np.mean(np.linalg.norm(T.apply(g_T_meas, tips) - T.apply(np.asarray(truth["g_T_obj"]), tips), axis=1)))


def draw_holes(picture: np.ndarray, c: Component, inspector: Inspector, manifest: dict, c_g: np.ndarray) -> np.ndarray:
    """The holes (paper Fig. 9-10) drawn on the device's overlay of ``c`` (``service.vision.overlay``), in place.

    A hole sits, in the gripper's frame at the inspection, at inv(C) @ g_T_obj_ref @ tip: where the pin tip
    must be for the corrected insertion to hit it; yellow where the true tip fits, magenta where it collides.
    """
    model = inspector.model
    u0, v0, u1, v1 = model.window
    s = max(1.0, overlay.WIDTH_PX / max(u1 - u0, 1))  # the device's scale; its text band sits above the window
    top = picture.shape[0] - int(round((v1 - v0) * s))
    cam_T_ref = model.cam_T_g @ T.invert(c_g) @ np.asarray(manifest["grasp"]["g_T_obj"])
    fit = {p["index"]: p["fits"] for p in c.insertion["pins"]}
    for p in manifest["pins"]:
        hole = T.apply(cam_T_ref, np.asarray(p["tip_mm"])[None])
        (u, v), = model.camera.project(hole)
        r_px = p["hole_diameter_mm"] / 2 * model.camera.K[0, 0] / hole[0, 2] * s
        centre = (int(round((u - u0) * s * 16)), int(round(((v - v0) * s + top) * 16)))  # 4 fractional bits
        cv2.circle(picture, centre, int(round(r_px * 16)), HOLE_FITS if fit[p["index"]] else HOLE_COLLIDES,
                   max(1, int(s)), cv2.LINE_AA, shift=4)
    return picture


def write_overlay(c: Component, inspector: Inspector, result: InspectionResult, manifest: dict, c_g: np.ndarray,
                  out_png: Path) -> Path:
    """The device's overlay of the first view's frame with the holes on top, as a PNG."""
    frame = cv2.imread(str(c.frame), cv2.IMREAD_UNCHANGED)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), draw_holes(overlay.draw_overlay(frame, result, inspector), c, inspector, manifest, c_g)):
        raise OSError(f"cannot write {out_png}")
    return out_png


def summarise(part: str, comps: list[Component], pose_errors: list[float]) -> dict:
    """One row of the paper-style table."""
    def worst(bent: bool) -> list[float]:
        return [c.cycle["worst_pin_score"] for c in comps if c.bent == bent]

    cycle_ms = [c.cycle["trigger_to_valid_ms"] for c in comps]
    return {
        "part": part,
        "components": len(comps),
        "bent": sum(c.bent for c in comps),
        "inserted": sum(c.cycle["accept"] for c in comps),
        "rejected": sum(not c.cycle["accept"] for c in comps),
        "correct": sum(c.correct for c in comps),
        "bent_rejected": sum(not c.cycle["accept"] for c in comps if c.bent),
        "bent_pin_flagged": sum(c.bent_pin_flagged for c in comps if c.bent),
        "straight_fit": sum(c.cycle["accept"] and c.insertion["fits"] for c in comps if not c.bent),
        "worst_pin_bent": [min(worst(True)), max(worst(True))] if worst(True) else None,
        "worst_pin_straight": [min(worst(False)), max(worst(False))] if worst(False) else None,
        "pose_error_mm": [statistics.mean(pose_errors), max(pose_errors)],
        "cycle_ms": [statistics.median(cycle_ms), max(cycle_ms)],
    }




def write_index(out: Path, comps: list[Component], table: str) -> Path:
    """A static page: the table, then every component's overlay (thumbnail linking the full picture) with
    what the demo knows beyond the device: the truth and where the pins landed."""
    cells = []
    for c in comps:
        colour = "#2a2" if c.correct else "#d22"
        bent = [p for p in c.truth["pins"] if p["bent"]]
        truth = ("straight" if not bent else
                 "; ".join(f"pin {p['index']} bent {p['bend_angle_deg']:.1f} deg dir {p['bend_direction_deg']:.0f}, "
                           f"tip {p['tip_deviation_mm']:.2f} mm" for p in bent))
        verdict = "accept -> inserted" if c.cycle["accept"] else f"reject ({c.cycle['code_name']}) -> not inserted"
        holes = "all pins fit" if c.insertion["fits"] else "would collide"
        caption = f"{c.part} #{c.number}: {verdict}; holes: {holes}; {'correct' if c.correct else 'WRONG'}. Truth: {truth}"
        cells.append(f'<figure style="border:3px solid {colour}"><a href="{c.overlay}"><img src="{c.overlay}" width="420"></a>'
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    page = ("<!doctype html><meta charset='utf-8'><title>pinspect demo</title>"
            "<style>body{font-family:sans-serif} figure{display:inline-block;margin:4px;padding:2px;width:420px}</style>"
            f"<h1>pinspect complete system test</h1><pre>{html.escape(table)}</pre>"
            "<p>Each picture is the device's overlay of the (first) view: cyan model edges at the measured pose, per pin "
            "the expected pin (grey), the measured line and tip and the accept circle (green ok / red failed). On top: the "
            "holes as seen from the insertion pose after the correction (yellow: the true tip fits / magenta: collides).</p>"
            + "".join(cells))
    path = out / "index.html"
    path.write_text(page)
    return path


def run_demo(out: Path, *, views: int = 1, parts=None, components: int = 10, bent: int = 5, seed: int = 7,
             lighting: str = "front", show_progress: bool = True, collect: list | None = None) -> dict:
    """The whole flow in the default cell (``lighting``: front or backlight) with ``views`` (1 or 2) per
    component; ``parts`` defaults to DEMO_PARTS or VIEWS_DEMO_PARTS. Writes index.html and demo.json under
    ``out`` and returns the report (``collect``: a list the components are appended to, for a page that shows
    another run beside them)."""
    if views not in (1, 2):
        raise UserError(f"the demo runs one view or two, got {views}")
    two = views == 2
    parts = parts or (VIEWS_DEMO_PARTS if two else DEMO_PARTS)
    out, tag = Path(out), "_views" if two else ""
    cell = replace(default_cell(), lighting=Lighting(mode=lighting))
    timings, conditions = {}, {}
    t0 = time.perf_counter()
    bundles, held, comps, schedule = {}, {}, [], []
    for name, hole in progress(parts, desc="build two-view bundles" if two else "build bundles", enabled=show_progress):
        part = make_part(name)
        grasp = default_grasp(part, cell.gripper)
        held[name] = (part, grasp)
        bundles[name] = build_bundle(part, cell, grasp, out / f"bundles{tag}" / f"{name}.pinb", hole_diameter_mm=hole,
                                     views=views).bundle
    timings["build_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    loaded = {name: read_bundle(path) for name, path in bundles.items()}
    for k, (name, hole) in enumerate(parts):
        part, grasp = held[name]
        m = loaded[name].manifest
        angles = bend_angles(m["pins"])
        conditions[name] = {"hole_mm": hole, "bend_deg": list(angles)}
        if two:  # bends along the first camera's line of sight: only the second view sees them
            names = (m["inspection_pose"]["name"], *(v["name"] for v in m["views"]))
            across = across_sight_directions(part, cell, cell.pose(names[0]), grasp, part.pins[0])[0]
            directions = ((across + 90.0) % 360.0, (across + 270.0) % 360.0)
            conditions[name].update(views=list(names), bend_directions_deg=[round(d, 1) for d in directions])
        else:  # bends across the line of sight, towards obj +x / -x
            names, directions = (), BEND_DIRECTIONS_DEG
            conditions[name]["line_of_sight_obj"] = line_of_sight_obj(m).round(6).tolist()
        run = render_run(part, cell, grasp, out / f"sets{tag}" / name, components=components, bent=bent, angles=angles,
                         seed=seed + k, directions_deg=directions, views=names)
        comps += [Component(name, i + 1, frame, truth) for i, (frame, truth) in enumerate(run)]
        schedule.append((k + 1, len(run)))
    replay = replay_folder(comps, out / f"replay{tag}")
    timings["render_s"] = time.perf_counter() - t

    t = time.perf_counter()
    state = out / f"state{tag}"
    shutil.rmtree(state, ignore_errors=True)  # no taught reference from an earlier run
    doc = {
        "modbus": {"host": "127.0.0.1"},
        "camera": {"source": "replay", "path": str(replay.resolve()), "loop": False},
        "recipes": [{"number": k + 1, "bundle": str(bundles[name].resolve())} for k, (name, _) in enumerate(parts)],
        "timeouts": {"grab_s": 2, "inspect_s": 5, "recipe_load_s": 60},
        "state": {"dir": str(state.resolve())},
        "bundles": {"allow_unsigned": True},  # the simulated cell's bundles are built unsigned
    }
    (out / f"pinspect{tag}.yaml").write_text(yaml.safe_dump(doc))
    config = load_config(out / f"pinspect{tag}.yaml")
    config["modbus"]["port"] = 0  # an ephemeral port (a file may not say 0: no PLC could find it); plc-sim asks the daemon
    runs = asyncio.run(drive_daemon(config, schedule))
    for c, cycle in zip(comps, [c for r in runs for c in r["cycles"]], strict=True):
        c.cycle = cycle
    timings["daemon_s"] = time.perf_counter() - t

    t = time.perf_counter()
    first_view = {name: Inspector(b) for name, b in loaded.items()}  # the device's inspection of the first view alone
    pose_errors = {name: [] for name, _ in parts}
    alone = {}
    for c in progress(comps, desc="insert + overlays (two views)" if two else "insert + overlays", enabled=show_progress):
        m = loaded[c.part].manifest
        c_g = correction_in_g(c.cycle, m)
        c.insertion = insertion(c.truth, c_g, m)
        if c.cycle["code_name"] in ("accept", "pin_defect"):  # the part was found: a measured pose exists
            pose_errors[c.part].append(pose_error_mm(c.truth, T.invert(c_g) @ np.asarray(m["grasp"]["g_T_obj"]), m))
        result = first_view[c.part].inspect(cv2.imread(str(c.frame), cv2.IMREAD_UNCHANGED))
        alone[(c.part, c.number)] = result.accept
        png = out / f"overlays{tag}" / f"{c.part}_{c.number:02d}.png"
        c.overlay = str(write_overlay(c, first_view[c.part], result, m, c_g, png).relative_to(out))
    rows = []
    for name, _ in parts:
        mine = [c for c in comps if c.part == name]
        rows.append(summarise(name, mine, pose_errors[name] or [float("nan")]))
        if two:
            rows[-1]["bent_rejected_first_view_alone"] = sum(not alone[(c.part, c.number)] for c in mine if c.bent)
            rows[-1]["tilt_deg_max"] = max(c.cycle["tilt_deg"] for c in mine)
    timings["insert_overlays_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    ranges = cell.in_hand_range
    report = {
        "ok": all(c.correct for c in comps),
        "rows": rows,
        "conditions": {"lighting": lighting, "views": views,
                       "offsets": {"dx_mm": ranges.dx_mm, "dy_mm": ranges.dy_mm, "dtheta_deg": ranges.dtheta_deg},
                       "disturbances": asdict(LIGHT), "parts": conditions,
                       **({} if two else {"bend_directions_deg": list(BEND_DIRECTIONS_DEG)})},
        "components": [{"part": c.part, "number": c.number, "frame": str(c.frame), "truth_in_hand": c.truth["in_hand"],
                        "bent_pins": [p for p in c.truth["pins"] if p["bent"]], "cycle": c.cycle,
                        "insertion": c.insertion, "correct": c.correct, "overlay": c.overlay,
                        **({"first_view_alone_accepts": alone[(c.part, c.number)]} if two else {})} for c in comps],
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
    }
    report["index"] = str(write_index(out, comps, (format_views_table if two else format_table)(report)))
    (out / "demo.json").write_text(json.dumps(report, indent=1))
    if collect is not None:
        collect.extend(comps)
    return report


def format_views_table(report: dict) -> str:
    """The two-view run's table: decisions with both views, and what the first view alone decides on the same frames."""
    lines = ["two views per component (bends towards or away from the first camera, the direction one view cannot see):",
             f"{'part':<11} {'views':<17} {'comp':>4} {'bent':>4} {'inserted':>8} {'rejected':>8} {'correct':>7} "
             f"{'bent caught':>11} {'1st view alone':>14} {'pose err mm':>13} {'final view ms':>13}",
             f"{'':<11} {'':<17} {'':>4} {'':>4} {'':>8} {'':>8} {'':>7} {'two views':>11} {'bent caught':>14} "
             f"{'mean / max':>13} {'med / max':>13}"]
    for r in report["rows"]:
        views = " + ".join(report["conditions"]["parts"][r["part"]]["views"])
        lines.append(f"{r['part']:<11} {views:<17} {r['components']:>4} {r['bent']:>4} {r['inserted']:>8} {r['rejected']:>8} "
                     f"{r['correct']:>4}/{r['components']:<2} {r['bent_rejected']:>8}/{r['bent']:<2} "
                     f"{r['bent_rejected_first_view_alone']:>11}/{r['bent']:<2} "
                     f"{r['pose_error_mm'][0]:>6.3f} / {r['pose_error_mm'][1]:<5.3f} "
                     f"{r['cycle_ms'][0]:>6.0f} / {r['cycle_ms'][1]:<5.0f}")
    total = sum(r["components"] for r in report["rows"])
    lines.append(f"correct decisions: {sum(r['correct'] for r in report['rows'])}/{total}; bent rejected with two views: "
                 f"{sum(r['bent_rejected'] for r in report['rows'])}/{sum(r['bent'] for r in report['rows'])}, by the first "
                 f"view alone: {sum(r['bent_rejected_first_view_alone'] for r in report['rows'])}")
    for c in report["components"]:
        if not c["correct"]:
            lines.append(f"WRONG: {c['part']} #{c['number']} {c['frame']}: code {c['cycle']['code_name']}, "
                         f"insertion worst {c['insertion']['worst_mm']:.3f} mm")
    t = report["timings_s"]
    lines.append(f"time: {t['total_s']:.1f} s (build {t['build_s']:.1f}, render {t['render_s']:.1f}, daemon + PLC "
                 f"{t['daemon_s']:.1f}, insertion + overlays {t['insert_overlays_s']:.1f})")
    return "\n".join(lines)


def format_table(report: dict) -> str:
    """The paper-style table, the conditions it ran under, and any wrong decision."""
    def rng(v) -> str:
        return "-" if v is None else f"{v[0]:.2f}..{v[1]:.2f}"

    lines = [f"{'part':<11} {'comp':>4} {'bent':>4} {'inserted':>8} {'rejected':>8} {'correct':>7} {'bent pin':>8} "
             f"{'WORST_PIN bent':>14} {'straight':>10} {'pose err mm':>13} {'cycle ms':>11}",
             f"{'':<11} {'':>4} {'':>4} {'':>8} {'':>8} {'':>7} {'flagged':>8} {'min..max':>14} {'min..max':>10} "
             f"{'mean / max':>13} {'med / max':>11}"]
    for r in report["rows"]:
        lines.append(f"{r['part']:<11} {r['components']:>4} {r['bent']:>4} {r['inserted']:>8} {r['rejected']:>8} "
                     f"{r['correct']:>4}/{r['components']:<2} {r['bent_pin_flagged']:>6}/{r['bent']:<1} "
                     f"{rng(r['worst_pin_bent']):>14} {rng(r['worst_pin_straight']):>10} "
                     f"{r['pose_error_mm'][0]:>6.3f} / {r['pose_error_mm'][1]:<5.3f} "
                     f"{r['cycle_ms'][0]:>4.0f} / {r['cycle_ms'][1]:<4.0f}")
    total = sum(r["components"] for r in report["rows"])
    lines.append(f"correct decisions: {sum(r['correct'] for r in report['rows'])}/{total}; straight inserted within tolerance: "
                 f"{sum(r['straight_fit'] for r in report['rows'])}/{total - sum(r['bent'] for r in report['rows'])}; "
                 f"bent rejected: {sum(r['bent_rejected'] for r in report['rows'])}/"
                 f"{sum(r['bent'] for r in report['rows'])}")
    cond = report["conditions"]
    o, d = cond["offsets"], cond["disturbances"]
    lines.append(f"conditions: {cond['lighting']} lighting; in-hand offsets uniform +-{o['dx_mm']} / +-{o['dy_mm']} mm, "
                 f"+-{o['dtheta_deg']} deg; "
                 f"noise sigma {d['noise_sigma']}, blur sigma {d['blur_sigma_px']} px, exposure +-{d['exposure']:.0%}, "
                 f"vignetting <= {d['vignetting']}")
    for name, p in cond["parts"].items():
        los = ", ".join(f"{x:+.2f}" for x in p["line_of_sight_obj"])
        lines.append(f"  {name}: hole {p['hole_mm']} mm; one pin bent {p['bend_deg'][0]:.1f}..{p['bend_deg'][1]:.1f} deg towards "
                     f"obj +x or -x (bend dir 0/180 deg), across the line of sight (camera looks along obj ({los}))")
    lines.append("WORST_PIN = worst measured tip deviation / (hole clearance - guard band) (> 1 rejects; a pin whose tip "
                 "leaves the check's search corridor fails as not observable and reads 1000, the sentinel); bent pin flagged = rejected "
                 "as pin_defect with "
                 "the bent pin among the failed ones; pose error = mean distance of the pin tips between measured and true "
                 "pose (found parts); cycle = PLC trigger -> RESULT_VALID")
    for c in report["components"]:
        if c["correct"] and c["bent_pins"] and c["cycle"]["code_name"] != "pin_defect":
            lines.append(f"note: {c['part']} #{c['number']} (bent) rejected as {c['cycle']['code_name']} "
                         f"(match score {c['cycle']['match_score']:.2f}): {c['frame']}")
        if not c["correct"]:
            bent = ", ".join(f"pin {p['index']} {p['bend_angle_deg']:.1f} deg dir {p['bend_direction_deg']:.0f} tip "
                             f"{p['tip_deviation_mm']:.3f} mm" for p in c["bent_pins"]) or "none"
            lines.append(f"WRONG: {c['part']} #{c['number']} {c['frame']}: code {c['cycle']['code_name']}, WORST_PIN "
                         f"{c['cycle']['worst_pin_score']:.2f}, pins ok {c['cycle']['pins_ok']}, truth bent: {bent}, "
                         f"insertion worst {c['insertion']['worst_mm']:.3f} mm")
    t = report["timings_s"]
    lines.append(f"time: {t['total_s']:.1f} s (build {t['build_s']:.1f}, render {t['render_s']:.1f}, daemon + PLC "
                 f"{t['daemon_s']:.1f}, insertion + overlays {t['insert_overlays_s']:.1f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pinspect-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(".cache/demo"))
    parser.add_argument("--components", type=int, default=10, help="per part")
    parser.add_argument("--bent", type=int, default=5, help="per part, one bent pin each")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--lighting", choices=("front", "backlight"), default="front", help="the cell's lighting")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--one-view", action="store_true", help="leave out the two-view run")
    args = parser.parse_args(argv)
    if not 0 <= args.bent <= args.components or args.components < 1:
        print(f"error: --bent must be in 0..--components (>= 1), got {args.bent} of {args.components}", file=sys.stderr)
        return 2
    try:
        comps: list = []
        report = run_demo(args.out, components=args.components, bent=args.bent, seed=args.seed, lighting=args.lighting,
                          show_progress=not args.json, collect=comps)
        views = None if args.one_view else run_demo(args.out, views=2, components=args.components, bent=args.bent,
                                                     seed=args.seed, lighting=args.lighting, show_progress=not args.json,
                                                     collect=comps)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if views is not None:  # one page and one demo.json for both runs
        report["views"] = views
        report["index"] = str(write_index(args.out, comps, format_table(report) + "\n\n" + format_views_table(views)))
        (args.out / "demo.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
    else:
        print(format_table(report))
        if views is not None:
            print()
            print(format_views_table(views))
        print(f"pictures: {report['index']} (overlays under {args.out / 'overlays'}/)")
    return 0 if report["ok"] and (views is None or views["ok"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
