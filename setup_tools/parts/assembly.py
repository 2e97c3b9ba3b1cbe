"""Putting a procedural part together: body pieces, one solid per lead, and the pin truth.

Object frame (KiCad 3-D model convention, mm): the board top is z = 0, the
body sits above it, the leads hang straight down along -z.  Pin 1 is at the
origin and a row of pins runs along +x.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from service.core.errors import UserError
from setup_tools.cad.mesh import BODY, PartMesh, Pin, concatenate

DOWN = np.array([0.0, 0.0, -1.0])
PITCH = 2.54  # the 0.1 inch grid


def straight_leads(
    bases, lengths_mm, *, diameter_mm: float, make: Callable[..., PartMesh]
) -> list[tuple[PartMesh, Pin]]:
    """Leads numbered 1..N in the order of ``bases`` (N, 3), each hanging ``lengths_mm[i]`` down from its base.

    ``make(base=, length=, label=)`` builds one lead's solid; ``diameter_mm``
    is its width for the pin truth (the narrow tail of a shouldered lead).
    """
    bases = np.asarray(bases, dtype=np.float64).reshape(-1, 3)
    lengths = np.broadcast_to(np.asarray(lengths_mm, dtype=np.float64), (len(bases),))
    return [
        (make(base=b, length=length, label=i), Pin(i, b.copy(), b + length * DOWN, float(diameter_mm)))
        for i, (b, length) in enumerate(zip(bases, lengths), start=1)
    ]


def assemble(name: str, body: Sequence[PartMesh], leads: Sequence[tuple[PartMesh, Pin]]) -> PartMesh:
    """One part: ``body`` pieces (label BODY, one solid id 0) and ``leads`` (piece labelled k, solid id k, truth)."""
    for piece in body:
        if np.any(piece.face_labels != BODY):
            raise ValueError(f"{name}: body piece '{piece.name}' has faces not labelled BODY")
    for k, (piece, pin) in enumerate(leads, start=1):
        if pin.index != k or np.any(piece.face_labels != k):
            raise ValueError(f"{name}: lead {k} is labelled {np.unique(piece.face_labels).tolist()}, pin {pin.index}")
    part = concatenate(name, [*body, *(piece for piece, _ in leads)], pins=[pin for _, pin in leads])
    return replace(part, face_groups=np.maximum(part.face_labels, BODY))

def lead_lengths(value, count: int, *, part: str) -> tuple[float, ...]:
    """A user's ``lead_lengths_mm`` option: ``count`` finite positive lengths, or UserError."""
    try:
        lengths = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise UserError(f"{part}: lead_lengths_mm must be {count} numbers (mm), got {value!r}") from None
    if len(lengths) != count or not all(np.isfinite(x) and x > 0 for x in lengths):
        raise UserError(f"{part}: lead_lengths_mm must be {count} positive lengths (mm), got {value!r}")
    return lengths
