"""Where the leads' tip ends lie along them (``pins.tip_ends``), on real renders of a DE-9 at two in-hand offsets:
at the true pose the straight leads read near 0 (+0.025 mm under the set-up's look when written,
-0.005 mm under the benchmark's held-out one: what a look does to the blurred end; without the end face's
reach, 0.03 mm 8.9 mm below the view's centre, it read +0.055), at a pose off along the leads each reads
that offset more, and a lead hidden at its tip reads nothing."""

import numpy as np
import pytest
from frame_support import frames_at

from service.core import transforms as T
from service.vision.pins.model import PinModel, inspection_crop
from service.vision.pins.tip_ends import tip_ends
from setup_tools.build.pin_models import build_pin_models, pins_with_limits
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.render import Renderer

ALONG_MM = 0.1  # the measuring pose's error along the leads


@pytest.fixture(scope="module")
def de9():
    cell = default_cell()
    part = make_part("dsub9")
    grasp = default_grasp(part, cell.gripper)
    pose = cell.pose(None)
    with Renderer(cell.camera) as renderer:
        pins, _ = build_pin_models(part, cell, pose, grasp, pins_with_limits(part, 1.1), renderer)
        rendered = frames_at(renderer, cell, part, grasp, pose, {"straight": part}, ((0.0, 0.0, 0.0), (1.0, -0.8, 4.0)),
                             np.random.default_rng(7))["straight"]
    return [PinModel.from_manifest(p) for p in pins], cell.camera, pose.cam_T_g, rendered


def read(models, camera, image, cam_T_obj, **kw):
    return tip_ends(inspection_crop(image, camera, cam_T_obj, models, **kw), camera, cam_T_obj, models)


def test_straight_leads_read_zero_at_the_true_pose_and_a_pose_error_along_them(de9):
    models, camera, cam_T_g, rendered = de9
    axis = (models[0].tip_mm - models[0].base_mm) / models[0].length_mm  # every lead's, object frame
    for image, g_T_obj in rendered:
        at_truth = read(models, camera, image, cam_T_g @ g_T_obj)
        assert sorted(at_truth) == [p.index for p in models]
        v = np.array(list(at_truth.values()))
        assert abs(np.median(v)) < 0.035 and np.abs(v).max() < 0.07, at_truth  # the sensor's noise: ~0.02 mm a lead
        # the pose slid back along the leads: their ends lie that much further out than it predicts
        off = cam_T_g @ g_T_obj @ T.translation(*(-ALONG_MM * axis))
        shifted = np.array(list(read(models, camera, image, off).values()))
        assert abs(np.median(shifted - v) - ALONG_MM) < 0.01 and (shifted - v).min() > 0.5 * ALONG_MM, (shifted, v)


def test_a_lead_hidden_at_its_tip_reads_nothing(de9):
    models, camera, cam_T_g, rendered = de9
    image, g_T_obj = rendered[0]
    cam_T_obj = cam_T_g @ g_T_obj
    tip = camera.project(T.apply(cam_T_obj, models[2].tip_mm[None]))[0]
    unseen = np.zeros((camera.height, camera.width), bool)
    unseen[int(tip[1]) - 4:int(tip[1]) + 5, int(tip[0]) - 4:int(tip[0]) + 5] = True
    got = read(models, camera, image, cam_T_obj, unseen=unseen)
    assert models[2].index not in got and len(got) == len(models) - 1, got
