"""The paper's four pin scores at the refined pose (Hagelskjaer & Kraft, Sec. III-C), per pin, 0..1,
reported beside the metric verdict (``service.vision.pins.metric``), never part of it.

A straight pin scores near 1 on all four; a bent one leaves its straight model where the image has
background.  The bundle's cut-offs for them come from the set-up (``setup_tools.build.pin_models``).
Adding a score is one module with ``NAME`` and ``score(view)`` (see ``pin_view``), listed here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from service.core.camera_model import CameraModel
from service.vision.pins import distance, edge_overlay, gradient, intensity
from service.vision.pins.model import Crop, PinModel
from service.vision.pins.pin_view import PinView
from service.vision.result import PinVerdict

SCORE_METHODS = (gradient, intensity, edge_overlay, distance)
METHODS = tuple(m.NAME for m in SCORE_METHODS)
_ON_EDGE_POINTS = {gradient.NAME, edge_overlay.NAME, distance.NAME}


def score_pins(crop: Crop, camera: CameraModel, cam_T_obj: np.ndarray, pins: list[PinModel],
               edges: dict) -> dict[int, dict]:
    """{pin index: {method: score or None, "edge_points": n}} for ``pins`` in the smoothed ``crop``.

    edges : {pin index: (points_obj (N, 3), tangents_obj (N, 3))}, the pin's model edge points
    (object frame, mm) with their tangents; a pin without them gets only the intensity score.
    """
    out = {p.index: {**{m: None for m in METHODS}, "edge_points": 0} for p in pins}
    if not pins:
        return out
    view = PinView(crop, camera, cam_T_obj, pins, edges)
    n_edge = np.bincount(view.edge_points.owner, minlength=len(pins))
    for method in SCORE_METHODS:
        values = method.score(view)
        for k, pin in enumerate(pins):
            if np.isfinite(values[k]) and (method.NAME not in _ON_EDGE_POINTS or n_edge[k]):
                out[pin.index][method.NAME] = float(values[k])
    for k, pin in enumerate(pins):
        out[pin.index]["edge_points"] = int(n_edge[k])
    return out


def with_scores(verdicts: list[PinVerdict], scores: dict[int, dict]) -> list[PinVerdict]:
    """The verdicts with each pin's reported scores (``score_pins``) added to its ``scores``; the verdict
    itself (ok, deviation) is the metric check's alone."""
    return [replace(v, scores={**v.scores, **scores[v.index]}) if v.index in scores else v for v in verdicts]
