"""A part in the fingers in front of the camera: the in-hand state, and what goes to the renderer.

In-hand state on the grasp manifold (DESIGN: frames):
``g_T_obj = Trans(dx, dy, 0) @ Rot_z(dtheta) @ Tilt @ g_T_obj_nominal``; the tilt (a
rotation about an axis in the grasp plane, at the grasp origin) deliberately
violates the stable-grasp model and is zero unless a set asks for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from service.core import transforms as T
from service.core.errors import UserError
from setup_tools.cad.mesh import PartMesh
from setup_tools.cell.description import Cell, InspectionPose
from setup_tools.cell.grasp import Grasp, finger_mesh
from setup_tools.sim.render import RenderItem

PART_ITEM = 0
FINGERS_ITEM = 1


@dataclass(frozen=True)
class InHandState:
    """Offset from the nominal grasp: mm and degrees (interface units)."""

    dx_mm: float = 0.0
    dy_mm: float = 0.0
    dtheta_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_axis_deg: float = 0.0  # direction of the tilt axis in the grasp x-y plane, from g's x axis

    def g_T_obj(self, grasp: Grasp) -> np.ndarray:
        a = np.radians(self.tilt_axis_deg)
        tilt = T.rotation((np.cos(a), np.sin(a), 0.0), np.radians(self.tilt_deg)) if self.tilt_deg else np.eye(4)
        return T.in_hand_offset(self.dx_mm, self.dy_mm, np.radians(self.dtheta_deg)) @ tilt @ grasp.g_T_obj

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


class CellScene:
    """The fixed parts of a scene (camera pose, fingers) for one part, grasp and inspection pose."""

    def __init__(self, cell: Cell, part: PartMesh, grasp: Grasp, pose: InspectionPose):
        self.cell = cell
        self.part = part
        self.grasp = grasp
        self.pose = pose
        self.fingers = finger_mesh(cell.gripper, grasp.gap_mm)

    def items(self, part: PartMesh, g_T_obj: np.ndarray) -> list[RenderItem]:
        """Render items: [part (possibly with bent pins), fingers]."""
        cam_T_g = self.pose.cam_T_g
        return [RenderItem(part, cam_T_g @ g_T_obj), RenderItem(self.fingers, cam_T_g)]

    def check_in_image(self, states: list[InHandState], *, margin_px: float = 2.0) -> None:
        """Refuse (UserError) a set-up where the part leaves the image for any of ``states``."""
        cam = self.cell.camera
        for s in states:
            p = T.apply(self.pose.cam_T_g @ s.g_T_obj(self.grasp), self.part.vertices_mm)
            if np.any(p[:, 2] <= 1.0):
                raise UserError(f"grasp {self.grasp.source}: part lies behind the camera in pose '{self.pose.name}'")
            uv = cam.project(p)
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if lo[0] < margin_px or lo[1] < margin_px or hi[0] > cam.width - 1 - margin_px or hi[1] > cam.height - 1 - margin_px:
                raise UserError(
                    f"grasp {self.grasp.source}: part leaves the {cam.width}x{cam.height} image in pose "
                    f"'{self.pose.name}' at offset dx={s.dx_mm:+.2f} mm dy={s.dy_mm:+.2f} mm "
                    f"dtheta={s.dtheta_deg:+.1f} deg (spans u {lo[0]:.0f}..{hi[0]:.0f}, v {lo[1]:.0f}..{hi[1]:.0f})"
                )


def turn_camera(pose: InspectionPose, azimuth_deg: float, elevation_deg: float) -> InspectionPose:
    """``pose`` with its camera turned (``turned_view``): a real camera a few degrees off its calibrated pose,
    the part still in view; nothing the set-up knows moves with it."""
    return replace(pose, cam_T_g=turned_view(pose.cam_T_g, azimuth_deg, elevation_deg))


def turned_view(cam_T_g: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """``cam_T_g`` of the camera turned about the centre of its view (the grasp origin) by ``azimuth_deg``
    (about the camera's y axis) and ``elevation_deg`` (about its x axis)."""
    centre = cam_T_g[:3, 3]
    turn = T.rot_y(np.radians(azimuth_deg)) @ T.rot_x(np.radians(elevation_deg))
    return T.translation(*centre) @ T.invert(turn) @ T.translation(*-centre) @ cam_T_g


def range_corners(dx_mm: float, dy_mm: float, dtheta_deg: float) -> list[InHandState]:
    """The extreme in-hand states of a +- range (for checking that every frame stays in view)."""
    return [
        InHandState(sx * dx_mm, sy * dy_mm, st * dtheta_deg)
        for sx in (-1, 1)
        for sy in (-1, 1)
        for st in (-1, 0, 1)
    ]
