"""The camera turned off its calibrated pose (the held-out cell's camera): about the centre of its view."""

import numpy as np

from service.core import transforms as T
from setup_tools.cell.description import default_cell
from setup_tools.sim.scene import turn_camera


def test_a_turned_camera_keeps_the_grasp_origin_in_place_and_turns_its_view_by_the_angles():
    cell = default_cell()
    pose = cell.pose(None)
    turned = turn_camera(pose, 2.0, -1.5)
    # the grasp origin (the centre of the view) stays where it was in the camera frame
    np.testing.assert_allclose(turned.cam_T_g[:3, 3], pose.cam_T_g[:3, 3], atol=1e-9)
    # the camera's axes turned by 2 deg about its y axis and 1.5 deg about its x axis
    cam_T_cam = turned.cam_T_g @ T.invert(pose.cam_T_g)
    angle = np.degrees(np.arccos((np.trace(cam_T_cam[:3, :3]) - 1) / 2))
    assert abs(angle - np.hypot(2.0, 1.5)) < 0.01
    # a point off the view's centre moves in the image; no turn, no move
    p = T.apply(pose.cam_T_g, np.array([[5.0, 0.0, 10.0]]))
    q = T.apply(turned.cam_T_g, np.array([[5.0, 0.0, 10.0]]))
    assert np.linalg.norm(cell.camera.project(p) - cell.camera.project(q)) > 1.0
    np.testing.assert_array_equal(turn_camera(pose, 0.0, 0.0).cam_T_g, pose.cam_T_g)
