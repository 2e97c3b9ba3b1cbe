"""The nominal grasp ``g_T_obj`` of a part and the finger geometry it implies.

Grasp frame ``g``: origin at the centre between the two contact pads, z = the
finger closing axis, y = towards the palm (the pins point along -y, away from
the gripper), x = y cross z.  The automatic grasp (for parts in the KiCad
convention: body above z = 0, leads along -z) closes the fingers across the
body's thinner horizontal direction, so that a camera looking along the closing
axis sees the pin rows side by side, and puts the pad centre at the body's
middle height but never so low that the pads reach below the body.

A grasp file (YAML) gives ``g_T_obj`` (4x4, mm) and optionally ``gap_mm``
(finger opening; default: the part's width along the closing axis at the pads).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core import transforms as T
from service.core.config_schema import ConfigError, Section, Value, load, positive
from setup_tools.cad.mesh import BODY, FINGER, UNLABELLED, PartMesh, concatenate
from setup_tools.cell.description import GripperSpec

GRASP_SCHEMA = Section(
    {
        "g_T_obj": Value("matrix", doc="nominal in-hand pose of the part: object frame -> grasp frame, 4x4, mm", length=4),
        "gap_mm": Value("number", None, "finger opening at the contact, mm (default: measured from the part)", check=positive),
    }
)


@dataclass(frozen=True)
class Grasp:
    """Nominal in-hand pose and finger opening."""

    g_T_obj: np.ndarray
    gap_mm: float
    source: str = "automatic"

    def to_dict(self) -> dict:
        return {"g_T_obj": self.g_T_obj.tolist(), "gap_mm": float(self.gap_mm), "source": self.source}


def _body_vertices(part: PartMesh) -> np.ndarray:
    """Vertices of the body (labelled), or of everything above the board plane (unlabelled CAD)."""
    labels = part.face_labels
    if np.any(labels == BODY):
        faces = part.faces[labels == BODY]
    elif np.all(labels == UNLABELLED):
        faces = part.faces
    else:
        faces = part.faces[labels <= BODY]
    v = part.vertices_mm[np.unique(faces)]
    if np.all(labels == UNLABELLED):
        above = v[v[:, 2] >= 0]
        v = above if len(above) >= 4 else v
    return v


def default_grasp(part: PartMesh, gripper: GripperSpec) -> Grasp:
    """The automatic grasp (see the module docstring), found in the frame of the part's pins (``pins_frame``)
    where the file is placed otherwise than KiCad draws parts, and given in the file's own frame."""
    f_T_obj = pins_frame(part)
    if f_T_obj is None:
        return _kicad_frame_grasp(part, gripper)
    grasp = _kicad_frame_grasp(part.transformed(f_T_obj), gripper)
    return Grasp(g_T_obj=grasp.g_T_obj @ f_T_obj, gap_mm=grasp.gap_mm, source=grasp.source)


def pins_frame(part: PartMesh, *, tol_deg: float = 1.0) -> np.ndarray | None:
    """f_T_obj (4x4): the frame KiCad would draw ``part`` in, from its pins: leads along -z, their bases at
    z = 0, the long direction of their footprint along x; None where the file's own frame is that one
    already (within ``tol_deg``), or where the part has no pins to go by.  A vendor file turned or moved
    anyhow (its frame found by the segmentation) is grasped as its KiCad twin would be."""
    if not part.pins:
        return None
    axis = np.mean([p.axis for p in part.pins], axis=0)
    up = -axis / np.linalg.norm(axis)
    bases = np.array([p.base_mm for p in part.pins])
    flat = (bases - bases.mean(axis=0)) - np.outer((bases - bases.mean(axis=0)) @ up, up)
    if len(bases) > 1 and np.linalg.norm(flat) > 1e-6:
        x = np.linalg.eigh(flat.T @ flat)[1][:, -1]  # the footprint's long direction
    else:
        x = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = x - (x @ up) * up
    x /= np.linalg.norm(x)
    cos_tol = np.cos(np.radians(tol_deg))
    if up[2] > cos_tol and max(abs(x[0]), abs(x[1])) > cos_tol:
        return None
    rows = np.stack([x, np.cross(up, x), up])
    f_T_obj = np.eye(4)
    f_T_obj[:3, :3] = rows
    f_T_obj[:3, 3] = -rows @ bases.mean(axis=0)
    return f_T_obj


def _kicad_frame_grasp(part: PartMesh, gripper: GripperSpec) -> Grasp:
    """The automatic grasp for a part whose leads point along the object's -z (KiCad convention)."""
    body = _body_vertices(part)
    lo, hi = body.min(axis=0), body.max(axis=0)
    extent = hi - lo
    # close across the direction the pins spread least, so that a camera looking along the closing
    # axis sees them side by side; without a preference, across the thinner body direction
    close_axis = 0 if extent[0] < extent[1] - 1e-6 else 1
    if part.pins:
        bases = np.array([p.base_mm for p in part.pins])
        spread = bases.max(axis=0) - bases.min(axis=0)
        if abs(spread[0] - spread[1]) > 1e-6:
            close_axis = 0 if spread[0] < spread[1] else 1
    z_close = np.zeros(3)
    z_close[close_axis] = 1.0
    y_up = np.array([0.0, 0.0, 1.0])
    x_axis = np.cross(y_up, z_close)
    g_R_obj = np.stack([x_axis, y_up, z_close])  # rows: g axes in object coordinates

    pad_half = gripper.pad_height_mm / 2
    centre_z = max((lo[2] + hi[2]) / 2, lo[2] + pad_half)
    centre_z = min(centre_z, hi[2]) if hi[2] - lo[2] < gripper.pad_height_mm else centre_z
    origin = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, centre_z])
    g_T_obj = np.eye(4)
    g_T_obj[:3, :3] = g_R_obj
    g_T_obj[:3, 3] = -g_R_obj @ origin
    return Grasp(g_T_obj=g_T_obj, gap_mm=contact_gap(part, g_T_obj, gripper), source="automatic")


def contact_gap(part: PartMesh, g_T_obj: np.ndarray, gripper: GripperSpec) -> float:
    """Width of the part along the closing axis where the pads touch it (body vertices in the pad band)."""
    v = T.apply(g_T_obj, _body_vertices(part))
    pad_half = gripper.pad_height_mm / 2
    band = v[(np.abs(v[:, 1]) <= pad_half) & (np.abs(v[:, 0]) <= gripper.finger_width_mm / 2)]
    if len(band) == 0:
        band = v
    return float(2 * np.max(np.abs(band[:, 2])))


def load_grasp(path: str | Path, part: PartMesh, gripper: GripperSpec) -> Grasp:
    """Read a grasp file (see module docstring); ``gap_mm`` defaults to the measured contact width."""
    d = load(path, GRASP_SCHEMA)
    g_T_obj = np.asarray(d["g_T_obj"], dtype=np.float64)
    if not T.is_rigid(g_T_obj, atol=1e-4):
        raise ConfigError(f"{path}: g_T_obj: not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
    gap = d["gap_mm"] if d["gap_mm"] is not None else contact_gap(part, g_T_obj, gripper)
    return Grasp(g_T_obj=g_T_obj, gap_mm=gap, source=str(path))


def finger_mesh(gripper: GripperSpec, gap_mm: float) -> PartMesh:
    """Both fingers in the grasp frame (mm): pads at z = +-gap/2, reaching pad_height/2 below the origin."""
    if gripper.finger_cad is not None:
        from setup_tools.cad.loading import load_cad

        one = load_cad(gripper.finger_cad)
        one = PartMesh("finger", one.vertices_mm, one.faces, np.full(len(one.faces), UNLABELLED),
                       np.full(len(one.faces), FINGER), one.vertex_normals)
    else:
        from setup_tools.parts.primitives import box

        w, t, length = gripper.finger_width_mm, gripper.finger_thickness_mm, gripper.finger_length_mm
        bottom = -gripper.pad_height_mm / 2
        one = box(
            (-w / 2, bottom, 0.0), (w / 2, bottom + length, t), material=FINGER, label=UNLABELLED
        )
    near = T.translation(0, 0, -gap_mm / 2) @ T.rot_y(np.pi)  # mirrored onto the camera-side (-z) pad
    far = T.translation(0, 0, gap_mm / 2)
    return concatenate("fingers", [one.transformed(far), one.transformed(near)])
