"""Pin models for the bundle: each pin's limit (hole clearance), how it looks in this cell, and the rule.

The device (service.vision.pins.metric, service.vision.pins.scores) measures every pin against these; everything
here is derived from the part's own renders, so no cut-off is tuned by hand:

- the look (bar polarity, width, contrast, the bar's template across the pin) from a clean render at
  the nominal pose;
- where the bar sits beside the axis and how it moves with the view (``bar_model``): from clean
  renders over the in-hand range at this pose, per pin an offset plus slopes on the view angles
  (``service.vision.pins.stations.view_angles``) shared by the part's pins;
- a small set-up simulation at the true pose: ``SETUP_STRAIGHT`` renders of straight pins at random
  in-hand offsets with the standard disturbances, and one render per direction across the line of
  sight with every pin bent by exactly its allowed deviation;
- from the straight renders (none of which the bar model saw): the guard band
  (ISO 14253-1: reject at the limit minus the measurement uncertainty, so that a bend just over
  the limit is never accepted) is ``GUARD_SIGMAS`` x the RMS of the measured tip deviation of the
  straight pins (the uncertainty at zero bend) plus the most that a limit bend measured short of
  the limit (the uncertainty at the limit: perspective, the bar's look on a tilted lead);
- for each of the paper's scores the cut-off between the straight and the limit-bent pins.
"""

from __future__ import annotations

import numpy as np
import trimesh

from service.core import transforms as T
from service.core.errors import UserError
from service.vision.pins.metric import check_pins
from service.vision.pins.model import PinModel, inspection_crop, pin_crop
from service.vision.pins.occlusion import BodyOutline
from service.vision.pins.scores import METHODS, score_pins, with_scores
from service.vision.pins.stations import VIEW_ANGLES, bar_centres
from setup_tools.build.pin_look import calibrate_pin_look
from setup_tools.build.templates import MeshEdges, edge_points
from setup_tools.cad.mesh import PartMesh
from setup_tools.cell.description import Cell, InspectionPose
from setup_tools.cell.grasp import Grasp
from setup_tools.parts.bending import PinBend, bend_direction, bend_pins
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import FULL_SCALE_GREY, DisturbanceRange, Sensor
from setup_tools.sim.simulate import SimulationSpec, plan_frames

DEFAULT_CLEARANCE_MM = 0.4  # hole = pin + this when the integrator gives no hole diameter
STANDARD_DISTURBANCES = DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3)
SETUP_STRAIGHT = 8  # straight renders for the guard band and the scores' straight side
GUARD_SIGMAS = 4.0
SEARCH_MM = 1.5
BAR_STATES = 0.8  # the bar model's clean renders span this share of the in-hand range
_RIDGE = 1e-3  # relative ridge on the standardised view angles: a degenerate angle gets no slope


def pins_with_limits(part: PartMesh, hole_diameter_mm) -> list[dict]:
    """Pin truth plus hole diameter and allowed tip deviation (hole clearance); default hole: pin + 0.4 mm."""
    out = []
    for p in part.pins:
        if isinstance(hole_diameter_mm, dict):
            hole = hole_diameter_mm.get(p.index, p.diameter_mm + DEFAULT_CLEARANCE_MM)
        else:
            hole = p.diameter_mm + DEFAULT_CLEARANCE_MM if hole_diameter_mm is None else float(hole_diameter_mm)
        if hole <= p.diameter_mm:
            raise UserError(f"pin {p.index}: hole diameter {hole:.3f} mm is not larger than the pin ({p.diameter_mm:.3f} mm)")
        out.append({**p.to_dict(), "hole_diameter_mm": float(hole), "allowed_deviation_mm": float((hole - p.diameter_mm) / 2)})
    return out


def body_outline(part: PartMesh) -> list[np.ndarray]:
    """The body as convex pieces for the device's per-frame visibility (``pins.occlusion.BodyOutline``): per
    connected piece of the body mesh, its convex hull's vertices ((K, 3) float64, object frame, mm).  A
    concave piece is covered by its hull: the device then leaves a little more of a pin unmeasured."""
    body = part.face_labels < 1
    if not body.any():
        return []
    mesh = trimesh.Trimesh(part.vertices_mm, part.faces[body], process=True)  # merged vertices join a piece's faces
    pieces = []
    for piece in mesh.split(only_watertight=False):
        points = np.unique(np.round(piece.vertices, 3), axis=0)
        if len(points) >= 4 and np.linalg.matrix_rank(points - points.mean(axis=0), tol=1e-6) == 3:
            pieces.append(np.asarray(piece.convex_hull.vertices, dtype=np.float64))
        elif len(points) >= 4:  # a flat piece (a plate of zero thickness): its points are its outline
            pieces.append(points)
    return pieces


def device_outline(part: PartMesh) -> BodyOutline | None:
    """``body_outline`` as the device reads it from the bundle."""
    return BodyOutline.from_manifest([p.tolist() for p in body_outline(part)])


def _pin_looks(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict],
               renderer: Renderer) -> list[dict]:
    """Each pin's bar polarity, width, contrast and template, measured on a clean render in the fingers."""
    result = renderer.render(CellScene(cell, part, grasp, pose).items(part, grasp.g_T_obj), lighting=cell.lighting)
    image = result.gray * np.float32(FULL_SCALE_GREY)
    out = []
    for p in pins:
        out.append({**p, **calibrate_pin_look(image, cell.camera, pose.cam_T_g @ grasp.g_T_obj, PinModel.from_manifest(p))})
    return out


def pin_edges(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, renderer: Renderer) -> dict:
    """{pin index: (points_obj, tangents_obj)}: the pins' model edge points at the nominal pose, found as the
    templates find theirs (the device takes them from the bundle's templates)."""
    cam_T_obj = pose.cam_T_g @ grasp.g_T_obj
    result = renderer.render([RenderItem(part, cam_T_obj)], lighting=cell.lighting)
    _, g, x_cam, lab, _, _ = edge_points(result, cell.camera, cam_T_obj, result.label_image(0, part.face_labels),
                                         MeshEdges(part))
    obj_T_cam = T.invert(cam_T_obj)
    tangents = T.rotate_vectors(obj_T_cam, np.stack([-g[:, 1], g[:, 0], np.zeros(len(g))], 1))
    points = T.apply(obj_T_cam, x_cam)
    return {p.index: (points[lab == p.index], tangents[lab == p.index]) for p in part.pins if np.any(lab == p.index)}


def across_sight_directions(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pin) -> tuple[float, float]:
    """The two bend directions (deg, see ``bending``) that move the pin's tip straight across the line of sight."""
    cam_T_obj = pose.cam_T_g @ grasp.g_T_obj
    sight = cam_T_obj[:3, :3].T @ T.apply(cam_T_obj, pin.tip_mm[None])[0]  # ray to the tip, object frame
    across = np.cross(pin.axis, sight)
    e0, e90 = bend_direction(pin.axis, 0.0), bend_direction(pin.axis, np.pi / 2)
    d = float(np.degrees(np.arctan2(across @ e90, across @ e0)))
    return d, d + 180.0


def cutoff(straight, bent) -> dict:
    """Cut-off of a score where straight pins score high: midway when the set-up samples separate,
    else the value with the fewest set-up errors (ties: the lowest, i.e. the fewest false rejects)."""
    s = np.asarray([x for x in straight if x is not None], dtype=np.float64)
    b = np.asarray([x for x in bent if x is not None], dtype=np.float64)
    if not len(s) or not len(b):
        return {"cutoff": None, "separated_at_setup": False, "margin": None}
    margin = float(s.min() - b.max())
    if margin > 0:
        cut = 0.5 * (s.min() + b.max())
    else:
        v = np.unique(np.concatenate([s, b]))
        candidates = np.concatenate([[v[0] - 1e-6], 0.5 * (v[1:] + v[:-1]), [v[-1] + 1e-6]])
        errors = [(np.sum(s < c) + np.sum(b >= c), c) for c in candidates]
        cut = min(errors)[1]
    return {"cutoff": float(cut), "separated_at_setup": margin > 0, "margin": margin}


def bar_model(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict],
              renderer: Renderer) -> tuple[list[dict], float]:
    """(pins with ``bar_offset_mm``, ``bar_reference_deg``, ``bar_slopes_mm_per_deg``; RMS of the fit, mm).

    Straight pins rendered clean at the true pose over the in-hand range (centre, axes, corners): the
    raw bar centre of every station against its view angles, least squares of one offset per pin
    plus slopes shared by the pins (one lead shape per part), refitted without stations over
    3 robust sigmas; an angle the range does not move gets no slope (ridge).
    """
    models = [PinModel.from_manifest(p) for p in pins if p.get("inspect", True)]
    body = device_outline(part)
    r = cell.in_hand_range
    steps = [(0, 0, 0)] + [tuple(v * s for v in e) for e in np.eye(3) for s in (-1, 1)] + \
        [(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
    scene = CellScene(cell, part, grasp, pose)
    rows, angles, centres = [], [], []
    for a, b, c in steps:
        g_T_obj = InHandState(BAR_STATES * a * r.dx_mm, BAR_STATES * b * r.dy_mm, BAR_STATES * c * r.dtheta_deg).g_T_obj(grasp)
        image = renderer.render(scene.items(part, g_T_obj), lighting=cell.lighting).gray * np.float32(FULL_SCALE_GREY)
        cam_T_obj = pose.cam_T_g @ g_T_obj
        crop = pin_crop(image, cell.camera, cam_T_obj, models, reach_mm=SEARCH_MM + max(p.width_mm for p in models),
                        body=body)
        st, centre = bar_centres(crop, cell.camera, cam_T_obj, models, search_mm=SEARCH_MM)
        ok = np.isfinite(centre)
        rows.append(st.pin_row[ok]), angles.append(np.degrees(st.angles[ok])), centres.append(centre[ok])
    row, deg, y = np.concatenate(rows), np.concatenate(angles), np.concatenate(centres)
    ref = np.array([np.degrees(np.angle(np.exp(1j * np.radians(deg[row == k])).mean(axis=0))) if np.any(row == k)
                    else np.zeros(len(VIEW_ANGLES)) for k in range(len(models))])
    d = (deg - ref[row] + 180.0) % 360.0 - 180.0
    intercepts = (row[:, None] == np.arange(len(models))[None, :]).astype(np.float64)
    scale = np.maximum(d.std(axis=0), 1e-9)
    x = np.hstack([intercepts, d / scale])
    keep = np.ones(len(y), dtype=bool)
    for _ in range(3):
        a = np.vstack([x[keep], np.hstack([np.zeros((x.shape[1] - len(models), len(models))),
                                           np.sqrt(_RIDGE * keep.sum()) * np.eye(x.shape[1] - len(models))])])
        coef = np.linalg.lstsq(a, np.concatenate([y[keep], np.zeros(x.shape[1] - len(models))]), rcond=None)[0]
        res = y - x @ coef
        sigma = max(1.4826 * float(np.median(np.abs(res[keep]))), 1e-4)
        keep = np.abs(res) <= 3 * sigma
    slopes = (coef[len(models):] / scale).tolist()
    by_index = {m.index: k for k, m in enumerate(models)}
    out = []
    for p in pins:
        k = by_index.get(p["index"])
        seen = k is not None and np.any(row == k)
        out.append({**p, "bar_offset_mm": float(coef[k]) if seen else 0.0,
                    "bar_reference_deg": ref[k].tolist() if seen else None, "bar_slopes_mm_per_deg": slopes if seen else None})
    return out, float(np.sqrt(np.mean(res[keep] ** 2)))


def _setup_renders(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict], renderer: Renderer):
    """(frames of straight pins, frames with every pin bent by its limit across the line of sight): lists of
    (image, cam_T_obj), rendered with the standard disturbances at the true pose."""
    scene = CellScene(cell, part, grasp, pose)
    sensor = Sensor(cell.camera.width, cell.camera.height)
    plans = plan_frames(part, cell, SimulationSpec(frames=SETUP_STRAIGHT + 2, seed=0, disturbances=STANDARD_DISTURBANCES))
    limits = {p["index"]: p["allowed_deviation_mm"] for p in pins}
    straight, bent = [], []
    for i, plan in enumerate(plans):
        mesh = part
        if i >= SETUP_STRAIGHT:
            bends = [PinBend(p.index, float(np.degrees(np.arcsin(min(limits[p.index] / p.length_mm, 0.99)))),
                             across_sight_directions(part, cell, pose, grasp, p)[i - SETUP_STRAIGHT]) for p in part.pins]
            mesh = bend_pins(part, bends).mesh
        g_T_obj = plan.state.g_T_obj(grasp)
        result = renderer.render(scene.items(mesh, g_T_obj), lighting=cell.lighting)
        image = sensor.expose(result.gray, plan.disturbance, bit_depth=8, rng=np.random.default_rng(plan.noise_seed),
                              content=result.content)
        (straight if i < SETUP_STRAIGHT else bent).append((image, pose.cam_T_g @ g_T_obj))
    return straight, bent


def build_pin_models(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict],
                     renderer: Renderer) -> tuple[list[dict], dict]:
    """(pins with their look, the manifest's ``inspection`` section: method, rule, guard band, cut-offs)."""
    pins = _pin_looks(part, cell, pose, grasp, pins, renderer)
    models = [PinModel.from_manifest(p) for p in pins if p.get("inspect", True)]
    if not models:
        raise UserError(f"{part.name}: no pin is inspected in pose '{pose.name}'; the bundle would accept every part")
    straight, bent = _setup_renders(part, cell, pose, grasp, pins, renderer)
    camera = cell.camera
    pins, bar_rms = bar_model(part, cell, pose, grasp, pins, renderer)
    models = [PinModel.from_manifest(p) for p in pins if p.get("inspect", True)]
    edges = pin_edges(part, cell, pose, grasp, renderer)
    body = device_outline(part)  # the stations the device leaves out, left out here too

    def verdicts(frames, guard_mm):
        out = []
        for image, cam_T_obj in frames:
            crop = inspection_crop(image, camera, cam_T_obj, models, body=body, search_mm=SEARCH_MM)
            out += with_scores(check_pins(crop, camera, cam_T_obj, models, guard_band_mm=guard_mm, search_mm=SEARCH_MM),
                               score_pins(crop, camera, cam_T_obj, models, edges))
        return out

    v_straight = verdicts(straight, 0.0)
    signed = np.array([v.scores["signed_mm"] for v in v_straight if v.observable])
    if not len(signed):
        raise UserError(f"{part.name}: no pin could be measured on the set-up renders in pose '{pose.name}'")
    rms = float(np.sqrt(np.mean(signed**2)))
    # what a bend of exactly the limit, straight across the line of sight, measures short of it
    v_bent = verdicts(bent, 0.0)
    shortfall = max([v.limit_mm - v.tip_deviation_mm for v in v_bent if v.observable] + [0.0])
    guard = GUARD_SIGMAS * rms + shortfall
    v_bent = verdicts(bent, guard)
    tight = [p["index"] for p in pins if p["allowed_deviation_mm"] <= guard + np.abs(signed).max()]
    cutoffs = {"metric": {"accept_at_most_mm": {str(p["index"]): p["allowed_deviation_mm"] - guard for p in pins}}}
    for method in METHODS:
        cutoffs[method] = cutoff([v.scores.get(method) for v in v_straight], [v.scores.get(method) for v in v_bent])
    detected = sum(not v.ok for v in v_bent)
    section = {
        "method": "metric",
        "rule": "reject the part when a pin's measured tip deviation (against the pose or, with two or more "
                "pins, its tilt against the others', the larger) exceeds its allowed deviation (hole - pin) / 2 "
                "minus the guard band, or a checked pin cannot be observed",
        "guard_band_mm": guard,
        "guard_band_rule": f"{GUARD_SIGMAS:g} x RMS of the measured tip deviation of straight pins on "
                           f"{SETUP_STRAIGHT} set-up renders (noise 3, blur 1 px, exposure +-30 %, random in-hand "
                           "offsets) + the most a bend of exactly the limit across the line of sight measured short of it",
        "setup": {
            "straight_pins": int(len(signed)),
            "straight_rms_mm": rms,
            "straight_max_mm": float(np.abs(signed).max()),
            "limit_bend_shortfall_mm": float(shortfall),
            "bar_model_rms_mm": bar_rms,
            "limit_bends_detected": f"{detected}/{len(v_bent)}",
            "pins_with_little_room": tight,  # limit <= guard band + worst straight: the check may reject straight pins
        },
        "cutoffs": cutoffs,
    }
    return pins, section
