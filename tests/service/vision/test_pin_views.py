"""The pin measurement does not depend on where the camera is (issue 14): straight pins measure ~0 and a
bend of the limit measures its limit from the front, from a camera 5 deg / 3 deg off the closing axis
and from 30 deg to the side (front light: a turned square lead shows one face bright, one dim), and
under backlight; the set-up's guard band stays small.  Real renders of the 5 mm LED (square leads),
measured at the true pose so that only the pin measurement is tested, not the matcher."""

from dataclasses import replace

import numpy as np
import pytest
from frame_support import frames_at

from service.vision.pins.metric import check_pins
from service.vision.pins.model import PinModel, inspection_crop
from setup_tools.build.pin_models import across_sight_directions, build_pin_models, pins_with_limits
from setup_tools.cell.description import InspectionPose, default_cell, view_pose
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.render import Lighting, Renderer

VIEWS = {"front": (0.0, 0.0, "front"), "off_axis": (5.0, 3.0, "front"), "left30": (-30.0, 0.0, "front"),
         "left30_backlight": (-30.0, 0.0, "backlight")}
OFFSETS = ((0.0, 0.0, 0.0), (1.5, -1.0, 6.0), (-2.0, 1.5, -8.0))  # in-hand (dx mm, dy mm, dtheta deg)
BENT = 1
STRAIGHT_MM = 0.01  # a straight pin measures within this from every view
LIMIT_MM = 0.01  # a bend of exactly the limit measures within this of it


@pytest.fixture(scope="module", params=sorted(VIEWS))
def view(request):
    """The LED's pin models built at one view, and noisy frames (not the set-up's) at three in-hand offsets:
    straight, and pin 1 bent by its limit straight across the line of sight."""
    azimuth, elevation, lighting = VIEWS[request.param]
    pose = InspectionPose(request.param, view_pose(azimuth, elevation))
    cell = replace(default_cell(), inspection_poses=(pose,), lighting=Lighting(mode=lighting))
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    rng = np.random.default_rng(14)
    with Renderer(cell.camera) as renderer:
        pins, section = build_pin_models(part, cell, pose, grasp, pins_with_limits(part, 0.9), renderer)
        limit = pins[BENT - 1]["allowed_deviation_mm"]
        pin = part.pins[BENT - 1]
        angle = float(np.degrees(np.arcsin(limit / pin.length_mm)))
        bent = bend_pins(part, [PinBend(BENT, angle, across_sight_directions(part, cell, pose, grasp, pin)[0])]).mesh
        rendered = frames_at(renderer, cell, part, grasp, pose, {"straight": part, "bent": bent}, OFFSETS, rng)
        frames = {k: [(image, pose.cam_T_g @ g_T_obj) for image, g_T_obj in v] for k, v in rendered.items()}
    models = [PinModel.from_manifest(p) for p in pins]
    verdicts = {k: [check_pins(inspection_crop(image, cell.camera, cam_T_obj, models), cell.camera, cam_T_obj, models,
                                guard_band_mm=section["guard_band_mm"])
                    for image, cam_T_obj in v] for k, v in frames.items()}
    return {"name": request.param, "section": section, "limit": limit, "verdicts": verdicts}


def test_a_straight_pin_measures_near_zero_from_every_view(view):
    for verdicts in view["verdicts"]["straight"]:
        for v in verdicts:
            assert v.observable and v.ok, (view["name"], v.index, v.scores)
            assert abs(v.scores["signed_mm"]) < STRAIGHT_MM, (view["name"], v.index, v.scores["signed_mm"])
            assert v.tip_deviation_mm < STRAIGHT_MM, (view["name"], v.index, v.tip_deviation_mm)


def test_a_bend_of_the_limit_across_the_line_of_sight_measures_its_limit_from_every_view(view):
    for verdicts in view["verdicts"]["bent"]:
        bent = next(v for v in verdicts if v.index == BENT)
        assert abs(bent.scores["signed_mm"]) == pytest.approx(view["limit"], abs=LIMIT_MM), (view["name"], bent.scores)
        # the verdict takes the larger of that and the tilt against the other pin: never less
        assert bent.tip_deviation_mm >= abs(bent.scores["signed_mm"])
        assert not bent.ok, (view["name"], bent.tip_deviation_mm, bent.scores["accept_mm"])
        assert all(abs(v.scores["signed_mm"]) < STRAIGHT_MM for v in verdicts if v.index != BENT)


def test_the_guard_band_stays_small_off_the_front_view(view):
    guard = view["section"]["guard_band_mm"]
    assert 0 < guard < 0.02, (view["name"], guard, view["section"]["setup"])
    assert view["section"]["setup"]["straight_rms_mm"] < 0.003, (view["name"], view["section"]["setup"])
