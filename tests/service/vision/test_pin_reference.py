"""What a pin's deviation is taken against: the pose, or the other pins' common shift (``pin_reference``).

Real renders of the 1x4 header measured at a pose 0.04 mm off the truth (what a look the set-up never
rendered does to the pose): against the pose every straight lead reads the pose's error; against the
others it reads ~0, and a lead bent by its limit still reads its limit and is rejected.  Of a 2-lead
part (the 5 mm LED) each lead is read against the other: the pair reads the bend."""

import numpy as np
import pytest
from frame_support import frames_at

from service.core import transforms as T
from service.vision.pins.metric import check_pins
from service.vision.pins.model import PinModel, inspection_crop
from setup_tools.build.pin_models import across_sight_directions, build_pin_models, pins_with_limits
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.render import Renderer

POSE_ERROR_MM = 0.04  # the measuring pose's error across the leads
BENT = 2


def frames(name: str, hole_mm: float):
    """(pin models, limit of pin BENT, camera, {kind: [(image, cam_T_obj of a pose POSE_ERROR_MM off)]}, the set-up's
    guard band) for straight parts and parts with pin BENT bent by its limit across the line of sight, at two
    in-hand offsets."""
    cell = default_cell()
    part = make_part(name)
    grasp = default_grasp(part, cell.gripper)
    pose = cell.pose(None)
    rng = np.random.default_rng(5)
    with Renderer(cell.camera) as renderer:
        pins, section = build_pin_models(part, cell, pose, grasp, pins_with_limits(part, hole_mm), renderer)
        limit = pins[BENT - 1]["allowed_deviation_mm"]
        pin = part.pins[BENT - 1]
        angle = float(np.degrees(np.arcsin(limit / pin.length_mm)))
        bent = bend_pins(part, [PinBend(BENT, angle, across_sight_directions(part, cell, pose, grasp, pin)[0])]).mesh
        rendered = frames_at(renderer, cell, part, grasp, pose, {"straight": part, "bent": bent},
                             ((0.0, 0.0, 0.0), (1.0, -0.8, 4.0)), rng)
    # the pose the pins are measured at: off the truth in the grasp plane
    off = T.in_hand_offset(POSE_ERROR_MM * 0.6, POSE_ERROR_MM * 0.8, 0.0)
    out = {k: [(image, pose.cam_T_g @ off @ g_T_obj) for image, g_T_obj in v] for k, v in rendered.items()}
    return [PinModel.from_manifest(p) for p in pins], limit, cell.camera, out, section["guard_band_mm"]


def verdicts(models, camera, image, cam_T_obj, reference, guard_mm=0.0):
    crop = inspection_crop(image, camera, cam_T_obj, models)
    return {v.index: v for v in check_pins(crop, camera, cam_T_obj, models, reference=reference, guard_band_mm=guard_mm)}


@pytest.fixture(scope="module")
def header():
    return frames("header_1x4", 1.2)


def test_against_the_pins_a_pose_error_moving_every_lead_alike_reads_zero(header):
    models, _, camera, out, _ = header
    for image, cam_T_obj in out["straight"]:
        pose = verdicts(models, camera, image, cam_T_obj, "pose")
        pins = verdicts(models, camera, image, cam_T_obj, "pins")
        shift = np.median([v.scores["signed_mm"] for v in pose.values()])
        assert abs(shift) > 0.02, shift  # the pose's error shows against the pose ...
        for i, v in pins.items():
            assert v.ok and abs(v.scores["signed_mm"]) < 0.01, (i, v.scores)  # ... not against the other pins
            assert v.scores["pose_signed_mm"] == pytest.approx(pose[i].scores["signed_mm"], abs=1e-9)


def test_against_the_pins_a_lead_bent_by_its_limit_still_reads_its_limit(header):
    models, limit, camera, out, guard = header
    for image, cam_T_obj in out["bent"]:
        pins = verdicts(models, camera, image, cam_T_obj, "pins", guard)
        assert abs(pins[BENT].scores["signed_mm"]) == pytest.approx(limit, abs=0.012), pins[BENT].scores
        assert not pins[BENT].ok
        assert all(v.ok for i, v in pins.items() if i != BENT), {i: v.scores["signed_mm"] for i, v in pins.items()}


def test_of_two_leads_each_is_read_against_the_other_and_the_pair_judged_whole():
    models, limit, camera, out, guard = frames("led5mm", 0.9)
    for image, cam_T_obj in out["straight"]:
        pose = verdicts(models, camera, image, cam_T_obj, "pose")
        pins = verdicts(models, camera, image, cam_T_obj, "pins", guard)
        assert max(abs(v.scores["signed_mm"]) for v in pose.values()) > 0.02
        assert all(v.ok and abs(v.scores["signed_mm"]) < 0.01 for v in pins.values()), {i: v.scores for i, v in pins.items()}
    for image, cam_T_obj in out["bent"]:
        pins = verdicts(models, camera, image, cam_T_obj, "pins", guard)
        # which of two parallel leads is bent one view cannot tell: the pair reads the bend and fails
        assert max(abs(v.scores["signed_mm"]) for v in pins.values()) == pytest.approx(limit, abs=0.012)
        assert not all(v.ok for v in pins.values())
