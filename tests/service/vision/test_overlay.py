"""The overlay (service/vision/overlay.py) on the real inspector's results for the simulated LED set:
what is drawn where, in which colour, and that the measured tip of a bent lead lands on the lead."""

import json

import cv2
import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.vision import overlay
from service.vision.pipeline import Inspector
from service.vision.result import InspectionResult, ResultCode


def _count(picture, bgr):
    return int(np.all(picture == np.array(bgr, np.uint8), axis=2).sum())


@pytest.fixture(scope="module")
def inspected(led):
    inspector = Inspector(read_bundle(led / "led5mm.pinb"))
    out = []
    for f in sorted((led / "set").glob("frame_*.png")):
        frame = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        out.append((frame, inspector.inspect(frame), json.loads(f.with_suffix(".json").read_text())))
    return inspector, out


def test_pins_are_green_or_red_by_verdict_and_the_model_is_drawn(inspected):
    inspector, frames = inspected
    seen = set()
    for frame, result, _truth in frames:
        if result.g_T_obj is None:
            continue
        picture = overlay.draw_overlay(frame, result, inspector)
        u0, v0, u1, v1 = inspector.model.window
        assert picture.shape[1] == overlay.WIDTH_PX and picture.dtype == np.uint8 and picture.shape[2] == 3
        band_rows = picture.shape[0] - round((v1 - v0) * overlay.WIDTH_PX / (u1 - u0))
        band = picture[:band_rows]
        assert (band[2, -3] == ((40, 90, 40) if result.accept else (40, 40, 120))).all()
        body = picture[band_rows:]
        assert _count(body, overlay.CYAN) > 500  # the model's edges at the found pose
        failed = [p for p in result.pins if not p.ok]
        assert (_count(body, overlay.RED) > 0) == bool(failed)
        assert _count(body, overlay.GREEN) > 0 if any(p.ok for p in result.pins) else True
        seen.add(result.accept)
    assert seen == {True, False}  # the set has accepted and rejected parts


def test_the_measured_tip_of_a_bent_lead_is_where_the_lead_ends(inspected):
    """The drawn tip is the nominal tip moved by the measured deviation across the line of sight: on
    the truth's bent tip within a few tenths of a mm, and outside the allowed circle."""
    inspector, frames = inspected
    model, checked = inspector.model, 0
    for _frame, result, truth in frames:
        bent = {p["index"]: p for p in truth["pins"] if p["bent"]}
        if result.g_T_obj is None or not bent:
            continue
        cam_T_obj = model.cam_T_g @ np.asarray(result.g_T_obj).reshape(4, 4)
        for v in result.pins:
            pin = next(p for p in inspector.pins if p.index == v.index)
            if v.index not in bent or not v.observable:
                continue
            tip = T.apply(cam_T_obj, pin.tip_mm[None])[0]
            axis = T.rotate_vectors(cam_T_obj, ((pin.tip_mm - pin.base_mm) / pin.length_mm)[None])[0]
            n, px_per_mm = overlay.across_sight(tip, axis, model.camera)
            drawn = model.camera.project((tip + v.scores["signed_mm"] * n)[None])[0]
            base_uv, tip_uv = model.camera.project(np.stack([T.apply(cam_T_obj, pin.base_mm[None])[0], tip]))
            along = (tip_uv - base_uv) / np.linalg.norm(tip_uv - base_uv)
            across = np.array([-along[1], along[0]])
            # across the lead (a bend also shortens the lead along it, which one view cannot tell from the pose)
            miss_px = abs(float((drawn - np.asarray(bent[v.index]["tip_px"])) @ across))
            assert miss_px < 0.3 * px_per_mm, (miss_px, px_per_mm)  # within 0.3 mm of the rendered bent tip
            accept_px = (pin.limit_mm - inspector.guard_band_mm) * px_per_mm
            assert np.linalg.norm(drawn - model.camera.project(tip[None])[0]) > accept_px  # outside its circle
            checked += 1
    assert checked >= 1


def test_without_a_model_only_the_frame_and_the_band():
    frame = np.full((60, 80), 128, np.uint8)
    picture = overlay.draw_overlay(frame, InspectionResult(ResultCode.INTERNAL_ERROR, message="boom"), None)
    assert picture.shape[1] == overlay.WIDTH_PX and _count(picture, overlay.CYAN) == 0
    assert cv2.imdecode(np.frombuffer(overlay.encode(picture, ".jpg"), np.uint8), cv2.IMREAD_COLOR).shape == picture.shape
    sixteen = overlay.draw_overlay(frame.astype(np.uint16) << 8, InspectionResult(ResultCode.INTERNAL_ERROR, message="boom"), None)
    assert np.array_equal(sixteen, picture)  # a 16-bit frame is drawn from its high byte
