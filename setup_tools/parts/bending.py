"""Bent pins: each chosen lead turned rigidly about its base, and the truth the inspection is scored on.

Geometry of one bend (object frame, mm).  ``a`` is the pin's unit axis
(base -> tip, (0, 0, -1) for a straight pin).  The bend direction is measured
in the plane perpendicular to ``a``:

    e0 = obj +x projected onto that plane (obj +y where a is parallel to x, within 1e-6 rad)
    e90 = e0 x a
    d(direction) = cos(direction) e0 + sin(direction) e90

For a straight pin (a = -z) e0 = +x and e90 = +y: 0 deg moves the tip towards
+x, 90 deg towards +y, counter-clockwise as seen from above the board.  The
lead turns by ``angle`` about ``a x d`` through the base, so its new axis is
``cos(angle) a + sin(angle) d``: the tip of a lead of length L moves by
``L ((cos(angle) - 1) a + sin(angle) d)``, ``L sin(angle)`` of it sideways.
Angles are degrees here at the interface, radians inside.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from service.core import transforms as T
from service.core.errors import UserError
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, PartMesh, Pin

# A corner this close to a pin's base plane counts as on it (a body bottom drawn there is not cut).
_BASE_TOLERANCE_MM = 1e-6


@dataclass(frozen=True)
class PinBend:
    """A commanded bend: pin ``pin_index`` tilted by ``angle_deg`` in [0, 90), tip moving towards ``direction_deg``."""

    pin_index: int
    angle_deg: float
    direction_deg: float


@dataclass(frozen=True)
class BendTruth:
    """What one bend did to its pin's tip (mm, object frame; plain floats, ready for JSON)."""

    pin_index: int
    angle_deg: float
    direction_deg: float
    tip_displacement_mm: tuple  # (3,): bent tip - nominal tip
    tip_deviation_mm: float  # lateral: the bent tip's distance from the nominal axis line, L sin(angle)


@dataclass(frozen=True)
class BentPart:
    """The bent mesh (pins' ``tip_mm`` updated), the straight part it came from, and one truth per bend."""

    mesh: PartMesh
    nominal: PartMesh
    bends: tuple  # of BendTruth, in the order commanded

    @property
    def nominal_pins(self) -> tuple:
        return self.nominal.pins


def bend_direction(axis, direction_rad: float) -> np.ndarray:
    """Unit vector (3,) perpendicular to ``axis`` at ``direction_rad`` from e0 (see the module docstring)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    for ref in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        e0 = ref - a * (ref @ a)
        if np.linalg.norm(e0) > 1e-6:
            break
    e0 /= np.linalg.norm(e0)
    return np.cos(direction_rad) * e0 + np.sin(direction_rad) * np.cross(e0, a)


def bend_transform(pin: Pin, angle_rad: float, direction_rad: float) -> np.ndarray:
    """4x4 obj_T_obj turning the lead rigidly about its base so that its tip moves towards the direction."""
    a = pin.axis
    d = bend_direction(a, direction_rad)
    base = np.asarray(pin.base_mm, dtype=np.float64)
    return T.translation(*base) @ T.rotation(np.cross(a, d), angle_rad) @ T.translation(*-base)


def bend_pins(part: PartMesh, bends: Sequence[PinBend]) -> BentPart:
    """``part`` with each commanded pin bent (vertices and normals of its faces moved rigidly).

    A pin whose faces share vertices with other faces (a vendor's merged mesh) is first freed from the
    body (:func:`free_leads`), so ``mesh`` may have more faces than ``part``.  UserError for an
    unknown pin, a pin bent twice, or an angle outside [0, 90) deg.
    """
    known = {p.index for p in part.pins}
    seen = set()
    for b in bends:
        if not isinstance(b, PinBend):
            raise ValueError(f"bends must be PinBend, got {type(b).__name__}")
        if b.pin_index not in known:
            raise UserError(f"{part.name}: no pin {b.pin_index} to bend (pins: {sorted(known)})")
        if b.pin_index in seen:
            raise UserError(f"{part.name}: pin {b.pin_index} is bent twice")
        seen.add(b.pin_index)
        if not (np.isfinite(b.angle_deg) and 0.0 <= b.angle_deg < 90.0) or not np.isfinite(b.direction_deg):
            raise UserError(
                f"{part.name}: pin {b.pin_index}: bend angle must be in [0, 90) deg and the direction finite, "
                f"got angle {b.angle_deg}, direction {b.direction_deg}"
            )
    nominal = part
    part = free_leads(part, [b.pin_index for b in bends])
    vertices = part.vertices_mm.copy()
    normals = None if part.vertex_normals is None else part.vertex_normals.copy()
    pins = {p.index: p for p in part.pins}
    truths = []
    for b in bends:
        pin = pins[b.pin_index]
        moved = np.unique(part.faces[part.face_labels == pin.index])
        t = bend_transform(pin, np.radians(b.angle_deg), np.radians(b.direction_deg))
        vertices[moved] = T.apply(t, vertices[moved])
        if normals is not None:
            normals[moved] = T.rotate_vectors(t, normals[moved])
        tip = T.apply(t, pin.tip_mm[None])[0]
        pins[pin.index] = replace(pin, tip_mm=tip)
        truths.append(
            BendTruth(
                pin_index=int(pin.index),
                angle_deg=float(b.angle_deg),
                direction_deg=float(b.direction_deg),
                tip_displacement_mm=tuple(float(x) for x in tip - pin.tip_mm),
                tip_deviation_mm=pin.length_mm * float(np.sin(np.radians(b.angle_deg))),
            )
        )
    mesh = replace(part, vertices_mm=vertices, vertex_normals=normals, pins=tuple(pins[p.index] for p in part.pins))
    return BentPart(mesh=mesh, nominal=nominal, bends=tuple(truths))


def free_leads(part: PartMesh, indices: Sequence[int]) -> PartMesh:
    """``part`` with each pin of ``indices`` that is tied to the body cut free of it at its base, so that it
    can turn rigidly; ``part`` itself where none is (a procedural part's leads are solids of their own).

    A vendor's mesh is one skin: a lead's faces share their vertices with the body's, and one long side
    triangle may run from the tip into the body (its centre outside the lead, so labelled body).  So the
    faces near the lead that cross the plane through its base square to the axis are cut along it; every
    piece whose centre lies in the lead's cylinder below that plane (``Pin.holds``) is the pin's, the pin's
    other pieces the body's; then the pin's faces get copies of the vertices they share.  Positions and
    normals are unchanged: straight, it renders the same.
    """
    for pin in (p for p in part.pins if p.index in set(indices)):
        mine = part.face_labels == pin.index
        height = (part.vertices_mm - pin.base_mm) @ pin.axis - _BASE_TOLERANCE_MM
        side = height[part.faces] > 0.0
        near = pin.holds(part.vertices_mm, margin_mm=pin.diameter_mm)[part.faces].any(axis=1) | mine
        crossing = near & side.any(axis=1) & ~side.all(axis=1)
        on_lead = pin.holds(part.vertices_mm) & (height > 0.0)
        shared = np.intersect1d(np.unique(part.faces[mine]), np.unique(part.faces[~mine]))
        if not shared.size and not on_lead[part.faces[~mine]].any():
            continue
        part = _cut(part, np.flatnonzero(crossing), height)
        centre = part.vertices_mm[part.faces].mean(axis=1)
        was_mine = part.face_labels == pin.index
        ours = pin.holds(centre) & ((centre - pin.base_mm) @ pin.axis > _BASE_TOLERANCE_MM)
        ours &= was_mine | (part.face_labels == BODY)
        labels = np.where(ours, pin.index, np.where(was_mine, BODY, part.face_labels))
        materials = np.where(ours, METAL, np.where(was_mine, PLASTIC, part.face_materials))
        part = _own_vertices(replace(part, face_labels=labels, face_materials=materials), ours)
    return part


def _cut(part: PartMesh, cut: np.ndarray, height: np.ndarray) -> PartMesh:
    """``part`` with the faces ``cut`` (indices; each with corners on both sides of ``height`` (V,) = 0) cut
    in three along that level: the lone corner's triangle and the other side's two, the winding kept, one
    new vertex per cut edge (shared by the faces on either side of it), its normal interpolated."""
    f = part.faces[cut]
    side = height[f] > 0.0
    lone = np.argmax(side != (side.sum(axis=1, keepdims=True) >= 2), axis=1)  # the corner unlike the other two
    rows = np.arange(len(f))
    a, b, c = f[rows, lone], f[rows, (lone + 1) % 3], f[rows, (lone + 2) % 3]
    edges = np.concatenate([np.stack([a, b], axis=1), np.stack([a, c], axis=1)])
    keys, new = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
    new = new.reshape(-1) + len(part.vertices_mm)
    p, q = new[: len(f)], new[len(f):]
    t = height[keys[:, 0]] / (height[keys[:, 0]] - height[keys[:, 1]])
    vertices = np.concatenate([part.vertices_mm, part.vertices_mm[keys[:, 0]] + t[:, None] * (
        part.vertices_mm[keys[:, 1]] - part.vertices_mm[keys[:, 0]])])
    normals = part.vertex_normals
    if normals is not None:
        n = normals[keys[:, 0]] + t[:, None] * (normals[keys[:, 1]] - normals[keys[:, 0]])
        normals = np.concatenate([normals, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)])
    keep = np.setdiff1d(np.arange(len(part.faces)), cut)
    faces = np.concatenate([part.faces[keep], np.stack([a, p, q], axis=1), np.stack([p, b, c], axis=1),
                            np.stack([p, c, q], axis=1)])
    source = np.concatenate([keep, cut, cut, cut])
    return replace(part, vertices_mm=vertices, faces=faces, vertex_normals=normals,
                   face_labels=part.face_labels[source], face_materials=part.face_materials[source],
                   face_groups=None if part.face_groups is None else part.face_groups[source])


def _own_vertices(part: PartMesh, mine: np.ndarray) -> PartMesh:
    """``part`` with the faces ``mine`` (F,) bool on copies of the vertices they share with the others."""
    shared = np.intersect1d(np.unique(part.faces[mine]), np.unique(part.faces[~mine]))
    remap = np.arange(len(part.vertices_mm))
    remap[shared] = len(part.vertices_mm) + np.arange(len(shared))
    faces = part.faces.copy()
    faces[mine] = remap[faces[mine]]
    normals = None if part.vertex_normals is None else np.concatenate([part.vertex_normals, part.vertex_normals[shared]])
    return replace(part, vertices_mm=np.concatenate([part.vertices_mm, part.vertices_mm[shared]]), faces=faces,
                   vertex_normals=normals)
