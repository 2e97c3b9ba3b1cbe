"""Visibility per frame, not per worst corner (issue 27, item 3): header_1x4 seen from 20 deg below, where
a part slid towards the palm puts its middle leads in front of the far finger.  The build inspects every
pin (they are seen in most of the in-hand range); the device, on real renders through the whole
pipeline, checks a pin wherever the frame shows it and rejects the part where it cannot."""

import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.core.errors import UserError
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import _check_visibility, build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions, pins_with_limits
from setup_tools.build.pose_selection import MOSTLY_SEEN, PinVisibility, PoseCandidate, PoseSelection, coverage_states
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Sensor

CELL = default_cell()
HIDING = (-2.5, 2.5, 10.0)  # the slip corner that puts lead 2 in front of the far finger (dx mm, dy mm, dtheta deg)


@pytest.fixture(scope="module")
def below(tmp_path_factory):
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    report = build_bundle(part, CELL, grasp, tmp_path_factory.mktemp("vis") / "h.pinb", pose_name="below20")
    bundle = read_bundle(report.bundle)
    pose = CELL.pose("below20")
    pin = part.pin(2)
    limit = next(p["allowed_deviation_mm"] for p in bundle.manifest["pins"] if p["index"] == 2)
    bend = PinBend(2, float(np.degrees(np.arcsin(2 * limit / pin.length_mm))),
                   across_sight_directions(part, CELL, pose, grasp, pin)[0])
    bent = bend_pins(part, [bend]).mesh
    rng = np.random.default_rng(27)
    frames = {}
    with Renderer(CELL.camera) as renderer:
        scene, sensor = CellScene(CELL, part, grasp, pose), Sensor(CELL.camera.width, CELL.camera.height)
        for name, mesh, state in (("straight", part, (0.0, 0.0, 0.0)), ("bent", bent, (0.0, 0.0, 0.0)),
                                  ("hidden_straight", part, HIDING), ("hidden_bent", bent, HIDING)):
            r = renderer.render(scene.items(mesh, InHandState(*state).g_T_obj(grasp)), lighting=CELL.lighting)
            frames[name] = sensor.expose(r.gray, STANDARD_DISTURBANCES.draw(rng), bit_depth=8, rng=rng, content=r.content)
    inspector = Inspector(bundle)
    return {"report": report, "bundle": bundle, "results": {k: inspector.inspect(v) for k, v in frames.items()}}


def test_pins_a_slip_sometimes_hides_are_inspected_not_dropped(below):
    report, manifest = below["report"], below["bundle"].manifest
    assert report.uninspected_pins == [] and all(p["inspect"] for p in manifest["pins"])
    c = report.selection.chosen_candidate
    seen = {p.index: p.seen for p in c.pins}
    assert c.status == "occluded" and MOSTLY_SEEN <= min(seen.values()) < 1, seen  # hidden somewhere, seen mostly
    assert any("checked wherever seen" in w for w in report.warnings)
    assert manifest["body_outline"] and all(len(piece) >= 4 for piece in manifest["body_outline"])
    assert len(coverage_states(CELL.in_hand_range)) == 45


def test_each_frame_checks_what_it_sees_and_rejects_what_it_cannot(below):
    r = below["results"]
    assert r["straight"].code == ResultCode.ACCEPT and r["straight"].checked_pins == (1, 2, 3, 4), r["straight"].message
    assert all(p.observable for p in r["straight"].pins)
    bent = {p.index: p for p in r["bent"].pins}
    assert r["bent"].code == ResultCode.PIN_DEFECT and bent[2].observable and not bent[2].ok, r["bent"].message
    for name in ("hidden_straight", "hidden_bent"):  # lead 2 in front of the finger: not observable, a reject
        v = {p.index: p for p in r[name].pins}
        assert r[name].code == ResultCode.PIN_DEFECT and not v[2].observable and not v[2].ok and v[2].checked, r[name].message
        assert v[1].observable and v[4].observable  # the end leads stay clear and are measured


def _selection(seen: dict) -> PoseSelection:
    """A forced one-pose selection whose pins have the coverage ``seen`` {pin: share of the in-hand range}."""
    pins = tuple(PinVisibility(k, 1.0 if s == 1 else 0.4, (0.0, 2.5, 10.0), {"occluded_fingers": 0.6}, seen=s)
                 for k, s in seen.items())
    return PoseSelection((PoseCandidate("below20", "occluded", pins),), "below20", np.linspace(-20, 20, 9), forced=True)


def test_allow_occluded_leaves_out_only_pins_that_no_in_hand_state_shows(tmp_path):
    part = make_part("header_1x4")
    grasp, sheet = default_grasp(part, CELL.gripper), tmp_path / "s.png"
    warnings = []  # every pin seen in most of the range: built, nothing left out, the partly hidden named
    assert _check_visibility(_selection({1: 1.0, 2: 0.9, 3: 0.6, 4: 1.0}), part, grasp, sheet, False, warnings) == set()
    assert "pin 3 seen in 60 %, pin 2 seen in 90 %" in warnings[0]
    never = _selection({1: 1.0, 2: 0.0, 3: 1.0, 4: 1.0})
    with pytest.raises(UserError, match="pose 'below20' hides pin 2 over most of the in-hand range.*--allow-occluded builds"):
        _check_visibility(never, part, grasp, sheet, False, [])
    warnings = []
    assert _check_visibility(never, part, grasp, sheet, True, warnings) == {2} and "not inspected" in warnings[-1]
    assert [p["inspect"] for p in never.chosen_candidate.models_input(pins_with_limits(part, None))] == [True, False, True, True]
    with pytest.raises(UserError, match="pin 2 is seen in some: such a bundle would reject most parts"):
        _check_visibility(_selection({1: 1.0, 2: 0.3, 3: 0.0, 4: 1.0}), part, grasp, sheet, True, [])
    with pytest.raises(UserError, match="no pin is seen in any in-hand state"):
        _check_visibility(_selection(dict.fromkeys((1, 2, 3, 4), 0.0)), part, grasp, sheet, True, [])
