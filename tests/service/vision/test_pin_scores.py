"""The device's pin check on real renders: the metric method and the paper's four scores, the verdict, the
PIN_OK bitmap, occluded and excluded pins."""

from dataclasses import replace

import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.modbus.registers import pin_bitmap, pins_from_bitmap
from service.vision.pins.metric import check_pins
from service.vision.pins.model import inspection_crop
from service.vision.pins.scores import METHODS
from service.vision.pipeline import Inspector
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import CellScene, InHandState
from setup_tools.sim.sensor import Sensor

CELL = default_cell()
BENT = 3  # the pin bent in the bent frames
OFFSETS = ((0.0, 0.0, 0.0), (1.2, -0.8, 4.0), (-1.5, 1.0, -6.0))


@pytest.fixture(scope="module")
def header(tmp_path_factory):
    """A 1x4 header bundle (hole 1.2 mm: limit 0.28 mm) and noisy frames: straight, pin 3 bent across the
    line of sight by 2.2x its limit, and pin 3 bent by half its limit, each at three in-hand offsets."""
    root = tmp_path_factory.mktemp("pins")
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "h.pinb", hole_diameter_mm=1.2)
    bundle = read_bundle(root / "h.pinb")
    pose = CELL.pose(None)
    pin = part.pins[BENT - 1]
    limit = {p["index"]: p["allowed_deviation_mm"] for p in bundle.manifest["pins"]}[BENT]
    direction = across_sight_directions(part, CELL, pose, grasp, pin)[0]

    def bent(factor):
        angle = float(np.degrees(np.arcsin(factor * limit / pin.length_mm)))
        return bend_pins(part, [PinBend(BENT, angle, direction)]).mesh

    meshes = {"straight": part, "bent": bent(2.2), "within": bent(0.5)}
    scene = CellScene(CELL, part, grasp, pose)
    sensor = Sensor(CELL.camera.width, CELL.camera.height)
    rng = np.random.default_rng(5)
    frames = {k: [] for k in meshes}
    with Renderer(CELL.camera) as r:
        for kind, mesh in meshes.items():
            for off in OFFSETS:
                g_T_obj = InHandState(*off).g_T_obj(grasp)
                result = r.render(scene.items(mesh, g_T_obj), lighting=CELL.lighting)
                image = sensor.expose(result.gray, STANDARD_DISTURBANCES.draw(rng), bit_depth=8, rng=rng, content=result.content)
                frames[kind].append((image, pose.cam_T_g @ g_T_obj))
    return {"bundle": bundle, "frames": frames, "limit": limit, "inspector": Inspector(bundle)}


def _results(header, kind):
    return [header["inspector"].inspect(image) for image, _ in header["frames"][kind]]


def _pin(result, index):
    return next(p for p in result.pins if p.index == index)


def test_straight_pins_are_accepted_with_their_deviation_well_inside_the_guard_band(header):
    guard = header["bundle"].manifest["inspection"]["guard_band_mm"]
    assert 0 < guard < header["limit"] / 4
    for r in _results(header, "straight"):
        assert r.code == ResultCode.ACCEPT, r.message
        for p in r.pins:
            assert p.observable and p.tip_deviation_mm < guard, (p.index, p.tip_deviation_mm)
            assert all(p.scores[m] is not None for m in METHODS), p.scores


def test_a_bend_over_the_limit_is_measured_rejected_and_named(header):
    for r in _results(header, "bent"):
        assert r.code == ResultCode.PIN_DEFECT and r.failed_pins == (BENT,), r.message
        assert _pin(r, BENT).tip_deviation_mm == pytest.approx(2.2 * header["limit"], rel=0.1)
        assert "tip deviation" in r.message and f"pin {BENT}" in r.message
        bits = pin_bitmap({p.index: p.ok for p in r.pins})
        assert pins_from_bitmap(bits) == [1, 2, 4]


def test_a_bend_within_the_limit_passes_and_is_measured(header):
    for r in _results(header, "within"):
        assert r.accept, r.message
        assert _pin(r, BENT).tip_deviation_mm == pytest.approx(0.5 * header["limit"], abs=0.03)


@pytest.mark.parametrize("method", METHODS)
def test_each_paper_score_drops_on_the_bent_pin(header, method):
    straight = [_pin(r, BENT).scores[method] for r in _results(header, "straight")]
    bent = [_pin(r, BENT).scores[method] for r in _results(header, "bent")]
    others = [_pin(r, k).scores[method] for r in _results(header, "bent") for k in (1, 2, 4)]
    assert min(straight) > max(bent), (straight, bent)
    assert min(others) > max(bent), (others, bent)  # the neighbours of a bent pin still look straight
    assert all(0.0 <= s <= 1.0 for s in straight + bent)


def test_a_pin_hidden_from_the_camera_is_not_observable_and_fails(header):
    image, cam_T_obj = header["frames"]["straight"][1]
    inspector = header["inspector"]
    pins, camera = inspector.pins, inspector.model.camera
    hidden = pins[1]
    # an occluder over the whole of pin 2 (as a finger would be): the image there is unseen
    uv = camera.project((cam_T_obj[:3, :3] @ np.stack([hidden.base_mm, hidden.tip_mm]).T).T + cam_T_obj[:3, 3])
    unseen = np.zeros(image.shape, dtype=bool)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 6
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 6
    unseen[v0:v1, u0:u1] = True
    crop = inspection_crop(image, camera, cam_T_obj, pins, unseen=unseen)
    verdicts = {v.index: v for v in check_pins(crop, camera, cam_T_obj, pins)}
    assert not verdicts[hidden.index].observable and not verdicts[hidden.index].ok
    assert verdicts[hidden.index].tip_deviation_mm is None
    assert all(v.ok and v.observable for k, v in verdicts.items() if k != hidden.index)


def test_a_pin_excluded_at_set_up_is_reported_never_checked(header):
    b = header["bundle"]
    manifest = {**b.manifest, "pins": [{**p, "inspect": p["index"] != BENT} for p in b.manifest["pins"]]}
    inspector = Inspector(replace(b, manifest=manifest))
    for image, _ in header["frames"]["bent"]:
        r = inspector.inspect(image)
        assert r.accept, r.message  # the bent pin is the excluded one: it never fails the part
        p = _pin(r, BENT)
        assert p.ok and not p.observable and "excluded at set-up" in p.scores["note"]
        assert pins_from_bitmap(pin_bitmap({v.index: v.ok for v in r.pins})) == [1, 2, 3, 4]
