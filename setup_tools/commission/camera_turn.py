"""The camera a few degrees off its calibrated pose: the turn that makes the cell's straight pins read straight."""

from __future__ import annotations

import copy

import numpy as np

from service.bundle.archive import Bundle
from service.vision.pipeline import Inspector
from setup_tools.commission.frames import Frame
from setup_tools.commission.readings import Reading, lenient, read_all, with_manifest
from setup_tools.sim.scene import turned_view

TURN_FRAMES = 8  # frames the camera's turn is fitted on
TURN_STEP_DEG = 0.5  # the finite difference of that fit
TURN_ITERATIONS = 8  # Gauss-Newton steps at most ...
TURN_CONVERGED_DEG = 0.05  # ... until a step is smaller than this
MAX_TURN_DEG = 6.0  # a larger turn is a calibration to redo, not a correction to learn
TURN_CONDITION = 0.2  # a turn direction that moves the pins' readings less than this share of the best seen one is not fitted
TURN_GAIN = 0.8  # the fit must lower the straight pins' mean |tip deviation| to this share, or it is not kept


def turned(manifest: dict, turn_deg) -> dict:
    """The manifest with its camera turned by (azimuth, elevation) ``turn_deg`` about the centre of its view."""
    m = copy.deepcopy(manifest)
    m["inspection_pose"]["cam_T_g"] = turned_view(np.asarray(manifest["inspection_pose"]["cam_T_g"]), *turn_deg).tolist()
    return m


def fit_camera_turn(bundle: Bundle, frames: list[Frame], readings: list[Reading]) -> tuple[tuple[float, float], float, float]:
    """((azimuth, elevation) deg, mean |tip deviation| before, after, mm): the turn of the camera about the
    centre of its view that makes the straight pins of ``frames`` read straight.

    A camera a few degrees off its calibrated pose sees the pins shifted against the body by parallax
    (a DE-9's tails 0.3-0.5 mm at 2 deg), alike on every frame: the part, held in a stable grasp, cannot
    tilt so, the camera can.  Its turn about the optical centre is a slip of the part and its roll a turn
    in the fingers, which no frame can tell from the robot's own; the turn about the view's centre it can.
    Gauss-Newton on every pin's signed tip deviation and on where its tip end lies along it (``Reading.along``:
    the turn about an axis across parallel leads, an elevation for leads down the image, shifts the body
    against the tips along the leads, which the deviations barely see: a DE-9 fitted -0.23 deg on them
    alone against the true -1.5), finite differences of ``TURN_STEP_DEG``, directions the
    pins hardly see (``TURN_CONDITION``) left alone, up to ``TURN_ITERATIONS`` steps (3 stopped an LED's
    azimuth at 1.4 of its 2 deg); kept when it lowers the mean |reading| to ``TURN_GAIN`` of what it was,
    within ``MAX_TURN_DEG``.  Leads that all lie at one depth cannot tell a turn across them from a look
    that shifts the body's edges along them (a radial capacitor's can: 0.33 mm), which it takes as a turn.
    """
    def keyed(rs):
        out = {(r.name, i): v for r in rs for i, v in r.signed.items()}
        out.update({(r.name, "end", i): v for r in rs for i, v in r.along.items()})
        return out

    def signed(turn):
        return keyed(read_all(Inspector(with_manifest(bundle, lenient(turned(bundle.manifest, turn)))), frames))

    def mean_abs(d):
        return float(np.mean(np.abs(list(d.values())))) if d else np.inf

    turn = np.zeros(2)
    at = keyed(readings)
    start = best = mean_abs(at)
    for _ in range(TURN_ITERATIONS):
        probes = [signed(turn + TURN_STEP_DEG * e) for e in np.eye(2)]
        keys = [k for k in at if all(k in p for p in probes)]
        if len(keys) < 3:
            break
        y = np.array([at[k] for k in keys])
        jac = np.stack([[(p[k] - at[k]) / TURN_STEP_DEG for k in keys] for p in probes], axis=1)
        # a turn the pins cannot see (about an axis along parallel leads) stays as calibrated
        u, sv, vt = np.linalg.svd(jac, full_matrices=False)
        seen = sv > TURN_CONDITION * sv[0]
        step = vt[seen].T @ ((u[:, seen].T @ -y) / sv[seen])
        new = turn + step
        if np.abs(new).max() > MAX_TURN_DEG:
            break
        trial = signed(new)
        if mean_abs(trial) >= best:
            break
        turn, at, best = new, trial, mean_abs(trial)
        if np.abs(step).max() < TURN_CONVERGED_DEG:
            break
    if best > TURN_GAIN * start:
        return (0.0, 0.0), start, start
    return (float(turn[0]), float(turn[1])), start, best
