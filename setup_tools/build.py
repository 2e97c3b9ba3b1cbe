"""CAD + grasp + cell -> part bundle: the set-up pipeline, stage by stage, timed.

Stages: templates for the chosen inspection pose over the constrained 3-DOF
grasp manifold, the projected finger mask, the search window, then the bundle.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from service import __version__
from service import transforms as T
from service.bundle import SCHEMA_VERSION, write_bundle
from service.errors import UserError
from setup_tools.cell import Cell, InspectionPose
from setup_tools.grasp import Grasp, finger_mesh
from setup_tools.mesh import PartMesh
from setup_tools.render import RenderItem, Renderer
from setup_tools.pin_models import build_pin_models, pins_with_limits
from setup_tools.scene import CellScene, range_corners
from setup_tools.templates import COARSE_LEVEL, angle_step_deg, build_templates

FINGER_MARGIN_PX = 3
WINDOW_MARGIN_PX = 24
MIN_SCORE = 0.75  # Steger similarity of the visible model; other parts reached 0.62 on the LED model


@dataclass
class BuildReport:
    bundle: Path
    part_id: str
    version: int
    pose: str
    stages_s: dict = field(default_factory=dict)
    templates: int = 0
    model_points: int = 0
    angle_step_deg: float = 0.0
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "bundle": str(self.bundle),
            "part_id": self.part_id,
            "version": self.version,
            "inspection_pose": self.pose,
            "stages_s": {k: round(v, 3) for k, v in self.stages_s.items()},
            "templates": self.templates,
            "model_points": self.model_points,
            "angle_step_deg": round(self.angle_step_deg, 4),
            "warnings": self.warnings,
        }


def _projected_radius_px(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp) -> float:
    """Largest image distance of a part vertex from the projected grasp origin (rotation centre)."""
    cam = cell.camera
    uv = cam.project(T.apply(pose.cam_T_g @ grasp.g_T_obj, part.vertices_mm))
    centre = cam.project(T.apply(pose.cam_T_g, np.zeros((1, 3))))[0]
    return float(np.max(np.linalg.norm(uv - centre, axis=1)))


def search_window(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, *, dtheta_deg: float) -> list[int]:
    """(u0, v0, u1, v1) pixels holding the part for every in-hand state of the range, plus a margin."""
    r = cell.in_hand_range
    lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
    for s in range_corners(r.dx_mm, r.dy_mm, dtheta_deg):
        uv = cell.camera.project(T.apply(pose.cam_T_g @ s.g_T_obj(grasp), part.vertices_mm))
        lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
    w, h = cell.camera.size
    u0, v0 = np.maximum(np.floor(lo) - WINDOW_MARGIN_PX, 0).astype(int)
    u1, v1 = np.minimum(np.ceil(hi) + WINDOW_MARGIN_PX, (w, h)).astype(int)
    return [int(u0), int(v0), int(u1), int(v1)]


def finger_mask(cell: Cell, pose: InspectionPose, grasp: Grasp, renderer: Renderer) -> np.ndarray:
    """(H, W) bool: the projected fingers plus a margin; model points there count as unseen."""
    fingers = finger_mesh(cell.gripper, grasp.gap_mm)
    result = renderer.render([RenderItem(fingers, pose.cam_T_g)], lighting=cell.lighting)
    mask = (result.face_id >= 0).astype(np.uint8)
    k = 2 * FINGER_MARGIN_PX + 1
    return cv2.dilate(mask, np.ones((k, k), np.uint8)).astype(bool)


def build_bundle(
    part: PartMesh,
    cell: Cell,
    grasp: Grasp,
    out: str | Path,
    *,
    pose_name: str | None = None,
    part_id: str | None = None,
    version: int = 1,
    cad_file: Path | None = None,
    hole_diameter_mm: float | dict | None = None,
) -> BuildReport:
    """Build and write a bundle; returns the report with per-stage timings (seconds)."""
    stages = {}
    t0 = time.perf_counter()
    pose = cell.pose(pose_name)
    CellScene(cell, part, grasp, pose).check_in_image(
        range_corners(cell.in_hand_range.dx_mm, cell.in_hand_range.dy_mm, cell.in_hand_range.dtheta_deg)
    )
    if not part.pins:
        raise UserError(f"{part.name}: no pins found; a bundle without pins would accept every part")
    pins = pins_with_limits(part, hole_diameter_mm)
    radius = _projected_radius_px(part, cell, pose, grasp)
    step = angle_step_deg(radius, level=COARSE_LEVEL)
    half = cell.in_hand_range.dtheta_deg + step
    n = int(np.ceil(half / step))
    angles = np.arange(-n, n + 1) * step
    with Renderer(cell.camera) as renderer:
        templates = build_templates(part, cell.camera, pose.cam_T_g, grasp.g_T_obj, angles,
                                    lighting=cell.lighting, renderer=renderer)
        stages["templates"] = time.perf_counter() - t0
        t = time.perf_counter()
        mask = finger_mask(cell, pose, grasp, renderer)
        stages["finger_mask"] = time.perf_counter() - t
        t = time.perf_counter()
        pins, inspection = build_pin_models(part, cell, pose, grasp, pins, renderer)
        stages["pin_models"] = time.perf_counter() - t
    window = search_window(part, cell, pose, grasp, dtheta_deg=cell.in_hand_range.dtheta_deg + step)

    t = time.perf_counter()
    part_id = part_id or part.name
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "part": {"id": part_id, "version": int(version), "name": part.name},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "tool_version": __version__,
        "cad": None if cad_file is None else {"file": Path(cad_file).name, "sha256": hashlib.sha256(Path(cad_file).read_bytes()).hexdigest()},
        "camera": cell.camera.to_dict(),
        "inspection_pose": {"name": pose.name, "cam_T_g": pose.cam_T_g.tolist()},
        "grasp": {
            "g_T_obj": grasp.g_T_obj.tolist(),
            "gap_mm": float(grasp.gap_mm),
            "tcp_T_g": None if cell.tcp_T_g is None else np.asarray(cell.tcp_T_g).tolist(),
        },
        "search": {
            "dx_mm": cell.in_hand_range.dx_mm,
            "dy_mm": cell.in_hand_range.dy_mm,
            "dtheta_deg": cell.in_hand_range.dtheta_deg,
            "angle_step_deg": step,
            "coarse_level": COARSE_LEVEL,
            "min_score": MIN_SCORE,
            "window": window,
        },
        "pins": pins,
        "inspection": inspection,
    }
    arrays = templates.arrays()
    arrays["finger_mask_bits"] = np.packbits(mask.ravel())
    path = write_bundle(out, manifest, arrays)
    stages["bundle"] = time.perf_counter() - t
    stages["total"] = time.perf_counter() - t0
    return BuildReport(bundle=path, part_id=part_id, version=int(version), pose=pose.name, stages_s=stages,
                       templates=len(angles), model_points=int(len(templates.points_obj)), angle_step_deg=step)
