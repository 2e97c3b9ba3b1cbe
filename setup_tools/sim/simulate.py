"""Ground-truth inspection sets: rendered frames of a part in the fingers, one truth file per frame.

A set folder holds ``frame_NNNN.png`` (8- or 16-bit grey), ``frame_NNNN.json``
(truth: in-hand pose, camera, per-pin bend and tip deviation, disturbances,
appearance and its measured contrast) and ``set.json`` (what was asked for,
appearance ranges included).  The device's replay camera reads the PNGs in
name order and never looks at the truth.  A set is written into a
``.partial`` folder and renamed when complete, so an interrupted run leaves no
half set behind under the final name.
"""

from __future__ import annotations

import json
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from service.core import transforms as T
from service.core.errors import UserError
from setup_tools.cad.mesh import PartMesh
from setup_tools.cell.description import Cell, InHandRange
from setup_tools.cell.grasp import Grasp
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.progress import progress
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import SHADING_MODELS, Lighting, Renderer
from setup_tools.sim.scene import PART_ITEM, CellScene, InHandState, range_corners, turn_camera
from setup_tools.sim.sensor import FULL_SCALE_GREY, DisturbanceRange, Sensor

SET_FORMAT = "pinspect-sim-set/1"
MAX_LOOK_REDRAWS = 20  # a random look too flat to see the part is drawn again, at most this often

# The paper's accuracy protocol: a calibration pose, then 12 known offsets (dx mm, dy mm, dtheta deg).
PAPER_OFFSETS = (
    (0.0, 0.0, 0.0),
    (1.0, 0.0, 0.0),
    (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, -1.0, 0.0),
    (2.0, 2.0, 0.0),
    (-2.0, -2.0, 0.0),
    (0.0, 0.0, 5.0),
    (0.0, 0.0, -5.0),
    (1.5, -1.0, 8.0),
    (-1.5, 1.0, -8.0),
    (2.5, 0.0, -10.0),
    (-2.5, -2.5, 10.0),
)


@dataclass(frozen=True)
class BendRange:
    """Which frames get bent pins: ``fraction`` of frames, ``pins`` bent pins each, angle range in degrees.

    ``direction_deg`` None draws a random direction per pin (see ``bending`` for the reference).
    """

    fraction: float = 0.0
    pins: int = 1
    angle_deg: tuple[float, float] = (2.0, 15.0)
    direction_deg: float | None = None

    def __post_init__(self):
        if not 0 <= self.fraction <= 1:
            raise UserError(f"bent fraction must be in 0..1, got {self.fraction}")
        if self.pins < 1:
            raise UserError(f"bent pins per part must be >= 1, got {self.pins}")
        lo, hi = self.angle_deg
        if not 0 <= lo <= hi < 90:
            raise UserError(f"bend angle range must satisfy 0 <= min <= max < 90 deg, got {lo}..{hi}")


@dataclass(frozen=True)
class SimulationSpec:
    """Everything that decides a set besides part, cell and grasp (interface units: mm, deg)."""

    frames: int = 20
    seed: int = 0
    slip: InHandRange | None = None  # None: the cell's in-hand range
    tilt_deg: float = 0.0  # max tilt out of the grasp plane
    bends: BendRange = field(default_factory=BendRange)
    disturbances: DisturbanceRange = field(default_factory=DisturbanceRange)
    bit_depth: int = 8
    protocol: str | None = None  # 'paper': calibration pose + 12 known offsets, frames ignored
    pose: str | None = None  # inspection pose name; None: the cell's first
    views: tuple = ()  # several inspection pose names: every frame rendered in each (the same in-hand state)
    jitter: int = 4  # anti-aliasing passes: 4 puts edges to ~1/16 px (accuracy sets), 1 is ~3x faster
    appearance: AppearanceRange | None = None  # None: every frame has the cell's own look
    shading: str = "phong"  # 'heldout': the shading no set-up step renders with
    camera_turn_deg: tuple = (0.0, 0.0)  # (azimuth, elevation): the real camera off its calibrated pose (turn_camera)

    def __post_init__(self):
        if self.frames < 1:
            raise UserError(f"--frames must be >= 1, got {self.frames}")
        if self.bit_depth not in (8, 16):
            raise UserError(f"--bit-depth must be 8 or 16, got {self.bit_depth}")
        if self.protocol not in (None, "paper"):
            raise UserError(f"--protocol must be 'paper', got {self.protocol!r}")
        if self.jitter not in (1, 2, 4):
            raise UserError(f"jitter passes must be 1, 2 or 4, got {self.jitter}")
        if self.tilt_deg < 0:
            raise UserError(f"--tilt-deg must be >= 0, got {self.tilt_deg}")
        if self.shading not in SHADING_MODELS:
            raise UserError(f"--appearance-model must be one of {', '.join(SHADING_MODELS)}, got {self.shading!r}")


@dataclass(frozen=True)
class FramePlan:
    """What one frame will show, drawn before rendering so that a set is reproducible from its seed."""

    state: InHandState
    bends: tuple[PinBend, ...]
    disturbance: object
    noise_seed: int
    lighting: Lighting  # the look drawn first; rendering may redraw a look too flat to see the part


def plan_frames(part: PartMesh, cell: Cell, spec: SimulationSpec) -> list[FramePlan]:
    rng = np.random.default_rng(spec.seed)
    # appearance from its own stream: the same seed gives the same poses and bends with or without it
    look_rng = np.random.default_rng([spec.seed, 1])
    base_look = _base_look(cell, spec)
    slip = spec.slip or cell.in_hand_range
    plans = []
    offsets = PAPER_OFFSETS if spec.protocol == "paper" else None
    count = len(offsets) if offsets else spec.frames
    for i in range(count):
        if offsets:
            dx, dy, dth = offsets[i]
        else:
            dx = rng.uniform(-slip.dx_mm, slip.dx_mm)
            dy = rng.uniform(-slip.dy_mm, slip.dy_mm)
            dth = rng.uniform(-slip.dtheta_deg, slip.dtheta_deg)
        tilt = rng.uniform(0, spec.tilt_deg) if spec.tilt_deg else 0.0
        state = InHandState(dx, dy, dth, tilt, rng.uniform(0, 360) if tilt else 0.0)
        bends = ()
        if part.pins and rng.uniform() < spec.bends.fraction:
            n = min(spec.bends.pins, part.pin_count)
            chosen = rng.choice([p.index for p in part.pins], size=n, replace=False)
            bends = tuple(
                PinBend(
                    pin_index=int(k),
                    angle_deg=float(rng.uniform(*spec.bends.angle_deg)),
                    direction_deg=float(rng.uniform(0, 360) if spec.bends.direction_deg is None else spec.bends.direction_deg),
                )
                for k in sorted(chosen)
            )
        look = spec.appearance.draw(look_rng, base_look) if spec.appearance else base_look
        plans.append(FramePlan(state, bends, spec.disturbances.draw(rng), int(rng.integers(0, 2**31 - 1)), look))
    return plans


def simulate_set(
    part: PartMesh,
    cell: Cell,
    grasp: Grasp,
    spec: SimulationSpec,
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    show_progress: bool = True,
    part_source: str | None = None,
) -> dict:
    """Render a set into ``out_dir``; returns the summary written to ``set.json`` (plus timing)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise UserError(f"{out_dir}: folder exists and is not empty (use --overwrite to replace it)")
    poses = [turn_camera(cell.pose(n), *spec.camera_turn_deg) for n in (spec.views or (spec.pose,))]
    pose = poses[0]
    scenes = [CellScene(cell, part, grasp, p) for p in poses]
    scene = scenes[0]
    slip = spec.slip or cell.in_hand_range
    for sc in scenes:
        sc.check_in_image(range_corners(slip.dx_mm, slip.dy_mm, slip.dtheta_deg))
    plans = plan_frames(part, cell, spec)

    partial = out_dir.with_name(out_dir.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    t0 = time.perf_counter()
    with Renderer(cell.camera, jitter=spec.jitter) as renderer, ThreadPoolExecutor(max_workers=2) as writer:
        sensor = Sensor(cell.camera.width, cell.camera.height)
        pending = []
        for i, plan in enumerate(progress(plans, desc=f"render {part.name}", enabled=show_progress)):
            bent = bend_pins(part, list(plan.bends)) if plan.bends else None
            mesh = bent.mesh if bent else part
            g_T_obj = plan.state.g_T_obj(grasp)
            look, result, labels, contrast, redraws = _render_visible(renderer, scene, mesh, g_T_obj, plan, spec, i)
            image = sensor.expose(result.gray, plan.disturbance, bit_depth=spec.bit_depth,
                                  rng=np.random.default_rng(plan.noise_seed), content=result.content)
            truth = _truth(i, part, mesh, bent, plan, scene, g_T_obj, labels, spec)
            truth.update(lighting=look.mode, appearance=look.to_dict(), contrast=contrast, appearance_redraws=redraws)
            name = f"frame_{i:04d}"
            if len(scenes) > 1:  # the further views of the same state, the same look, their own sensor noise
                truth["views"] = [_view_truth(scene, g_T_obj, mesh, truth["image"])]
                for k, sc in enumerate(scenes[1:], start=1):
                    r = renderer.render(sc.items(mesh, g_T_obj), lighting=look)
                    im = sensor.expose(r.gray, plan.disturbance, bit_depth=spec.bit_depth,
                                       rng=np.random.default_rng([plan.noise_seed, k]), content=r.content)
                    truth["views"].append(_view_truth(sc, g_T_obj, mesh, view_image_name(i, k)))
                    pending.append(writer.submit(_write_image, partial / view_image_name(i, k), im))
            pending.append(writer.submit(_write_frame, partial, name, image, truth))
            if len(pending) > 4:  # bounded queue: rendering never runs far ahead of the disk
                pending.pop(0).result()
        for f in pending:
            f.result()
    elapsed = time.perf_counter() - t0
    summary = {
        "format": SET_FORMAT,
        "part": part.name,
        "part_source": part_source or part.name,
        "frames": len(plans),
        "camera": cell.camera.to_dict(),
        "inspection_pose": pose.name,
        "cam_T_g": pose.cam_T_g.tolist(),
        "views": [{"name": p.name, "camera_id": p.camera_id, "cam_T_g": p.cam_T_g.tolist()} for p in poses],
        "grasp": grasp.to_dict(),
        "lighting": cell.lighting.mode,
        "spec": _spec_dict(spec, slip, cell.lighting.mode),
        "pins": [p.to_dict() for p in part.pins],
    }
    (partial / "set.json").write_text(json.dumps(summary, indent=1))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    partial.rename(out_dir)
    return {**summary, "out": str(out_dir), "seconds": round(elapsed, 3), "frames_per_s": round(len(plans) / elapsed, 2)}


def _base_look(cell: Cell, spec: SimulationSpec) -> Lighting:
    return replace(cell.lighting, model=spec.shading)


def _render_visible(renderer: Renderer, scene: CellScene, mesh: PartMesh, g_T_obj: np.ndarray, plan: FramePlan,
                    spec: SimulationSpec, index: int):
    """Render a frame; under a random look, draw the look again (seeded per frame) while the leads or the
    body stand out from the background by less than ``min_contrast``.

    Returns (look, result, part labels, measured contrast {'pins', 'body'} in radiance, redraws)."""
    items = scene.items(mesh, g_T_obj)
    look, rng = plan.lighting, None
    for redraws in range(MAX_LOOK_REDRAWS + 1):
        result = renderer.render(items, lighting=look)
        labels = result.label_image(PART_ITEM, mesh.face_labels)
        contrast = _contrast(result.gray, labels, look.background_radiance)
        seen = [c for c in contrast.values() if c is not None]
        if spec.appearance is None or not seen or min(seen) >= spec.appearance.min_contrast or redraws == MAX_LOOK_REDRAWS:
            return look, result, labels, contrast, redraws
        rng = rng or np.random.default_rng([spec.seed, 2, index])
        look = spec.appearance.draw(rng, _base_look(scene.cell, spec))


def _contrast(gray: np.ndarray, labels: np.ndarray, background: float) -> dict:
    """Median |radiance - background| over the visible lead pixels and body pixels (None where none),
    both clipped where an 8-bit frame at exposure 1 saturates: a highlight on a bright panel is no contrast."""
    top = np.float32(255.0 / FULL_SCALE_GREY)
    bg = min(np.float32(background), top)
    out = {}
    for name, mask in (("pins", labels > 0), ("body", labels == 0)):
        out[name] = float(np.median(np.abs(np.minimum(gray[mask], top) - bg))) if mask.any() else None
    return out


def view_image_name(index: int, view: int) -> str:
    """File name of frame ``index``'s view ``view`` (view 0 is ``frame_NNNN.png``, what a one-view replay reads)."""
    return f"frame_{index:04d}.png" if view == 0 else f"frame_{index:04d}.view{view}.png"


def _view_truth(scene: CellScene, g_T_obj: np.ndarray, mesh: PartMesh, image: str) -> dict:
    """One view's truth: its pose, image and where each pin's tip lands in it."""
    cam_T_obj = scene.pose.cam_T_g @ g_T_obj
    tips = np.array([mesh.pin(p.index).tip_mm for p in scene.part.pins])
    return {"name": scene.pose.name, "camera_id": scene.pose.camera_id, "cam_T_g": scene.pose.cam_T_g.tolist(),
            "image": image, "tip_px": scene.cell.camera.project(T.apply(cam_T_obj, tips)).tolist()}


def _write_image(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"cannot write {path}")


def _write_frame(folder: Path, name: str, image: np.ndarray, truth: dict) -> None:
    _write_image(folder / f"{name}.png", image)
    (folder / f"{name}.json").write_text(json.dumps(truth, indent=1))


def _spec_dict(spec: SimulationSpec, slip: InHandRange, lighting_mode: str) -> dict:
    d = asdict(spec)
    d["slip"] = asdict(slip)
    if spec.appearance is not None:
        d["appearance"]["background"] = spec.appearance.background_range(lighting_mode)
    return d


def _truth(i, part, mesh, bent, plan: FramePlan, scene: CellScene, g_T_obj, labels, spec) -> dict:
    """The frame's geometric ground truth; pin tips in the object and image frames, visible pixels per pin."""
    cam = scene.cell.camera
    cam_T_obj = scene.pose.cam_T_g @ g_T_obj
    counts = np.bincount(labels[labels > 0].ravel(), minlength=part.pin_count + 1)
    bend_of = {b.pin_index: b for b in (bent.bends if bent else ())}
    pins = []
    for p_nominal in part.pins:
        p = mesh.pin(p_nominal.index)
        tip_cam = T.apply(cam_T_obj, p.tip_mm[None])
        base_cam = T.apply(cam_T_obj, p.base_mm[None])
        b = bend_of.get(p.index)
        pins.append(
            {
                "index": p.index,
                "bent": b is not None,
                "bend_angle_deg": b.angle_deg if b else 0.0,
                "bend_direction_deg": b.direction_deg if b else 0.0,
                "tip_deviation_mm": b.tip_deviation_mm if b else 0.0,
                "tip_displacement_mm": list(b.tip_displacement_mm) if b else [0.0, 0.0, 0.0],
                "tip_obj_mm": [float(x) for x in p.tip_mm],
                "tip_px": [float(x) for x in cam.project(tip_cam)[0]],
                "base_px": [float(x) for x in cam.project(base_cam)[0]],
                "visible_px": int(counts[p.index]),
            }
        )
    return {
        "index": i,
        "image": f"frame_{i:04d}.png",
        "part": part.name,
        "bit_depth": spec.bit_depth,
        "camera": cam.to_dict(),
        "inspection_pose": scene.pose.name,
        "cam_T_g": scene.pose.cam_T_g.tolist(),
        "g_T_obj": g_T_obj.tolist(),
        "g_T_obj_nominal": scene.grasp.g_T_obj.tolist(),
        "in_hand": plan.state.to_dict(),
        "any_bent": bool(bend_of),
        "pins": pins,
        "disturbance": plan.disturbance.to_dict(),
    }
