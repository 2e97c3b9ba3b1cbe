"""Pin models for the bundle: each pin's limit (hole clearance), how it looks in this cell, and the rule.

The device (service.pin_check) measures every pin against these; everything
here is derived from the part's own renders, so no cut-off is tuned by hand.
"""

from __future__ import annotations

import numpy as np

from service.errors import UserError
from service.pin_check import PinModel, calibrate_pin_look
from setup_tools.cell import Cell, InspectionPose
from setup_tools.grasp import Grasp
from setup_tools.mesh import PartMesh
from setup_tools.render import Renderer
from setup_tools.scene import CellScene
from setup_tools.sensor import FULL_SCALE_GREY

DEFAULT_CLEARANCE_MM = 0.4  # hole = pin + this when the integrator gives no hole diameter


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


def _pin_looks(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict],
               renderer: Renderer) -> list[dict]:
    """Each pin's bar polarity and apparent width, measured on a clean render in the fingers."""
    result = renderer.render(CellScene(cell, part, grasp, pose).items(part, grasp.g_T_obj), lighting=cell.lighting)
    image = result.gray * np.float32(FULL_SCALE_GREY)
    out = []
    for p in pins:
        polarity, width = calibrate_pin_look(image, cell.camera, pose.cam_T_g @ grasp.g_T_obj, PinModel.from_manifest(p))
        out.append({**p, "bar_polarity": polarity, "bar_width_mm": width})
    return out


def build_pin_models(part: PartMesh, cell: Cell, pose: InspectionPose, grasp: Grasp, pins: list[dict],
                     renderer: Renderer) -> tuple[list[dict], dict]:
    """(pins with their look, the manifest's ``inspection`` section: method and rule)."""
    pins = _pin_looks(part, cell, pose, grasp, pins, renderer)
    return pins, {"method": "metric", "rule": "reject when a pin tip deviates more than (hole - pin) / 2"}
