"""What hides a pin per frame (service/vision/pins/occlusion.py): the body's convex pieces projected at the
pose, and other pins' corridors, against their plain geometric meaning."""

import numpy as np
import pytest
from bundle_support import manifest

from service.bundle.contract import check_manifest
from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.config_schema import ConfigError
from service.vision.pins.model import PinModel
from service.vision.pins.occlusion import BodyOutline, crossed_stations

CAMERA = CameraModel(K=np.array([[1733.0, 0, 960], [0, 1733.0, 540], [0, 0, 1]]), dist=np.zeros(5), width=1920, height=1080)
CAM_T_OBJ = T.translation(0.0, 0.0, 150.0)  # object 150 mm in front of the camera, axes aligned


def _box(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], dtype=np.float64)


def test_a_body_piece_fills_its_projected_hull_in_the_crop():
    outline = BodyOutline.from_manifest([_box((-2, -1, -1), (2, 1, 1)).tolist()])
    origin = (900, 500)
    mask = outline.fill(np.zeros((80, 120), bool), CAMERA, CAM_T_OBJ, origin)
    uv = CAMERA.project(T.apply(CAM_T_OBJ, outline.pieces[0])) - origin  # the near face (z = -1) is the largest
    u0, v0, u1, v1 = uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()
    cols, rows = np.meshgrid(np.arange(120), np.arange(80))
    inside = (cols > u0 + 1) & (cols < u1 - 1) & (rows > v0 + 1) & (rows < v1 - 1)
    outside = (cols < u0 - 1) | (cols > u1 + 1) | (rows < v0 - 1) | (rows > v1 + 1)
    assert mask[inside].all() and not mask[outside].any()
    assert BodyOutline.from_manifest(None) is None and BodyOutline.from_manifest([]) is None


def test_a_piece_behind_the_camera_hides_nothing():
    outline = BodyOutline.from_manifest([_box((-2, -1, -200), (2, 1, -160)).tolist()])
    assert not outline.fill(np.zeros((80, 120), bool), CAMERA, CAM_T_OBJ, (900, 500)).any()


def _pin(index, base, tip, diameter=0.6) -> PinModel:
    return PinModel(index, np.asarray(base, float), np.asarray(tip, float), diameter, 0.2)


def test_stations_where_another_pin_crosses_are_hidden_and_only_there():
    pins = [_pin(1, (0, -5, 0), (0, 5, 0)), _pin(2, (-5, 0, 2), (5, 0, 2)), _pin(3, (6, -5, 0), (6, 5, 0))]
    s = np.linspace(0, 1, 21)
    points = np.concatenate([p.base_mm + s[:, None] * (p.tip_mm - p.base_mm) for p in pins])
    cam = T.apply(CAM_T_OBJ, points)
    uv = CAMERA.project(cam)
    pin_row = np.repeat(np.arange(3), len(s))
    mm_per_px = cam[:, 2] / CAMERA.K[0, 0]
    hidden = crossed_stations(CAMERA, CAM_T_OBJ, pins, uv, pin_row, mm_per_px)
    along = np.tile(s * 10 - 5, 3)  # mm from the middle of each pin
    # pin 1 and pin 2 cross at their middles: hidden within the two half diameters (+1 px) of it, nowhere else
    for row, other_at in ((0, 0.0), (1, 0.0)):
        mine = pin_row == row
        near = np.abs(along - other_at) < 0.3
        far = np.abs(along - other_at) > 0.8
        assert hidden[mine & near].all() and not hidden[mine & far].any()
    # pin 2 ends 1 mm short of pin 3: its end keeps clear of pin 3's corridor
    assert not hidden[pin_row == 2].any()
    assert not crossed_stations(CAMERA, CAM_T_OBJ, pins[:1], uv[:21], pin_row[:21], mm_per_px[:21]).any()


def test_the_manifest_carries_the_outline_optionally_and_refuses_a_malformed_one():
    assert check_manifest(manifest(), "m.yaml")["body_outline"] is None  # a bundle without one: the fingers only
    box = _box((-2, -1, -1), (2, 1, 1)).tolist()
    assert check_manifest({**manifest(), "body_outline": [box]}, "m.yaml")["body_outline"] == [box]
    with pytest.raises(ConfigError, match=r"m.yaml: body_outline\[0\]\[1\]: expected 3 numbers, got 2"):
        check_manifest({**manifest(), "body_outline": [[box[0], [1.0, 2.0], *box[2:]]]}, "m.yaml")
