"""The device's inspection run over a folder's frames: what each frame reads, pin by pin."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from service.bundle.archive import Bundle
from service.vision.pins.model import inspection_crop
from service.vision.pins.tip_ends import tip_ends
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.commission.frames import Frame

FIND_MIN_SCORE = 0.35  # the score a frame must reach to be found while commissioning (the bundle's may be higher)


@dataclass(frozen=True)
class Reading:
    """One frame as the inspection read it: found?, score, and per inspected pin (signed tip deviation,
    tilt against the others at the tip, |deviation| as judged; where the pin was observable) and per pin
    whose tip end the frame shows, where it ends along the pin against the pose (``pins.tip_ends``), mm."""

    name: str
    code: ResultCode
    score: float
    g_T_obj: np.ndarray | None
    signed: dict = field(default_factory=dict)
    relative: dict = field(default_factory=dict)
    deviation: dict = field(default_factory=dict)
    message: str = ""
    along: dict = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return self.g_T_obj is not None


def read_all(inspector: Inspector, frames: list[Frame]) -> list[Reading]:
    """Every frame's first view through the device's inspection."""
    out = []
    for f in frames:
        r = inspector.inspect(f.images[0])
        signed, relative, deviation = {}, {}, {}
        for p in r.pins:
            if p.observable and p.tip_deviation_mm is not None:
                signed[p.index], relative[p.index] = p.scores["signed_mm"], p.scores["relative_mm"]
                deviation[p.index] = p.tip_deviation_mm
        pose = None if r.g_T_obj is None else np.reshape(r.g_T_obj, (4, 4))
        along = {} if pose is None else _tip_ends(inspector, f.images[0], pose)
        out.append(Reading(f.name, r.code, float(r.match_score), pose, signed, relative, deviation, r.message, along))
    return out


def _tip_ends(inspector: Inspector, image: np.ndarray, g_T_obj: np.ndarray) -> dict:
    """``pins.tip_ends`` of the inspected pins at the found pose, on the crop the pin check takes."""
    model = inspector.model
    cam_T_obj = model.cam_T_g @ g_T_obj
    pins = [p for p in inspector.pins if p.inspect]
    crop = inspection_crop(image, model.camera, cam_T_obj, pins, unseen=model.finger_mask, body=inspector.body)
    return tip_ends(crop, model.camera, cam_T_obj, pins)


def with_manifest(bundle: Bundle, manifest: dict) -> Bundle:
    """``bundle`` with ``manifest`` (what commissioning tries before it writes anything)."""
    return replace(bundle, manifest=manifest)


def lenient(manifest: dict) -> dict:
    """The manifest with the finding score lowered to ``FIND_MIN_SCORE`` (never raised)."""
    m = copy.deepcopy(manifest)
    m["search"]["min_score"] = min(m["search"]["min_score"], FIND_MIN_SCORE)
    return m
