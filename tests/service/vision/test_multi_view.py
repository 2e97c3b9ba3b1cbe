"""Two views of one part (a real two-view LED bundle, real renders): one pose from both views with the
tilt out of the grasp plane, the circle rule, and a bend along the first view's line of sight caught.

Tolerances: tip positions within 0.03 mm (the issue's goal at a 2 deg tilt), the tilt within 0.3 deg
(its weak direction, about the leads' own axis, moves the tips least)."""

import numpy as np
import pytest

from service import transforms as T
from service.bundle.archive import read_bundle
from service.vision.joint_pose import _tilted_poses
from service.vision.multi_view import MultiViewInspector
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Disturbance, Sensor

CELL = default_cell()
PART = make_part("led5mm")
GRASP = default_grasp(PART, CELL.gripper)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("views") / "led2.pinb"
    build_bundle(PART, CELL, GRASP, out, views=2, pose_name="left30,right60", hole_diameter_mm=0.9, max_tilt_deg=2.5)
    return read_bundle(out)


def _frames(bundle, state: InHandState, mesh=PART, seed=0):
    """Both views of one in-hand state: noise 2 grey levels, blur 0.8 px."""
    names = [bundle.manifest["inspection_pose"]["name"]] + [v["name"] for v in bundle.manifest["views"]]
    sensor = Sensor(CELL.camera.width, CELL.camera.height)
    out = []
    with Renderer(CELL.camera) as r:
        for k, name in enumerate(names):
            scene = CellScene(CELL, PART, GRASP, CELL.pose(name))
            res = r.render(scene.items(mesh, state.g_T_obj(GRASP)), lighting=CELL.lighting)
            out.append(sensor.expose(res.gray, Disturbance(noise_sigma=2.0, blur_sigma_px=0.8), bit_depth=8,
                                     rng=np.random.default_rng([seed, k]), content=res.content))
    return out


def _tip_error_mm(result, state: InHandState) -> float:
    tips = np.array([p.tip_mm for p in PART.pins])
    measured = T.apply(np.asarray(result.g_T_obj).reshape(4, 4), tips)
    return float(np.max(np.linalg.norm(measured - T.apply(state.g_T_obj(GRASP), tips), axis=1)))


def test_the_joint_pose_without_tilt_measures_no_tilt_and_accepts(bundle):
    state = InHandState(1.2, -0.8, 4.0)
    r = MultiViewInspector(bundle).inspect(_frames(bundle, state))
    assert r.code == ResultCode.ACCEPT, r.message
    assert r.views == 2 and r.tilt_deg < 0.3
    assert _tip_error_mm(r, state) < 0.03
    assert all(p.tip_deviation_mm < 0.05 and len(p.scores["per_view_mm"]) == 2 for p in r.pins)


def test_the_joint_pose_measures_a_tilt_that_one_view_cannot_see(bundle):
    state = InHandState(-0.5, 0.6, -3.0, tilt_deg=1.8, tilt_axis_deg=20.0)
    frames = _frames(bundle, state)
    r = MultiViewInspector(bundle).inspect(frames)
    assert r.tilt_deg == pytest.approx(1.8, abs=0.3)
    assert _tip_error_mm(r, state) < 0.03, "two views put the tips within 0.03 mm of the truth"
    one = Inspector(bundle).inspect(frames[0])
    assert _tip_error_mm(one, state) > 0.1, "one view misses the tilt by far more"
    # a 6-axis robot's correction turns the tilt back: about the TCP x and y axes, the tilt's own size
    assert np.hypot(r.tilt_rx_deg, r.tilt_ry_deg) == pytest.approx(r.tilt_deg, abs=0.05)


def test_a_part_tilted_beyond_the_limit_is_rejected(bundle):
    inspector = MultiViewInspector(bundle)
    inspector.max_tilt_deg = 1.0
    r = inspector.inspect(_frames(bundle, InHandState(0.0, 0.0, 0.0, tilt_deg=1.8, tilt_axis_deg=0.0)))
    assert r.code == ResultCode.TILTED and not r.accept and "limit 1.00 deg" in r.message


def test_a_bend_along_the_first_views_line_of_sight_is_caught_by_the_second(bundle):
    pin = PART.pins[0]
    across = across_sight_directions(PART, CELL, CELL.pose("left30"), GRASP, pin)[0]
    along_sight = across + 90.0  # the blind direction of view 1
    limit = (0.9 - pin.diameter_mm) / 2
    angle = float(np.degrees(np.arcsin(1.6 * limit / pin.length_mm)))
    mesh = bend_pins(PART, [PinBend(pin.index, angle, along_sight)]).mesh
    state = InHandState(0.5, 0.5, 2.0)
    frames = _frames(bundle, state, mesh)
    one = Inspector(bundle).inspect(frames[0])
    assert one.accept, "one view does not see a bend along its line of sight"
    r = MultiViewInspector(bundle).inspect(frames)
    assert r.code == ResultCode.PIN_DEFECT and r.failed_pins == (pin.index,)
    bent = next(p for p in r.pins if p.index == pin.index)
    assert bent.tip_deviation_mm == pytest.approx(1.6 * limit, abs=0.05)


def test_a_missing_view_is_a_clear_code_never_an_accept(bundle):
    inspector = MultiViewInspector(bundle)
    frames = _frames(bundle, InHandState(0.0, 0.0, 0.0))
    r = inspector.inspect(frames[:1])
    assert r.code == ResultCode.VIEW_MISSING and "1 frame(s) for a bundle of 2 view(s)" in r.message
    r = inspector.combine([inspector.measure(1, frames[1]), inspector.measure(0, frames[0])])
    assert r.code == ResultCode.VIEW_MISSING and "in order" in r.message


def test_a_blank_second_view_is_never_an_accept(bundle):
    frames = _frames(bundle, InHandState(0.3, 0.2, 1.0))
    r = MultiViewInspector(bundle).inspect([frames[0], np.full_like(frames[1], 30)])
    assert not r.accept and r.code == ResultCode.PART_NOT_FOUND


def test_the_joint_fits_batched_poses_are_the_grasp_offset_the_tilt_and_the_nominal_in_turn():
    """``Trans(dx, dy, 0) @ Rot_z(dtheta) @ Rot(rx, ry, 0) @ g_T_nominal``, six at once, as the transforms
    module composes them one by one (the simulated cell's ``InHandState`` draws the tilt so)."""
    rng = np.random.default_rng(3)
    params = rng.normal(size=(6, 5)) * [2.0, 2.0, 0.2, 0.04, 0.04]
    params[0, 3:] = 0.0  # no tilt at all
    got = _tilted_poses(GRASP.g_T_obj, params)
    for p, g in zip(params, got):
        dx, dy, dth, rx, ry = p
        angle = np.hypot(rx, ry)
        tilt = T.rotation((rx / angle, ry / angle, 0.0), angle) if angle else np.eye(4)
        np.testing.assert_allclose(g, T.in_hand_offset(dx, dy, dth) @ tilt @ GRASP.g_T_obj, atol=1e-12)
