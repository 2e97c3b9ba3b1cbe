"""The in-hand offset on the grasp manifold and its inverse (service/core/transforms.py)."""

import numpy as np

from service.core import transforms as T


def test_in_hand_offset_is_a_slide_then_a_turn_about_the_closing_axis():
    for dx, dy, dth in [(0.0, 0.0, 0.0), (1.5, -0.7, 0.3), (-2.0, 0.4, -np.pi + 1e-3)]:
        np.testing.assert_allclose(T.in_hand_offset(dx, dy, dth), T.translation(dx, dy, 0.0) @ T.rot_z(dth), atol=1e-15)
        assert T.is_rigid(T.in_hand_offset(dx, dy, dth))


def test_in_hand_offset_of_arrays_is_each_ones_offset():
    dx, dy, dth = np.array([0.1, -0.2, 0.3, 0.0]), np.array([1.0, 2.0, -1.0, 0.5]), np.array([0.01, -0.02, 0.2, 1.0])
    many = T.in_hand_offset(dx, dy, dth)
    assert many.shape == (4, 4, 4)
    for k in range(4):
        np.testing.assert_array_equal(many[k], T.in_hand_offset(dx[k], dy[k], dth[k]))


def test_in_hand_params_inverts_in_hand_offset():
    rng = np.random.default_rng(7)
    for dx, dy, dth in zip(rng.uniform(-3, 3, 20), rng.uniform(-3, 3, 20), rng.uniform(-np.pi, np.pi, 20)):
        np.testing.assert_allclose(T.in_hand_params(T.in_hand_offset(dx, dy, dth)), (dx, dy, dth), atol=1e-12)
