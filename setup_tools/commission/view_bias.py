"""The fixed bias between the views of a several-view bundle: the correction of each further view's camera pose.

A camera's turn about its optical centre, or its roll, reads in that view alone as a slip or a turn of
the part in the fingers (``camera_turn``): no view can learn it on its own.  With several views each
view's pose of the same part is then off by its own camera's bias (and by what the cell's look does to
its edges, alike on every frame), and the joint fit (``service.vision.multi_view``) turns their
disagreement into a tilt out of the grasp plane: straight parts rejected as TILTED (the 1x4 header,
front + left30, held-out shading, both cameras turned 3/-2 deg: median tilt 2.83 deg).

The first view stays the reference: its pose is the one-view pose the robot's correction is taught
with.  Each further view's camera pose is corrected in two steps, both rigid motions in the grasp
frame applied as ``cam_T_g @ E``:

1. ``view_offsets``: the median over the straight frames of ``Q @ inv(P0)``, ``P0`` the first view's own
   pose (3 DOF), ``Q`` that view's own pose with the tilt free (``joint_pose.refine_joint`` on that view
   alone, from ``P0``): what that view sees the part displaced by (the header: 2.83 -> 0.47 deg);
2. ``untilt``: the turn of the further cameras about the grasp origin that brings the straight parts'
   median joint tilt to zero (Gauss-Newton on its two components; the header: 0.47 -> 0.15 deg).
"""

from __future__ import annotations

import copy

import cv2
import numpy as np

from service.bundle.archive import Bundle
from service.core import transforms as T
from service.vision.joint_pose import refine_joint
from service.vision.multi_view import MultiViewInspector
from setup_tools.commission.frames import Frame
from setup_tools.commission.readings import lenient, with_manifest

MIN_OFFSETS = 6  # frames whose own poses give a view's offset, at least
TILT_FRAMES = 12  # frames the untilting turn is fitted on
UNTILT_STEP_DEG = 0.25  # its finite difference about each grasp axis
UNTILT_ITERATIONS = 2
UNTILT_DONE_DEG = 0.05  # a median tilt under this is left as it is


def corrected(manifest: dict, corrections: dict) -> dict:
    """The manifest with view k's ``cam_T_g`` times ``corrections[k]`` (4x4, a rigid motion in the grasp frame)."""
    m = copy.deepcopy(manifest)
    for k, e in corrections.items():
        m["views"][k - 1]["cam_T_g"] = (np.asarray(m["views"][k - 1]["cam_T_g"]) @ e).tolist()
    return m


def untilted(manifest: dict) -> dict:
    """The manifest without the tilt limit: the tilt is what is measured."""
    m = copy.deepcopy(manifest)
    m["inspection"]["max_tilt_deg"] = None
    return m


def view_offsets(bundle: Bundle, frames: list[Frame]) -> dict:
    """{view k >= 1: E (4, 4)}: step 1 of the module docstring over ``frames`` (views with fewer than
    ``MIN_OFFSETS`` frames found alone are left as they are)."""
    mv = MultiViewInspector(bundle)
    got: dict = {k: [] for k in range(1, mv.view_count)}
    for f in frames:
        measured = [mv.measure(k, im) for k, im in enumerate(f.images)]
        m0 = measured[0].match
        if not m0.found:
            continue
        p0 = refine_joint([(mv.views[0].model.refiner, measured[0].frame)],
                          (m0.dx_mm, m0.dy_mm, np.radians(m0.dtheta_deg)), tilt=False, iterations=4)
        if not p0.found:
            continue
        for k in got:
            q = refine_joint([(mv.views[k].model.refiner, measured[k].frame)], p0.params[:3], tilt=True, iterations=6)
            if q.found:
                got[k].append(q.g_T_obj @ T.invert(p0.g_T_obj))
    out = {}
    for k, es in got.items():
        if len(es) >= MIN_OFFSETS:
            e = rotation(np.median([cv2.Rodrigues(x[:3, :3])[0].ravel() for x in es], axis=0))
            e[:3, 3] = np.median([x[:3, 3] for x in es], axis=0)
            out[k] = e
    return out


def untilt(bundle: Bundle, frames: list[Frame]) -> dict:
    """{view k >= 1: R (4, 4)}: step 2 of the module docstring: finite differences of ``UNTILT_STEP_DEG``
    about each grasp axis per further view, the least-norm Gauss-Newton step, kept while it lowers the
    median tilt; {} when the median tilt is already under ``UNTILT_DONE_DEG``."""
    further = range(1, len(bundle.manifest["views"]) + 1)
    turn = np.zeros((len(further), 3))

    def rotations(t):
        return {k: rotation(t[i]) for i, k in enumerate(further)}

    at = median_tilt_vector(bundle, frames)
    for _ in range(UNTILT_ITERATIONS):
        if np.degrees(np.linalg.norm(at)) < UNTILT_DONE_DEG:
            break
        step = np.radians(UNTILT_STEP_DEG)
        jac = np.zeros((2, turn.size))
        for j in range(turn.size):
            probe = turn.copy()
            probe.flat[j] += step
            jac[:, j] = (median_tilt_vector(_with(bundle, rotations(probe)), frames) - at) / step
        new = turn - (np.linalg.pinv(jac) @ at).reshape(turn.shape)
        trial = median_tilt_vector(_with(bundle, rotations(new)), frames)
        if np.linalg.norm(trial) >= np.linalg.norm(at):
            break
        turn, at = new, trial
    return rotations(turn) if turn.any() else {}


def median_tilt_vector(bundle: Bundle, frames: list[Frame]) -> np.ndarray:
    """(2,) rad: the median over ``frames`` of the joint pose's tilt as a rotation vector in the grasp x-y plane."""
    mv = MultiViewInspector(with_manifest(bundle, untilted(lenient(bundle.manifest))))
    got = []
    for f in frames:
        r = mv.inspect(list(f.images))
        if r.g_T_obj is not None:
            got.append(tilt_vector(np.reshape(r.g_T_obj, (4, 4)), mv.views[0].model.g_T_nominal))
    return np.median(got, axis=0) if got else np.zeros(2)


def tilt_vector(g_T_obj: np.ndarray, g_T_nominal: np.ndarray) -> np.ndarray:
    """(2,) rad: the tilt out of the grasp plane of a pose ``Trans @ Rot_z @ tilt @ g_T_nominal``."""
    r = g_T_obj[:3, :3] @ g_T_nominal[:3, :3].T  # Rot_z(dtheta) @ tilt
    tilt = T.rot_z(-np.arctan2(r[1, 0], r[0, 0]))[:3, :3] @ r
    return cv2.Rodrigues(tilt)[0].ravel()[:2]


def rotation(rvec) -> np.ndarray:
    """4x4 rotation of the rotation vector ``rvec`` (rad)."""
    e = np.eye(4)
    e[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    return e


def describe(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(shift mm, rotation vector deg) of a small rigid motion."""
    return e[:3, 3], np.degrees(cv2.Rodrigues(e[:3, :3])[0].ravel())


def _with(bundle: Bundle, corrections: dict) -> Bundle:
    return with_manifest(bundle, corrected(bundle.manifest, corrections))
