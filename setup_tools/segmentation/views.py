"""Files for a person to check a segmentation: a coloured PLY and a PNG with two rendered views."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from setup_tools.cad.mesh import BODY, PartMesh

_BODY_RGB = np.array([170, 170, 170])
_VIEW_PX = (640, 480)


def pin_colours(labels: np.ndarray) -> np.ndarray:
    """(F, 3) uint8: body grey, each pin its own saturated hue (golden-angle steps)."""
    hue = (labels * 0.618034) % 1.0
    rgb = np.stack([_hue_channel(hue, shift) for shift in (0.0, 1 / 3, 2 / 3)], axis=1)
    return np.where((labels > BODY)[:, None], 40 + 215 * rgb, _BODY_RGB).astype(np.uint8)


def _hue_channel(h: np.ndarray, shift: float) -> np.ndarray:
    return np.clip(np.abs(((h + shift) % 1.0) * 6 - 3) - 1, 0, 1)


def write_ply(part: PartMesh, path: Path) -> Path:
    """The labelled mesh as a binary PLY with per-face colours (mm)."""
    import trimesh

    mesh = trimesh.Trimesh(part.vertices_mm, part.faces, process=False)
    mesh.visual.face_colors = np.column_stack([pin_colours(part.face_labels), np.full(len(part.faces), 255)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(mesh.export(file_type="ply", encoding="binary"))
    return path


def write_png(part: PartMesh, path: Path) -> Path:
    """Two shaded views side by side (from the front-side, and from below), faces tinted by label, each pin
    numbered at its tip."""
    import cv2

    from setup_tools.sim.render import Renderer, RenderItem

    lo, hi = part.bounds_mm()
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    w, h = _VIEW_PX
    distance = 4.0 * radius
    f = 0.45 * min(w, h) * distance / radius
    camera = CameraModel(K=np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]), dist=np.zeros(5),
                         width=w, height=h)
    eyes = [(np.array([0.6, -1.0, 0.5]), np.array([0.0, 0.0, 1.0])), (np.array([0.3, -0.4, -1.0]), np.array([0.0, 1.0, 0.0]))]
    colours = pin_colours(part.face_labels).astype(np.float32) / 255
    tips = np.array([p.tip_mm for p in part.pins]).reshape(-1, 3)
    tiles = []
    with Renderer(camera, near_mm=max(distance - 2 * radius, 0.1), far_mm=distance + 2 * radius) as renderer:
        for direction, up in eyes:
            eye = centre + distance * direction / np.linalg.norm(direction)
            cam_T_obj = T.look_at(eye, centre, up)
            frame = renderer.render([RenderItem(part, cam_T_obj)])
            ids = frame.face_id
            tile = np.full((h, w, 3), 0.12, dtype=np.float32)
            seen = ids >= 0
            shade = np.clip(frame.gray[seen] * 1.6 + 0.25, 0, 1)[:, None]
            tile[seen] = colours[ids[seen]] * shade
            tiles.append((tile, camera.project(T.apply(cam_T_obj, tips)) if len(tips) else np.zeros((0, 2))))
    image = np.ascontiguousarray((np.hstack([t for t, _ in tiles])[:, :, ::-1] * 255).astype(np.uint8))
    # each pin's number beside its tip, in its colour, so a person can name the pin that is wrong
    for offset, (_, uv) in zip((0, w), tiles):
        for pin, (u, v), rgb in zip(part.pins, uv, pin_colours(np.array([p.index for p in part.pins]))):
            at = (int(u) + offset + 5, int(v) + 5)
            cv2.putText(image, str(pin.index), at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(image, str(pin.index), at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, tuple(int(c) for c in rgb[::-1]), 1,
                        cv2.LINE_AA)
    cv2.putText(image, f"{part.name}: {part.pin_count} pins", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        from service.core.errors import UserError

        raise UserError(f"{path}: cannot write the PNG")
    return path
