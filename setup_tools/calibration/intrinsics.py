"""Camera intrinsics and distortion from board views (OpenCV ``calibrateCameraExtended``).

Per-view RMS reprojection errors are reported; a view whose error exceeds
``outlier_factor`` times the median (and ``OUTLIER_FLOOR_PX``) is flagged and,
on request, the camera is solved again without the flagged views.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.core.camera_model import CameraModel
from service.core.errors import UserError
from setup_tools.calibration.board import BoardSpec, Detection

MIN_VIEWS = 6
RECOMMENDED_VIEWS = 15
OUTLIER_FLOOR_PX = 0.1  # errors below this are corner noise, never outliers
_DIST_FLAGS = {4: cv2.CALIB_FIX_K3, 5: 0, 8: cv2.CALIB_RATIONAL_MODEL}
_CAPTURE_HINT = (
    "capture more views: tilt the board 20-40 deg about different axes, vary the distance, "
    "and move it so that its corners reach every part of the image"
)


@dataclass(frozen=True)
class ViewError:
    """One image: ``rms_px`` is None when the board was not found; a dropped outlier keeps its error from the first solve."""

    name: str
    corners: int
    rms_px: float | None
    outlier: bool = False
    used: bool = True


@dataclass(frozen=True)
class IntrinsicsResult:
    camera: CameraModel
    rms_px: float  # over all corners of the views used
    std_px: dict  # 1-sigma uncertainty of fx, fy, cx, cy from the solver, px
    views: tuple[ViewError, ...]
    cam_T_board: dict  # name -> 4x4 board pose (mm) of every view used

    @property
    def outliers(self) -> list[str]:
        return [v.name for v in self.views if v.outlier]

    @property
    def missing(self) -> list[str]:
        return [v.name for v in self.views if v.corners == 0]


def calibrate_intrinsics(
    detections: list[Detection | None],
    names: list[str],
    board: BoardSpec,
    image_size: tuple[int, int],
    *,
    dist_coeffs: int = 5,
    drop_outliers: bool = False,
    outlier_factor: float = 3.0,
    min_views: int = MIN_VIEWS,
) -> IntrinsicsResult:
    """Solve K and distortion from per-image detections (None: board not found); raises UserError on too few views.

    ``dist_coeffs``: 4 (k1 k2 p1 p2), 5 (+ k3) or 8 (rational model).
    """
    if dist_coeffs not in _DIST_FLAGS:
        raise UserError(f"dist coefficients: expected 4, 5 or 8, got {dist_coeffs}")
    found = [i for i, d in enumerate(detections) if d is not None]
    missing = [names[i] for i, d in enumerate(detections) if d is None]
    if len(found) < min_views:
        raise UserError(_too_few(len(found), min_views, missing))
    solved = _solve(detections, found, board, image_size, dist_coeffs)
    first = dict(zip(found, solved[2]))
    limit = max(outlier_factor * float(np.median(solved[2])), OUTLIER_FLOOR_PX)
    flagged = {i for i, e in first.items() if e > limit}
    if drop_outliers and flagged:
        kept = [i for i in found if i not in flagged]
        if len(kept) < min_views:
            raise UserError(_too_few(len(kept), min_views, missing + [names[i] for i in sorted(flagged)], "usable (outliers dropped)"))
        solved = _solve(detections, kept, board, image_size, dist_coeffs)
        found = kept
    camera, rms, errors, poses, std = solved
    by_view = {**first, **dict(zip(found, errors))}
    views = tuple(
        ViewError(
            name=n,
            corners=0 if d is None else len(d.ids),
            rms_px=None if i not in by_view else float(by_view[i]),
            outlier=i in flagged,
            used=i in found,
        )
        for i, (n, d) in enumerate(zip(names, detections))
    )
    return IntrinsicsResult(camera, rms, std, views, {names[i]: p for i, p in zip(found, poses)})


def _too_few(n: int, need: int, missing: list[str], what: str = "usable") -> str:
    where = f"; board not found in {len(missing)} image(s): {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}" if missing else ""
    return f"only {n} {what} board view(s), need >= {need} ({RECOMMENDED_VIEWS} recommended){where}: {_CAPTURE_HINT}"


def _solve(detections, indices, board: BoardSpec, image_size, dist_coeffs):
    obj = board.object_points()
    object_points = [obj[detections[i].ids].astype(np.float32) for i in indices]
    image_points = [detections[i].pixels.astype(np.float32) for i in indices]
    flags = _DIST_FLAGS[dist_coeffs]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs, std_intr, _, per_view = cv2.calibrateCameraExtended(
            object_points, image_points, image_size, None, None, flags=flags, criteria=criteria
        )
    except cv2.error as e:
        raise UserError(f"calibration failed ({e.err}): {_CAPTURE_HINT}") from None
    n = 8 if dist_coeffs == 8 else 5
    camera = CameraModel(K=K, dist=dist.ravel()[:n], width=image_size[0], height=image_size[1])
    std = dict(zip(("fx", "fy", "cx", "cy"), (float(s) for s in std_intr.ravel()[:4])))
    poses = []
    for r, t in zip(rvecs, tvecs):
        m = np.eye(4)
        m[:3, :3] = cv2.Rodrigues(r)[0]
        m[:3, 3] = t.ravel()
        poses.append(m)
    return camera, float(rms), per_view.ravel(), poses, std


def coverage(camera: CameraModel, detections: list[Detection | None], *, cells: tuple[int, int] = (8, 6)) -> float:
    """Share of a ``cells`` grid over the image that holds at least one detected corner, 0..1."""
    hit = np.zeros(cells[::-1], dtype=bool)
    for d in detections:
        if d is None:
            continue
        i = np.clip((d.pixels[:, 0] / camera.width * cells[0]).astype(int), 0, cells[0] - 1)
        j = np.clip((d.pixels[:, 1] / camera.height * cells[1]).astype(int), 0, cells[1] - 1)
        hit[j, i] = True
    return float(hit.mean())


def coverage_image(camera: CameraModel, detections: list[Detection | None], *, width: int = 960) -> np.ndarray:
    """BGR uint8 picture of the image area with every detected corner (one colour per view) and each view's outline."""
    s = width / camera.width
    h = round(camera.height * s)
    img = np.full((h, width, 3), 32, np.uint8)
    cv2.rectangle(img, (0, 0), (width - 1, h - 1), (128, 128, 128), 1)
    for k, d in enumerate(detections):
        if d is None:
            continue
        hue = np.uint8(round(179 * k / max(1, len(detections))))
        colour = tuple(int(c) for c in cv2.cvtColor(np.array([[[hue, 220, 255]]], np.uint8), cv2.COLOR_HSV2BGR)[0, 0])
        pts = d.pixels * s
        hull = cv2.convexHull(pts.astype(np.float32)).astype(np.int32)
        cv2.polylines(img, [hull], True, colour, 1, cv2.LINE_AA)
        for x, y in pts:
            cv2.circle(img, (int(round(x)), int(round(y))), 2, colour, -1, cv2.LINE_AA)
    return img
