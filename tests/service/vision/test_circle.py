"""The circle rule's geometry: a tip's deviation vector from two views' deviations across their lines of
sight, and the guard band their uncertainties make of its length."""

import numpy as np
import pytest

from service.vision.pins.circle import deviation_vector, separation_deg, vector_bound

AXIS = np.array([0.0, 0.0, -1.0])  # a lead pointing down; its plane is x-y


def _dir(deg):
    return np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg)), 0.0])


@pytest.mark.parametrize("bend_deg", [0.0, 30.0, 90.0, 135.0, 250.0])
def test_two_views_90_deg_apart_recover_the_vector_in_any_direction(bend_deg):
    d = 0.17 * _dir(bend_deg)
    dirs = np.stack([_dir(20.0), _dir(110.0)])
    v = deviation_vector(dirs, dirs @ d, AXIS)
    np.testing.assert_allclose(v, d, atol=1e-12)


def test_one_view_sees_only_its_component_and_a_bend_along_its_sight_not_at_all():
    dirs = _dir(0.0)[None]
    np.testing.assert_allclose(deviation_vector(dirs, [0.1], AXIS), [0.1, 0.0, 0.0], atol=1e-12)
    along_sight = 0.3 * _dir(90.0)
    assert np.linalg.norm(deviation_vector(dirs, dirs @ along_sight, AXIS)) < 1e-12  # the blind spot


def test_a_view_that_measured_nothing_leaves_the_other_direction_only():
    dirs = np.stack([_dir(0.0), _dir(90.0)])
    np.testing.assert_allclose(deviation_vector(dirs, [0.05, np.nan], AXIS), [0.05, 0.0, 0.0], atol=1e-12)
    assert np.all(np.isnan(deviation_vector(dirs, [np.nan, np.nan], AXIS)))


def test_separation_and_the_vector_guard_band():
    assert separation_deg(np.stack([_dir(10.0), _dir(100.0)]), AXIS) == pytest.approx(90.0)
    assert separation_deg(np.stack([_dir(10.0), _dir(190.0)]), AXIS) == pytest.approx(0.0, abs=1e-6)
    # 90 deg apart: the corner of the error box, root sum of squares
    assert vector_bound(np.stack([_dir(0.0), _dir(90.0)]), [0.03, 0.04], AXIS) == pytest.approx(0.05)
    # 30 deg apart: worse by about 1 / sin(30 deg)
    assert vector_bound(np.stack([_dir(0.0), _dir(30.0)]), [0.03, 0.03], AXIS) > 0.1
