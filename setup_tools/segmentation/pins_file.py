"""Pins given by hand (``pinspect-setup segment|build --pins pins.yaml``): the integrator's correction
where the network is wrong, or the truth where the CAD is odd.

Either the pins themselves (object frame of the CAD file as loaded, mm)::

    pins:
      - base_mm: [0.0, 0.0, 0.0]      # where the lead leaves the body
        tip_mm: [0.0, 0.0, -3.0]      # its free end
        diameter_mm: 0.64             # the lead's width (a square lead's side)
      - ...

or the STEP solids that are leads, by name (as loaded: the product name, ``'name [k]'``
for the k-th solid of a product) or 0-based index::

    solids: ["pin 1", "pin 2", 7]

(a pin is then the part of each solid below the other solids, as for the training labels:
``labels.lead_labels``).  Faces inside a pin's cylinder, or of its solid, are labelled that pin.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from service.core.config_schema import ConfigError, ListOf, Section, Value, load, positive
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, PartMesh, Pin
from setup_tools.segmentation.labels import lead_labels

PIN_SCHEMA = Section({
    "base_mm": Value("vector", length=3, doc="where the lead leaves the body, object frame, mm"),
    "tip_mm": Value("vector", length=3, doc="the lead's free end, object frame, mm"),
    "diameter_mm": Value("number", check=positive, doc="the lead's width (a square lead's side), mm"),
})
PINS_SCHEMA = Section({
    "pins": ListOf(PIN_SCHEMA, default=None, min_items=1, doc="the pins, in the order they are numbered"),
    "solids": ListOf(Value("any"), default=None, min_items=1, doc="STEP solids that are leads: names or 0-based indices"),
})
# How far (mm) a hand-given pin may lie outside the part's bounding box before it is taken for a frame or unit mistake.
OUTSIDE_MM = 1.0


def load_pins_file(path: str | Path, part: PartMesh, *, solid_names: tuple = ()) -> PartMesh:
    """``part`` with the pins of the file at ``path`` (see the module docstring): faces labelled BODY / pin k
    (metal), ``pins`` set.  ``solid_names``: one name per face group (``read_cad``'s ``group_names``), for
    solids given by name.  ConfigError (one line naming the file, line and key) for anything that does not fit.
    """
    data = load(path, PINS_SCHEMA)
    if (data["pins"] is None) == (data["solids"] is None):
        raise ConfigError(f"{path}: give either 'pins' (base_mm, tip_mm, diameter_mm each) or 'solids', not "
                          f"{'both' if data['pins'] else 'neither'}")
    if data["pins"] is not None:
        labels, pins = _from_pins(path, part, data["pins"])
    else:
        labels, pins = _from_solids(path, part, data["solids"], solid_names)
    return replace(part, face_labels=labels, face_materials=np.where(labels > BODY, METAL, PLASTIC), pins=pins)


def _from_pins(path, part: PartMesh, rows: list):
    lo, hi = part.bounds_mm() - [[OUTSIDE_MM], [-OUTSIDE_MM]]
    pins = []
    for k, row in enumerate(rows):
        base, tip = np.array(row["base_mm"]), np.array(row["tip_mm"])
        if np.linalg.norm(tip - base) < 1e-6:
            raise ConfigError(f"{path}: pins[{k}].tip_mm: equals base_mm - a pin needs a length")
        for key, point in (("base_mm", base), ("tip_mm", tip)):
            if np.any(point < lo) or np.any(point > hi):
                raise ConfigError(f"{path}: pins[{k}].{key}: {point.tolist()} lies outside the part "
                                  f"({np.round(lo + OUTSIDE_MM, 2).tolist()} .. {np.round(hi - OUTSIDE_MM, 2).tolist()} mm)"
                                  " - not the CAD file's frame, or not mm?")
        pins.append(Pin(k + 1, base, tip, row["diameter_mm"]))
    return pin_face_labels(part, pins), tuple(pins)


def pin_face_labels(part: PartMesh, pins) -> np.ndarray:
    """(F,) int32 BODY / pin k: the faces of ``part`` whose centre lies inside a pin's cylinder (the pins
    given by hand, or a bundle's pins on its CAD file)."""
    centre = part.vertices_mm[part.faces].mean(axis=1)
    labels = np.full(len(part.faces), BODY, dtype=np.int32)
    for pin in pins:
        labels[pin.holds(centre) & (labels == BODY)] = pin.index
    return labels


def _from_solids(path, part: PartMesh, solids: list, names: tuple):
    from setup_tools.segmentation.instances import pin_geometry

    if part.face_groups is None:
        raise ConfigError(f"{path}: solids: {part.name} has no solids (an STL or PLY mesh); give 'pins' instead")
    groups = int(part.face_groups.max()) + 1
    leads = []
    for k, solid in enumerate(solids):
        if isinstance(solid, int) and not isinstance(solid, bool):
            if not 0 <= solid < groups:
                raise ConfigError(f"{path}: solids[{k}]: no solid {solid} (the part has {groups}, 0..{groups - 1})")
            leads.append(solid)
        elif isinstance(solid, str) and solid in names:
            leads.append(names.index(solid))
        else:
            known = ", ".join(repr(n) for n in names[:6]) + (", ..." if len(names) > 6 else "")
            raise ConfigError(f"{path}: solids[{k}]: no solid named {solid!r} (known: {known or 'none'}; "
                              "or give a 0-based index)")
    face_instance, cut = lead_labels(part, leads)
    for k, g in enumerate(leads):
        if not np.any((part.face_groups == g) & (face_instance > 0)):
            raise ConfigError(f"{path}: solids[{k}]: no part of it lies below the other solids (z < {cut:.2f} mm) "
                              "- not a lead?")
    tri = part.vertices_mm[part.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    body = part.vertices_mm[np.unique(part.faces[face_instance == BODY])]
    body_centre = body.mean(axis=0) if len(body) else part.vertices_mm.mean(axis=0)
    pins = tuple(Pin(k, *pin_geometry(tri[face_instance == k], area[face_instance == k], body_centre))
                 for k in range(1, int(face_instance.max()) + 1))
    return face_instance, pins
