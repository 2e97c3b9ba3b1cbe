"""Straight 2.54 mm pin headers, 1 or 2 rows of up to 40 positions.

Standard header: 0.64 mm square pins, a 2.5 mm plastic strip standing on the
board, a 3.0 mm tail below it and a 6.1 mm mating post with a pointed tip
above.  Only the tails are pins (labelled, bendable); the mating posts are
metal but part of the body, rigid with the plastic.  Positions run along +x,
the second row at y = -2.54; pins are numbered across the rows first
(1, 2 in the first column, as on an IDC header).
"""

from __future__ import annotations

from functools import partial

import numpy as np

from service.core.errors import UserError
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, PartMesh
from setup_tools.parts.assembly import PITCH, assemble, straight_leads
from setup_tools.parts.primitives import box, lathe, square_lead

SIDE = 0.64
PLASTIC_MM = 2.5
TAIL_MM = 3.0
POST_MM = 6.1
MAX_COLS = 40


def header(*, rows: int, cols: int) -> PartMesh:
    """A ``rows`` x ``cols`` header (rows 1 or 2, cols 1..40), named ``header_{rows}x{cols}``."""
    if isinstance(rows, bool) or not isinstance(rows, (int, np.integer)) or rows not in (1, 2):
        raise UserError(f"header: rows must be 1 or 2, got {rows!r}")
    if isinstance(cols, bool) or not isinstance(cols, (int, np.integer)) or not 1 <= cols <= MAX_COLS:
        raise UserError(f"header: cols must be a whole number 1..{MAX_COLS}, got {cols!r}")
    xy = np.array([(c * PITCH, -r * PITCH) for c in range(cols) for r in range(rows)])
    half = PITCH / 2
    lo, hi = (-half, -(rows - 1) * PITCH - half, 0.0), ((cols - 1) * PITCH + half, half, PLASTIC_MM)
    strip = box(lo, hi, material=PLASTIC, label=BODY)
    r = SIDE / np.sqrt(2)  # a square section as a 4-sided lathe turned by 45 deg
    top = PLASTIC_MM + POST_MM
    post_profile = [(0.0, PLASTIC_MM), (r, PLASTIC_MM), (r, top - 0.4), (r / 2, top), (0.0, top)]
    posts = [
        lathe(post_profile, segments=4, phase_deg=45.0, center=p, material=METAL, label=BODY, name="post") for p in xy
    ]
    bases = np.column_stack([xy, np.zeros(len(xy))])
    leads = straight_leads(bases, TAIL_MM, diameter_mm=SIDE, make=partial(square_lead, side=SIDE))
    return assemble(f"header_{rows}x{cols}", [strip, *posts], leads)
