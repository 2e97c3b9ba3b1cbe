"""The device's matcher and pin check on simulated frames: accuracy, determinism, 'not found'."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.vision.pipeline import Inspector, planar_correction
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import Grasp, default_grasp, finger_mesh
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Disturbance, DisturbanceRange, Sensor
from setup_tools.sim.simulate import SimulationSpec, simulate_set

CELL = default_cell()


@pytest.fixture(scope="module")
def header(tmp_path_factory):
    """A header_1x4 bundle (hole 1.2 mm, as in the paper) and a clean and a noisy set."""
    root = tmp_path_factory.mktemp("header")
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "h.pinb", hole_diameter_mm=1.2)
    simulate_set(part, CELL, grasp, SimulationSpec(frames=8, seed=21), root / "clean", show_progress=False)
    noisy = DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3)
    simulate_set(part, CELL, grasp, SimulationSpec(frames=8, seed=22, disturbances=noisy), root / "noisy", show_progress=False)
    return {"part": part, "grasp": grasp, "bundle": read_bundle(root / "h.pinb"), "root": root}


def _frames(folder):
    for tf in sorted(folder.glob("frame_*.json")):
        truth = json.loads(tf.read_text())
        yield truth, cv2.imread(str(folder / truth["image"]), cv2.IMREAD_UNCHANGED)


def _errors(inspector, folder):
    pos, ang = [], []
    for truth, image in _frames(folder):
        r = inspector.model.match(image)
        assert r.found, (truth["index"], r.reason)
        s = truth["in_hand"]
        pos.append(np.hypot(r.dx_mm - s["dx_mm"], r.dy_mm - s["dy_mm"]))
        ang.append(abs(r.dtheta_deg - s["dtheta_deg"]))
    return np.array(pos), np.array(ang)


def test_clean_frames_are_measured_to_hundredths_of_a_millimetre(header):
    pos, ang = _errors(Inspector(header["bundle"]), header["root"] / "clean")
    assert pos.mean() <= 0.02 and pos.max() <= 0.05 and ang.max() <= 0.08, (pos, ang)


def test_noisy_blurred_frames_stay_within_the_noise_goal(header):
    pos, ang = _errors(Inspector(header["bundle"]), header["root"] / "noisy")
    assert pos.mean() <= 0.05 and pos.max() <= 0.15, pos


def test_a_part_with_its_body_in_view_is_not_searched_as_leads_alone(header):
    """Where the body can fix the pose (header, DE-9) the part is not searched as its leads alone."""
    assert not Inspector(header["bundle"]).model.whole_pins_first


def test_short_pins_score_the_first_fit_once_and_start_it_from_the_whole_pins(header):
    """A header's pins are whole in the first fit: its whole-model score is the fit's (computed once), the
    polish has nothing to add, and its start is the whole pins' search: a high bar runs no second search
    (it would repeat the first), a pose that scores too low still gets one."""
    model = Inspector(header["bundle"]).model
    _, image = next(_frames(header["root"] / "noisy"))
    r = model.match(image)
    assert model.short_pins and model.first_fit_whole(np.radians(r.dtheta_deg)) and r.score == r.fit_score
    assert model.polish(image, r) is r
    whole = model.match(image, whole_pins=True)
    assert (r.dx_mm, r.dy_mm) == pytest.approx((whole.dx_mm, whole.dy_mm), abs=0.005)
    strict = Inspector(header["bundle"]).model
    strict.params = dataclasses.replace(strict.params, second_search_below=1.01)
    assert "second_search" not in strict.match(image).timings_ms
    strict.min_score = 1.01
    assert "second_search" in strict.match(image).timings_ms


def test_same_frame_same_answer(header):
    inspector = Inspector(header["bundle"])
    _, image = next(_frames(header["root"] / "noisy"))
    a, b = inspector.inspect(image), inspector.inspect(image.copy())
    answer = lambda r: (r.correction_dx_mm, r.correction_dy_mm, r.correction_dtheta_deg, r.match_score, r.code)  # noqa: E731
    assert answer(a) == answer(b)
    # one prepared frame serves several searches: the pyramid and responses it caches change no answer
    model = inspector.model
    frame = model.prepare(image)
    for whole in (False, True, False):
        shared, fresh = model.match(frame, whole_pins=whole), model.match(image, whole_pins=whole)
        assert (shared.dx_mm, shared.dy_mm, shared.dtheta_deg, shared.score) == (fresh.dx_mm, fresh.dy_mm, fresh.dtheta_deg, fresh.score)
    with pytest.raises(ValueError, match="1080x1920 grey"):
        model.prepare(image[:, :100])


def _render(items, seed=0, disturbance=Disturbance(noise_sigma=3.0)):
    with Renderer(CELL.camera) as r:
        result = r.render(items, lighting=CELL.lighting)
    return Sensor(CELL.camera.width, CELL.camera.height).expose(result.gray, disturbance, bit_depth=8,
                                                               rng=np.random.default_rng(seed))


def test_not_found_is_a_result(header):
    inspector = Inspector(header["bundle"])
    pose = CELL.pose(None)
    empty = _render([RenderItem(finger_mesh(CELL.gripper, header["grasp"].gap_mm), pose.cam_T_g)])
    other = make_part("dsub9")
    other_grasp = default_grasp(other, CELL.gripper)
    different = _render(CellScene(CELL, other, other_grasp, pose).items(other, other_grasp.g_T_obj))
    black = np.zeros((CELL.camera.height, CELL.camera.width), np.uint8)
    saturated = np.full_like(black, 255)
    for name, image in [("empty gripper", empty), ("different part", different), ("black", black), ("saturated", saturated)]:
        r = inspector.inspect(image)
        assert r.code == ResultCode.PART_NOT_FOUND and not r.accept, (name, r.match_score, r.message)


def test_visibly_bent_pin_is_rejected_and_named(header):
    inspector = Inspector(header["bundle"])
    part, grasp = header["part"], header["grasp"]
    scene = CellScene(CELL, part, grasp, CELL.pose(None))
    g_T_obj = InHandState(0.7, -0.4, 3.0).g_T_obj(grasp)
    # header tails are 3 mm long: 12 deg across the line of sight moves the tip 0.62 mm (limit 0.28 mm)
    bent = bend_pins(part, [PinBend(pin_index=3, angle_deg=12.0, direction_deg=0.0)]).mesh
    straight = inspector.inspect(_render(scene.items(part, g_T_obj), seed=1))
    rejected = inspector.inspect(_render(scene.items(bent, g_T_obj), seed=2))
    assert straight.accept, straight.message
    assert rejected.code == ResultCode.PIN_DEFECT and rejected.failed_pins == (3,), rejected.message
    dev = {p.index: p.tip_deviation_mm for p in rejected.pins}
    assert dev[3] == pytest.approx(3.0 * np.sin(np.radians(12.0)), abs=0.08)
    assert max(d for k, d in dev.items() if k != 3) < 0.05


def test_correction_follows_the_papers_equations():
    nominal = default_grasp(make_part("led5mm"), CELL.gripper).g_T_obj
    current = InHandState(1.0, -0.5, 4.0).g_T_obj(Grasp(g_T_obj=nominal, gap_mm=5.0))
    dx, dy, dth = planar_correction(nominal, current, np.eye(4))
    # moving the gripper by C = ref @ inv(cur) brings the part back onto the reference pose
    c = nominal @ T.invert(current)
    np.testing.assert_allclose(c @ current, nominal, atol=1e-12)
    assert dth == pytest.approx(-4.0) and np.hypot(dx, dy) == pytest.approx(np.hypot(1.0, 0.5), abs=1e-9)


DEEP = [(-0.41, 2.28, 5.41), (1.44, 2.49, -7.24), (2.44, 2.46, -4.56), (-1.96, 2.28, 4.39)]
# TO-92 poses that once went wrong: not found, or found 0.7-2.5 mm off along the leads (only their tips
# fix that direction once the small body sits in the fingers)
TO92 = [(0.03, 2.32, -5.47), (-0.06, 0.60, 0.08), (-0.32, 0.87, -4.46), (0.30, 1.07, -6.15)]


@pytest.mark.parametrize("name, states", [("led5mm", DEEP), ("cap_radial", DEEP), ("to92", TO92)])
def test_part_pushed_deep_into_the_fingers_is_measured_by_its_leads(name, states, tmp_path):
    """Parts whose body hides in the fingers (round two-lead parts pushed >= 1.5 mm towards the palm,
    a TO-92): the leads tell the pose; both the pipeline and the whole-pin search must get it right."""
    part = make_part(name)
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, tmp_path / "p.pinb", pose_name=CELL.pose(None).name)
    inspector = Inspector(read_bundle(tmp_path / "p.pinb"))
    # the LED's dome and the TO-92 sit in the fingers: searched with whole pins from the start, once
    assert inspector.model.whole_pins_first == (name != "cap_radial")
    scene = CellScene(CELL, part, grasp, CELL.pose(None))
    for k, state in enumerate(states):
        image = _render(scene.items(part, InHandState(*state).g_T_obj(grasp)), seed=k,
                        disturbance=Disturbance(noise_sigma=3.0, blur_sigma_px=1.0))
        whole = inspector.model.match(image, whole_pins=True)
        assert whole.found and np.hypot(whole.dx_mm - state[0], whole.dy_mm - state[1]) < 0.1, (state, whole)
        r = inspector.inspect(image)
        off = np.asarray(r.g_T_obj).reshape(4, 4) @ T.invert(inspector.model.g_T_nominal)
        assert r.accept, (state, r.message)
        if inspector.model.whole_pins_first:
            assert "match_second_search" not in r.timings_ms and "second_opinion" not in r.timings_ms
        assert np.hypot(off[0, 3] - state[0], off[1, 3] - state[1]) < 0.1, (state, off[:2, 3])


def test_looks_the_set_up_never_rendered_do_not_move_the_pose(tmp_path):
    """Randomised materials, background, fingers and light (the body darker than the background in some
    frames, lighter in others): the refinement takes each edge with the polarity the frame shows, so
    the pose stays within the goal (before: 0.33 mm off on this set's frame 1)."""
    part = make_part("led5mm")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, tmp_path / "led.pinb", hole_diameter_mm=0.9)
    noisy = DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0)
    spec = SimulationSpec(frames=5, seed=5, disturbances=noisy, appearance=AppearanceRange())
    simulate_set(part, CELL, grasp, spec, tmp_path / "looks", show_progress=False)
    inspector = Inspector(read_bundle(tmp_path / "led.pinb"))
    errors = []
    for truth, image in _frames(tmp_path / "looks"):
        measured = np.asarray(inspector.inspect(image).g_T_obj).reshape(4, 4)
        errors.append(np.linalg.norm(measured[:2, 3] - np.asarray(truth["g_T_obj"])[:2, 3]))
    assert max(errors) < 0.1, errors


def test_a_lead_bent_far_off_is_a_pin_defect_not_a_missing_part(tmp_path):
    """``make demo``'s LED #9: lead 2 bent 3.4 deg (tip 1.67 mm off).  The whole model finds nothing, and
    the pin-base fit is pulled 0.5 deg off by the bent lead (score 0.73, below the bundle's 0.75):
    refitted without each lead in turn, the pose without lead 2 scores and the pin check names it."""
    part = make_part("led5mm")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, tmp_path / "p.pinb", pose_name="front", hole_diameter_mm=0.9)
    inspector = Inspector(read_bundle(tmp_path / "p.pinb"))
    mesh = bend_pins(part, [PinBend(2, 3.4119272903012217, 0.0)]).mesh
    state = InHandState(-1.2329316128134864, 0.13769417823212882, 5.2197311750087465)
    scene = CellScene(CELL, part, grasp, CELL.pose("front"))
    image = _render(scene.items(mesh, state.g_T_obj(grasp)), seed=9,
                    disturbance=Disturbance(noise_sigma=2.0, blur_sigma_px=0.8, exposure=1.0093, vignetting=0.0592))
    r = inspector.inspect(image)
    assert r.code == ResultCode.PIN_DEFECT and r.failed_pins == (2,), (r.code, r.message)
    off = np.asarray(r.g_T_obj).reshape(4, 4) @ T.invert(inspector.model.g_T_nominal)
    assert np.hypot(off[0, 3] - state.dx_mm, off[1, 3] - state.dy_mm) < 0.1
