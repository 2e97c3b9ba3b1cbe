"""Two views of one part (a real two-view LED bundle, real renders): one pose from both views with the
tilt out of the grasp plane, the circle rule, and a bend along the first view's line of sight caught.

Tolerances: tip positions within 0.03 mm (the issue's goal at a 2 deg tilt), the tilt within 0.3 deg
(its weak direction, about the leads' own axis, moves the tips least)."""

import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.core import transforms as T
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


def _frames(bundle, state: InHandState, mesh=PART, seed=0, disturbance=Disturbance(noise_sigma=2.0, blur_sigma_px=0.8)):
    """Both views of one in-hand state: noise 2 grey levels, blur 0.8 px (unless ``disturbance``)."""
    names = [bundle.manifest["inspection_pose"]["name"]] + [v["name"] for v in bundle.manifest["views"]]
    sensor = Sensor(CELL.camera.width, CELL.camera.height)
    out = []
    with Renderer(CELL.camera) as r:
        for k, name in enumerate(names):
            scene = CellScene(CELL, PART, GRASP, CELL.pose(name))
            res = r.render(scene.items(mesh, state.g_T_obj(GRASP)), lighting=CELL.lighting)
            out.append(sensor.expose(res.gray, disturbance, bit_depth=8,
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


@pytest.mark.parametrize("state, seed, disturbance", [
    (InHandState(-0.5, 0.6, -3.0, tilt_deg=1.8, tilt_axis_deg=20.0), 0, Disturbance(noise_sigma=2.0, blur_sigma_px=0.8)),
    # bench_views.py's tilted part 99 (seed 16): tip error 0.13 mm before the others' relief was asked for
    (InHandState(-0.7767812422601572, 1.3996882626980183, 6.320788470082363, tilt_deg=1.842402737838469,
                 tilt_axis_deg=81.47204801321837), 1832399220,
     Disturbance(noise_sigma=3.0, blur_sigma_px=1.0, exposure=1.2590707149966627)),
], ids=["across the leads", "about the leads"])
def test_the_joint_pose_measures_a_tilt_that_one_view_cannot_see(bundle, state, seed, disturbance):
    """About the leads' own axis (81.5 deg: nearly g's y) a two-lead part's tilt is seen by both leads
    together only: leaving either out of the fit loses it, which must not pass for a bent lead."""
    frames = _frames(bundle, state, seed=seed, disturbance=disturbance)
    r = MultiViewInspector(bundle).inspect(frames)
    assert r.tilt_deg == pytest.approx(1.8, abs=0.3)
    assert _tip_error_mm(r, state) < 0.03, "two views put the tips within 0.03 mm of the truth"
    one = Inspector(bundle).inspect(frames[0])
    assert _tip_error_mm(one, state) > 0.1, "one view misses the tilt by far more"
    # a 6-axis robot's correction turns the tilt back: about the TCP x and y axes, the tilt's own size
    assert np.hypot(r.correction_rx_deg, r.correction_ry_deg) == pytest.approx(r.tilt_deg, abs=0.05)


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


@pytest.mark.parametrize("angle, direction, state, seed, exposure", [
    (0.44654361580273755, -83.66102575514003, InHandState(2.297927284012199, -2.273091543268369, -6.954530005974915),
     756361682, 0.9203250421001228),
    (0.43463388063817976, -85.33598839148452, InHandState(0.807392427403669, -1.1662695819680091, -0.046730612365010415),
     1453976715, 1.1547114646107588),
], ids=["the tilt is lead 2's alone", "the other lead fits better without it"])
def test_a_lead_bent_just_over_its_limit_is_a_bend_not_a_tilt(bundle, angle, direction, state, seed, exposure):
    """bench_views.py's bent parts 50 (seed 16) and 927 (seed 17): lead 2 bent ~0.44 deg (tip 0.21-0.22 mm,
    limit 0.2 mm), no tilt.  The joint fit first explains each as a 2.1-2.3 deg tilt with both leads inside
    the circle.  Part 50: without lead 2 the tilt is 0.11 deg, without lead 1 still 0.84 (lead 2's alone);
    part 927: 0.40 and 0.69, but lead 1 and the body sit closer to their edges without lead 2."""
    mesh = bend_pins(PART, [PinBend(2, angle, direction)]).mesh
    frames = _frames(bundle, state, mesh, seed=seed,
                     disturbance=Disturbance(noise_sigma=3.0, blur_sigma_px=1.0, exposure=exposure))
    r = MultiViewInspector(bundle).inspect(frames)
    assert r.code == ResultCode.PIN_DEFECT and r.failed_pins == (2,), r.message
    assert r.tilt_deg < 0.5
