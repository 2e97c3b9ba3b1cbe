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
from setup_tools.cad.mesh import PartMesh, Pin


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

    A pin's faces must not share vertices with other faces.  UserError for an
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
    vertices = part.vertices_mm.copy()
    normals = None if part.vertex_normals is None else part.vertex_normals.copy()
    pins = {p.index: p for p in part.pins}
    truths = []
    for b in bends:
        pin = pins[b.pin_index]
        moved = np.unique(part.faces[part.face_labels == pin.index])
        others = np.unique(part.faces[part.face_labels != pin.index])
        if np.intersect1d(moved, others).size:
            raise UserError(f"{part.name}: pin {pin.index} shares vertices with other faces; it cannot bend rigidly")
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
    return BentPart(mesh=mesh, nominal=part, bends=tuple(truths))
