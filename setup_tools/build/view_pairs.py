"""Two inspection views: the pair of candidate poses that sees every pin and best covers the bend directions.

One view measures a tip's deviation only across its line of sight (``service.vision.pins.circle``);
a second view whose line of sight is turned about the pin measures it along a second direction.  A
pair is ranked by (1) its worst pin's visibility in the worse of its two views (every pin must be
seen whole in both: a pin one view cannot see is measured along one direction only), (2) the worst
pin's separation of its two measuring directions (90 deg covers every bend direction equally; the
vector's uncertainty grows as 1 / sin of it), (3) the smaller of the two pin images.  Ties within
``TIE_VISIBLE`` and ``TIE_SEPARATION_DEG`` fall to the next key, then the cell's order (with every pose
fully visible, 0.97 and up, the visibilities tie).  The chosen pair's pin models
give the circle rule's guard band (``circle.vector_bound`` of the two views' guard bands); a pair
leaving a pin under half its allowed deviation is passed over for the next, as a single pose is.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from service.vision.pins.circle import separation_deg, vector_bound
from service.vision.pins.model import PinModel
from service.vision.pins.stations import deviation_directions
from setup_tools.build.pin_quality import POOR_ACCEPT_SHARE
from setup_tools.cad.mesh import PartMesh
from setup_tools.cell.description import Cell
from setup_tools.cell.grasp import Grasp

TIE_SEPARATION_DEG = 5.0
TIE_VISIBLE = 0.05  # pairs whose worst pin visibility falls in the same 5 % step tie on it


@dataclass(frozen=True)
class ViewPair:
    """Two candidate poses: worst pin visibility over both, worst pin's direction separation (deg), the
    smaller pin image (px); after the pin models: the circle rule's guard band and accept share."""

    names: tuple
    visible: float
    separation_deg: float
    pin_image_px: float
    vector_guard_band_mm: float | None = None
    accept_share: float | None = None

    @property
    def poor(self) -> bool:
        return self.accept_share is None or self.accept_share < POOR_ACCEPT_SHARE

    def to_dict(self) -> dict:
        return {"views": list(self.names), "worst_visible": round(self.visible, 4),
                "separation_deg": round(self.separation_deg, 2), "pin_image_px": round(self.pin_image_px, 1),
                "vector_guard_band_mm": None if self.vector_guard_band_mm is None else round(self.vector_guard_band_mm, 4),
                "accept_share": None if self.accept_share is None else round(self.accept_share, 4)}


def pin_separations(part: PartMesh, cell: Cell, grasp: Grasp, names: tuple) -> dict:
    """{pin index: separation (deg) of its measuring directions in the views ``names``} at the nominal grasp."""
    pins = [_model(p) for p in part.pins]
    dirs = [deviation_directions(cell.camera, cell.pose(n).cam_T_g @ grasp.g_T_obj, pins) for n in names]
    return {p.index: separation_deg(np.stack([d[k] for d in dirs]), p.tip_mm - p.base_mm) for k, p in enumerate(pins)}


def _model(pin) -> PinModel:
    return PinModel(pin.index, np.asarray(pin.base_mm, float), np.asarray(pin.tip_mm, float), pin.diameter_mm, 1.0)


def rank_pairs(candidates, part: PartMesh, cell: Cell, grasp: Grasp, *, fully_visible: float) -> list[ViewPair]:
    """Every pair of candidates that keep the part in the image, best first (see the module docstring)."""
    seen = [c for c in candidates if c.status != "out_of_image"]
    pairs = []
    for a, b in itertools.combinations(seen, 2):
        vis = {p.index: p.visible for p in a.pins}
        worst = min(min(vis[p.index], p.visible) for p in b.pins)
        sep = min(pin_separations(part, cell, grasp, (a.name, b.name)).values())
        pairs.append(ViewPair((a.name, b.name), worst, sep, min(a.pin_image_px, b.pin_image_px)))
    order = {c.name: i for i, c in enumerate(candidates)}

    def key(p: ViewPair):
        return (-np.floor(min(p.visible, fully_visible) / TIE_VISIBLE + 1e-9), -np.floor(p.separation_deg / TIE_SEPARATION_DEG),
                -p.pin_image_px,
                order[p.names[0]], order[p.names[1]])

    return sorted(pairs, key=key)


def pair_quality(pair: ViewPair, qualities: dict, part: PartMesh, cell: Cell, grasp: Grasp) -> ViewPair:
    """``pair`` with the circle rule's guard band (worst pin) and accept share from its views' predicted
    pin qualities (``qualities``: {pose name: PoseQuality})."""
    qa, qb = (qualities[n] for n in pair.names)
    if not qa.pins or not qb.pins:
        return replace(pair, vector_guard_band_mm=None, accept_share=float("-inf"))
    pins = {p.index: _model(p) for p in part.pins}
    dirs = [dict(zip(pins, deviation_directions(cell.camera, cell.pose(n).cam_T_g @ grasp.g_T_obj, list(pins.values()))))
            for n in pair.names]
    guard = max(vector_bound(np.stack([dirs[0][k], dirs[1][k]]), [qa.guard_band_mm, qb.guard_band_mm],
                             pins[k].tip_mm - pins[k].base_mm) for k in pins)
    share = min((p.allowed_mm - guard) / p.allowed_mm for p in qa.pins)
    return replace(pair, vector_guard_band_mm=guard, accept_share=share)
