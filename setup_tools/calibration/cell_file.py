"""Writing calibration results into a cell file: atomically, keeping the user's other keys.

The file is re-read as plain YAML, the calibrated keys are replaced, the result
is validated as a cell, written to a temporary file beside it and moved over
it with ``os.replace`` (a crash leaves the old file or the new one, never half).
YAML comments are not preserved.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from service.core import transforms as T
from service.core.atomic_file import atomic_write
from service.core.camera_model import CameraModel
from service.core.config_schema import ConfigError
from setup_tools.cell.description import load_cell


def camera_section(camera: CameraModel, *, rms_px: float) -> dict:
    """The ``camera:`` mapping of a cell file (``setup_tools.cell.description.CAMERA_SCHEMA`` keys) with the calibration's RMS."""
    return {**camera.to_dict(), "rms_px": round(float(rms_px), 5)}


def write_camera_file(path: str | Path, camera: CameraModel, *, rms_px: float) -> Path:
    """A cell file holding only ``camera:`` (load it with ``load_cell``, or merge it into a cell)."""
    return _write(Path(path), {"camera": camera_section(camera, rms_px=rms_px)})


def merge_camera(cell_path: str | Path, camera: CameraModel, *, rms_px: float) -> Path:
    """Replace the ``camera:`` section of a cell file (created when missing)."""
    path = Path(cell_path)
    raw = _read_raw(path) if path.exists() else {}
    raw["camera"] = camera_section(camera, rms_px=rms_px)
    return _write(path, raw)


def write_hand_eye(cell_path: str | Path, base_T_cam: np.ndarray) -> dict:
    """Store ``robot.base_T_cam`` and, for every inspection pose with ``base_T_tcp``, its ``cam_T_g``.

    ``cam_T_g = inv(base_T_cam) @ base_T_tcp @ tcp_T_g`` (all 4x4, mm); a pose's
    ``view`` is replaced by the calibrated ``cam_T_g``.  Returns {pose name: cam_T_g}.
    """
    path = Path(cell_path)
    cell = load_cell(path)
    raw = _read_raw(path)
    raw.setdefault("robot", {})["base_T_cam"] = _matrix(base_T_cam)
    written = {}
    with_tcp = [p for p in cell.inspection_poses if p.base_T_tcp is not None]
    if with_tcp and cell.tcp_T_g is None:
        raise ConfigError(f"{path}: robot.tcp_T_g: missing: cam_T_g of the inspection poses needs the grasp frame on the tool "
                          "(from the gripper's drawing)")
    cam_T_base = T.invert(base_T_cam)
    for pose, entry in zip(cell.inspection_poses, raw.get("inspection_poses") or []):
        if pose.base_T_tcp is None:
            continue
        cam_T_g = cam_T_base @ pose.base_T_tcp @ cell.tcp_T_g
        entry.pop("view", None)
        entry["cam_T_g"] = _matrix(cam_T_g)
        written[pose.name] = cam_T_g
    _write(path, raw)
    return written


def _matrix(m: np.ndarray) -> list:
    return [[round(float(x), 9) for x in row] for row in np.asarray(m)]


def _read_raw(path: Path) -> dict:
    load_cell(path)  # refuse to edit a file that is not a valid cell (one-line error naming file:line: key)
    return yaml.safe_load(path.read_text(encoding="utf-8")) or {}


def _write(path: Path, raw: dict) -> Path:
    text = yaml.safe_dump(raw, sort_keys=False, default_flow_style=None, width=120)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, text.encode("utf-8"), check=load_cell)  # never replace a cell by one that does not load
    return path
