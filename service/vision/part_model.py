"""One bundle's matching geometry: the model edge points, the camera, the grasp and the search window.

What the pyramid search (``service.vision.search``) and the refinement (``service.vision.refine``)
both read, and the pure geometric questions about it (where a model point projects at an in-hand
pose, which rows a template holds, what is in view).  It imports neither of them: a search or a
refiner is built on a ``PartModel``, and ``MatchModel`` (``service.vision.matching``) is one with the
policy that composes them.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.bundle.contract import COARSE_LEVEL, MID_LEVEL, search_rows_arrays
from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.vision import kernels
from service.vision.kernels import numpy_form
from service.vision.kernels.types import FitPoints
from service.vision.match_parameters import MatchParameters

_NO_OFFSETS = np.zeros(0)


class PartModel:
    """A bundle's matching data (a bundle that passed the contract), prepared once per loaded bundle.

    arrays: the bundle arrays (``tmpl_*``, ``finger_mask_bits``); manifest sections:
    camera, inspection_pose.cam_T_g, grasp.g_T_obj, search {dx_mm, dy_mm, dtheta_deg, window}.
    Poses are (dx mm, dy mm, dtheta rad) on the grasp manifold.
    """

    def __init__(self, manifest: dict, arrays: dict):
        self.camera = CameraModel.from_dict(manifest["camera"])
        self.cam_T_g = np.asarray(manifest["inspection_pose"]["cam_T_g"], dtype=np.float64)
        self.g_T_nominal = np.asarray(manifest["grasp"]["g_T_obj"], dtype=np.float64)
        s = manifest["search"]
        self.range_mm = (float(s["dx_mm"]), float(s["dy_mm"]))
        self.range_rad = float(np.radians(s["dtheta_deg"]))
        self.angles = np.radians(np.asarray(arrays["tmpl_angles_deg"], dtype=np.float64))
        self.points = np.asarray(arrays["tmpl_points_obj"], dtype=np.float64)
        self.tangents = np.asarray(arrays["tmpl_tangents_obj"], dtype=np.float64)
        self.far_points = np.asarray(arrays["tmpl_far_points_obj"], dtype=np.float64)
        self.flip_normals = np.asarray(arrays["tmpl_flip_normals_obj"], dtype=np.float64)
        self.flippable = np.isfinite(self.far_points[:, 0])
        self.offsets = np.asarray(arrays["tmpl_offsets"])
        self.labels = np.asarray(arrays["tmpl_labels"])
        self.refine_rows = [
            np.flatnonzero(arrays["tmpl_refine"][self.offsets[k] : self.offsets[k + 1]]) + self.offsets[k]
            for k in range(len(self.angles))
        ]
        # per (level, whole pins?): the template rows of the searches, sliced per template
        self.level_rows = {
            (lv, whole): tuple(np.asarray(arrays[name]) for name in search_rows_arrays(lv, whole))
            for lv in (COARSE_LEVEL, MID_LEVEL) for whole in (False, True)
        }
        w, h = self.camera.size
        self.finger_mask = np.unpackbits(arrays["finger_mask_bits"], count=w * h).reshape(h, w).astype(bool)
        # distance (px) of every pixel from the fingers: an edge search must not reach a finger's edge
        self.finger_distance = cv2.distanceTransform((~self.finger_mask).astype(np.uint8), cv2.DIST_L2, 3)
        u0, v0, u1, v1 = (int(x) for x in s["window"])
        scale = 2**COARSE_LEVEL
        # the window, cut to whole coarse pixels so that every level maps exactly onto level 0
        u1 = u0 + (u1 - u0) // scale * scale
        v1 = v0 + (v1 - v0) // scale * scale
        self.window = (u0, v0, u1, v1)
        self.angle_step = float(np.median(np.diff(self.angles))) if len(self.angles) > 1 else np.radians(1.0)
        self.shift_jacobian = self._image_shift_per_mm()
        self.whole_pins_first = self._body_hidden()

    def g_T_obj(self, dx_mm: float, dy_mm: float, dtheta_rad: float) -> np.ndarray:
        """The in-hand pose ``in_hand_offset(dx, dy, dtheta) @ g_T_nominal``."""
        return T.in_hand_offset(dx_mm, dy_mm, dtheta_rad) @ self.g_T_nominal

    def pose_of(self, g_T_obj: np.ndarray) -> tuple[float, float, float]:
        """(dx mm, dy mm, dtheta rad) of an in-hand pose: ``g_T_obj``'s inverse (its planar part)."""
        return T.in_hand_params(g_T_obj @ T.invert(self.g_T_nominal))

    def project(self, pose, points_obj: np.ndarray) -> np.ndarray:
        """(N, 3) object points -> (N, 2) pixels at in-hand pose (dx, dy, dtheta_rad)."""
        m = self.cam_T_g @ self.g_T_obj(*pose)
        return self.camera.project(points_obj @ m[:3, :3].T + m[:3, 3])

    def model_points(self, rows: np.ndarray, pose) -> np.ndarray:
        """Object-frame model points of ``rows`` as seen from ``pose``: an outline on a face seen
        edge-on at the template pose lies on the face's far edge once the face turns to the camera."""
        p = self.points[rows]
        flip = self.flippable[rows]
        if flip.any():
            m = self.cam_T_g @ self.g_T_obj(*pose)
            centre_obj = -m[:3, :3].T @ m[:3, 3]
            r = rows[flip]
            facing = np.einsum("ij,ij->i", self.flip_normals[r], centre_obj - p[flip]) > 0
            p = p.copy()
            p[np.flatnonzero(flip)[facing]] = self.far_points[r[facing]]
        return p

    def template_of(self, dtheta_rad: float) -> int:
        return int(np.argmin(np.abs(self.angles - dtheta_rad)))

    def rows_at(self, dtheta_rad: float, *, whole: bool, drop_labels: tuple = ()) -> np.ndarray:
        """Model rows of the template nearest ``dtheta_rad``: all of them (``whole``) or those the first
        fit uses (pins near their base), without the pins in ``drop_labels``."""
        k = self.template_of(dtheta_rad)
        rows = np.arange(self.offsets[k], self.offsets[k + 1]) if whole else self.refine_rows[k]
        if drop_labels:
            rows = rows[~np.isin(self.labels[rows], drop_labels)]
        return rows

    def first_fit_whole(self, dtheta_rad: float) -> bool:
        """Whether the first fit's rows at ``dtheta_rad`` are the whole template: short pins (a DE-9's
        tails, a header's) are used whole from the start, so a whole-pin fit or score repeats it."""
        k = self.template_of(dtheta_rad)
        return len(self.refine_rows[k]) == self.offsets[k + 1] - self.offsets[k]

    def search_rows(self, level: int, k: int, whole_pins: bool) -> np.ndarray:
        """Template k's model rows for a search at ``level`` (pins near their base, or whole)."""
        index, offsets = self.level_rows[(level, whole_pins)]
        return index[offsets[k] : offsets[k + 1]]

    def projected(self, rows: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray]:
        """Pixels and unit image gradient directions (dark -> bright) of model rows at ``pose``."""
        return self.projected_points(rows, pose)[:2]

    def projected_points(self, rows: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``projected`` plus the object-frame model points it used."""
        p = self.model_points(rows, pose)
        uv = self.project(pose, p)
        tip = self.project(pose, p + 0.05 * self.tangents[rows])
        t = tip - uv
        grad = np.stack([t[:, 1], -t[:, 0]], 1)
        grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        return uv, grad, p

    def in_view(self, uv: np.ndarray, margin: float) -> np.ndarray:
        """(N,) bool: pixels at least ``margin`` px inside the search window and from the fingers."""
        return numpy_form.in_view(uv, self.window, self.finger_distance, margin)

    def in_range(self, pose) -> bool:
        """The pose within the in-hand range the bundle was built for (10 % and 0.1 mm beyond it)."""
        dx, dy, dth = pose
        return (abs(dx) <= self.range_mm[0] * 1.1 + 0.1 and abs(dy) <= self.range_mm[1] * 1.1 + 0.1
                and abs(dth) <= self.range_rad * 1.1)

    def fit_points(self, form, rows: np.ndarray, pose: np.ndarray, *, margin: float,
                   offsets: np.ndarray = _NO_OFFSETS, with_jac: bool = False) -> FitPoints:
        """``fit_points`` of kernel ``form`` (``service.vision.kernels``) for model ``rows`` at ``pose``: the
        points at least ``margin`` px inside the window and off the fingers, with the derivatives'
        perturbed poses and the profile sample maps at ``offsets``."""
        return form.fit_points(pose, self.cam_T_g, self.g_T_nominal, rows, self.points, self.tangents, self.far_points,
                               self.flip_normals, self.flippable, self.camera.K, self.camera.dist, self.window,
                               self.finger_distance, margin, offsets, with_jac, self.camera.project)

    def _body_hidden(self) -> bool:
        """Whether the fingers hide most of the body: at the nominal pose fewer of the first fit's body
        points are in view than of its pin bases (a radial LED's dome, a TO-92; not a header, a DE-9)."""
        k = self.template_of(0.0)
        rows = self.refine_rows[k]
        seen = self.in_view(self.project((0.0, 0.0, 0.0), self.model_points(rows, (0.0, 0.0, 0.0))), 2.0)
        body = self.labels[rows] == 0
        return int(np.count_nonzero(seen & body)) < int(np.count_nonzero(seen & ~body))

    def _image_shift_per_mm(self) -> np.ndarray:
        """2x2: image shift (du, dv) in level-0 px per mm of (dx, dy), at the nominal pose."""
        k = self.template_of(0.0)
        pts = self.points[self.offsets[k] : self.offsets[k + 1]]
        centre = pts.mean(axis=0, keepdims=True)
        base = self.project((0.0, 0.0, 0.0), centre)[0]
        jx = self.project((0.1, 0.0, 0.0), centre)[0] - base
        jy = self.project((0.0, 0.1, 0.0), centre)[0] - base
        return np.column_stack([jx, jy]) / 0.1


class PartStage:
    """A stage of the matcher (the pyramid search, the refiner) built on one part model alone: its part,
    its tuning ``p`` and the kernels form it runs (``service.vision.kernels.numpy_form`` or ``.compiled``;
    None: ``kernels.current``'s pick per call, the compiled form once warm)."""

    def __init__(self, part: PartModel, params: MatchParameters, kernels=None):
        self.part = part
        self.p = params
        self._kernels = kernels

    @property
    def kernels(self):
        """The kernels form in use: the one given, else ``kernels.current``'s."""
        return self._kernels or kernels.current(self.part.camera.dist)

    @kernels.setter
    def kernels(self, form) -> None:
        self._kernels = form
