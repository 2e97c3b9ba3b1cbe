"""Simulated sets: truth files agree with the pictures, sets are reproducible, bad set-ups are refused."""

import json

import cv2
import numpy as np
import pytest

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.errors import UserError
from setup_tools.cell.description import default_cell, load_cell
from setup_tools.cell.grasp import Grasp, default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.render import Renderer
from setup_tools.sim.scene import PART_ITEM, CellScene, InHandState
from setup_tools.sim.sensor import FULL_SCALE_GREY, DisturbanceRange
from setup_tools.sim.simulate import MAX_LOOK_REDRAWS, PAPER_OFFSETS, BendRange, SimulationSpec, simulate_set


def _frames(folder):
    return [json.loads(p.read_text()) for p in sorted(folder.glob("frame_*.json"))]


def _points_along(truth_pin, fractions):
    tip, base = np.asarray(truth_pin["tip_px"]), np.asarray(truth_pin["base_px"])
    return [tip + f * (base - tip) for f in fractions]


def _with_labels(set_dir, part, cell, grasp, pose=None):
    """(truth, image, part labels) per frame of a set, the labels from a fresh render of its truth."""
    from setup_tools.parts.bending import PinBend, bend_pins

    scene = CellScene(cell, part, grasp, cell.pose(pose))
    with Renderer(cell.camera, jitter=1) as renderer:
        for truth in _frames(set_dir):
            image = cv2.imread(str(set_dir / truth["image"]), cv2.IMREAD_UNCHANGED)
            bends = [PinBend(p["index"], p["bend_angle_deg"], p["bend_direction_deg"]) for p in truth["pins"] if p["bent"]]
            mesh = bend_pins(part, bends).mesh if bends else part
            result = renderer.render(scene.items(mesh, np.asarray(truth["g_T_obj"])), lighting=cell.lighting)
            yield truth, image, result.label_image(PART_ITEM, mesh.face_labels)


def _assert_truth_tips_on_rendered_pins(set_dir, part, cell, grasp, pose=None, *, brighter_than_background=True):
    """Every frame's projected pin tips (the camera model's, distortion included) lie on that pin's
    rendered pixels, and just beyond each tip there is no pin any more."""
    for truth, image, labels in _with_labels(set_dir, part, cell, grasp, pose):
        background = np.median(image[labels == -2])
        for pin in truth["pins"]:
            for u, v in _points_along(pin, [0.01, 0.05, 0.1]):
                assert labels[int(round(v)), int(round(u))] == pin["index"], (truth["index"], pin["index"])
                if brighter_than_background:
                    assert image[int(round(v)), int(round(u))] > background + 30
            tip, base = np.asarray(pin["tip_px"]), np.asarray(pin["base_px"])
            beyond = tip + 3.0 * (tip - base) / np.linalg.norm(tip - base)
            assert labels[int(round(beyond[1])), int(round(beyond[0]))] != pin["index"]


@pytest.mark.parametrize("name", ["led5mm", "header_1x4"])
def test_projected_truth_pin_tips_land_on_rendered_pin_pixels(tmp_path, name):
    cell = default_cell()
    part = make_part(name)
    grasp = default_grasp(part, cell.gripper)
    spec = SimulationSpec(frames=4, seed=3, bends=BendRange(fraction=0.5, angle_deg=(5.0, 15.0)))
    simulate_set(part, cell, grasp, spec, tmp_path / "set", show_progress=False)
    _assert_truth_tips_on_rendered_pins(tmp_path / "set", part, cell, grasp)


@pytest.mark.parametrize("k1", [0.15, -0.15])
def test_strong_lens_distortion_keeps_pin_tips_where_the_camera_model_puts_them(tmp_path, k1):
    # the part near the image corner (r ~ 0.5 of the focal length), where k1 moves a tip by ~15 px
    f = tmp_path / "cell.yaml"
    f.write_text(
        f"camera: {{width: 960, height: 540, fx: 866.5, fy: 866.5, cx: 479.5, cy: 269.5, dist: [{k1}, 0, 0, 0, 0]}}\n"
        "inspection_poses: [{name: corner, cam_T_g: [[-1, 0, 0, 60], [0, -1, 0, -28], [0, 0, 1, 150], [0, 0, 0, 1]]}]\n"
    )
    cell = load_cell(f)
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    spec = SimulationSpec(frames=3, seed=2, jitter=1, bends=BendRange(fraction=0.5, angle_deg=(5.0, 10.0)))
    simulate_set(part, cell, grasp, spec, tmp_path / "set", show_progress=False)
    _assert_truth_tips_on_rendered_pins(tmp_path / "set", part, cell, grasp)
    pinhole = CameraModel(K=cell.camera.K, dist=np.zeros(5), width=960, height=540)
    for truth in _frames(tmp_path / "set"):
        cam_T_obj = np.asarray(truth["cam_T_g"]) @ np.asarray(truth["g_T_obj"])
        for pin in truth["pins"]:
            ideal = pinhole.project(T.apply(cam_T_obj, np.asarray(pin["tip_obj_mm"])[None]))[0]
            shift = np.asarray(pin["tip_px"]) - ideal
            # the test means something: distortion moves a tip (~7 px) beyond a lead's width (~3 px), outwards for k1 > 0
            assert np.linalg.norm(shift) > 5.0
            assert np.sign(shift[0]) == np.sign(k1)


def test_random_held_out_look_from_a_view_off_the_closing_axis(tmp_path):
    f = tmp_path / "cell.yaml"
    f.write_text("inspection_poses: [{name: oblique, view: {azimuth_deg: 25, elevation_deg: -15}}]\n")
    cell = load_cell(f)
    part = make_part("header_1x4")
    grasp = default_grasp(part, cell.gripper)
    spec = SimulationSpec(frames=3, seed=4, jitter=1, appearance=AppearanceRange(), shading="heldout")
    simulate_set(part, cell, grasp, spec, tmp_path / "set", show_progress=False)
    _assert_truth_tips_on_rendered_pins(tmp_path / "set", part, cell, grasp, brighter_than_background=False)
    for truth in _frames(tmp_path / "set"):
        image = cv2.imread(str(tmp_path / "set" / truth["image"]), cv2.IMREAD_UNCHANGED)
        assert truth["appearance"]["model"] == "heldout" and truth["inspection_pose"] == "oblique"
        # the background is the drawn level, the part stands out from it
        assert np.median(image) == pytest.approx(FULL_SCALE_GREY * truth["appearance"]["background"], abs=1)
        tips = [np.round(p["tip_px"]).astype(int) for p in truth["pins"]]
        assert any(abs(int(image[v - 2, u]) - np.median(image)) > 10 for u, v in tips)


def test_random_appearance_is_recorded_seeded_and_leaves_the_geometry_alone(tmp_path):
    cell = default_cell()
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    looks = AppearanceRange()
    runs = {"plain": SimulationSpec(frames=3, seed=1, jitter=1)}
    for name, seed in (("a", 1), ("a_again", 1), ("b", 2)):
        runs[name] = SimulationSpec(frames=3, seed=seed, jitter=1, appearance=looks)
    for name, spec in runs.items():
        simulate_set(part, cell, grasp, spec, tmp_path / name, show_progress=False)
    frames = {name: _frames(tmp_path / name) for name in runs}
    images = {name: [cv2.imread(str(tmp_path / name / t["image"]), cv2.IMREAD_UNCHANGED) for t in frames[name]] for name in runs}
    recorded = json.loads((tmp_path / "a" / "set.json").read_text())["spec"]["appearance"]
    assert recorded["metal_albedo"] == [0.5, 1.0] and recorded["background"] == [0.05, 0.6]
    assert recorded["light_cone_deg"] == 40.0
    for i in range(3):
        a, a2, b, plain = (frames[n][i] for n in ("a", "a_again", "b", "plain"))
        assert a == a2 and np.array_equal(images["a"][i], images["a_again"][i])
        assert a["appearance"] != b["appearance"] and not np.array_equal(images["a"][i], images["b"][i])
        # the look has its own random stream: the same seed gives the same in-hand pose with or without it
        assert a["g_T_obj"] == plain["g_T_obj"] and a["pins"] == plain["pins"]
        assert plain["appearance"] == default_cell().lighting.to_dict()
        look = a["appearance"]
        assert 0.1 <= look["materials"]["plastic"]["albedo"] <= 0.9 and 0.5 <= look["materials"]["metal"]["albedo"] <= 1.0
        assert 0.05 <= look["background"] <= 0.6 and all(light["off_axis_deg"] <= 40.0 for light in look["lights"])
        assert min(a["contrast"].values()) >= looks.min_contrast
    assert len({json.dumps(t["appearance"]) for t in frames["a"]}) == 3


def test_bent_pin_truth_matches_the_commanded_bend(tmp_path):
    cell = default_cell()
    part = make_part("header_1x4")
    spec = SimulationSpec(frames=6, seed=1, bends=BendRange(fraction=1.0, pins=2, angle_deg=(4.0, 10.0)))
    simulate_set(part, cell, default_grasp(part, cell.gripper), spec, tmp_path / "s", show_progress=False)
    for truth in _frames(tmp_path / "s"):
        bent = [p for p in truth["pins"] if p["bent"]]
        assert len(bent) == 2 and truth["any_bent"]
        for p in bent:
            length = part.pin(p["index"]).length_mm
            assert 4.0 <= p["bend_angle_deg"] <= 10.0
            assert p["tip_deviation_mm"] == pytest.approx(length * np.sin(np.radians(p["bend_angle_deg"])), abs=1e-6)


def test_sets_are_reproducible_and_paper_protocol_has_known_offsets(tmp_path):
    cell = default_cell()
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    spec = SimulationSpec(protocol="paper", disturbances=DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0))
    for out in ("a", "b"):
        simulate_set(part, cell, grasp, spec, tmp_path / out, show_progress=False)
    a, b = _frames(tmp_path / "a"), _frames(tmp_path / "b")
    assert len(a) == len(PAPER_OFFSETS) == 13
    for ta, tb, (dx, dy, dth) in zip(a, b, PAPER_OFFSETS):
        assert ta["in_hand"]["dx_mm"] == dx and ta["in_hand"]["dtheta_deg"] == dth
        expected = T.in_hand_offset(dx, dy, np.radians(dth)) @ grasp.g_T_obj
        np.testing.assert_allclose(ta["g_T_obj"], expected, atol=1e-12)
        ia = cv2.imread(str(tmp_path / "a" / ta["image"]), cv2.IMREAD_UNCHANGED)
        ib = cv2.imread(str(tmp_path / "b" / tb["image"]), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(ia, ib)


def test_sixteen_bit_frames_and_disturbances(tmp_path):
    cell = default_cell()
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    clean = simulate_set(part, cell, grasp, SimulationSpec(frames=1, bit_depth=16), tmp_path / "c", show_progress=False)
    noisy_spec = SimulationSpec(frames=1, bit_depth=16, disturbances=DisturbanceRange(noise_sigma=3.0, exposure=0.3))
    simulate_set(part, cell, grasp, noisy_spec, tmp_path / "n", show_progress=False)
    c = cv2.imread(str(tmp_path / "c" / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    n = cv2.imread(str(tmp_path / "n" / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    assert c.dtype == np.uint16 and clean["frames"] == 1
    truth = _frames(tmp_path / "n")[0]
    # background noise in 8-bit grey levels is the sigma asked for (16-bit scale is x257)
    bg = (n.astype(float) - c.astype(float) * truth["disturbance"]["exposure"])[:200, :200] / 257
    assert np.std(bg) == pytest.approx(3.0, rel=0.1)


def test_part_outside_the_image_is_refused(tmp_path):
    cell = default_cell()
    part = make_part("led5mm")
    far = Grasp(g_T_obj=T.translation(90.0, 0.0, 0.0) @ default_grasp(part, cell.gripper).g_T_obj, gap_mm=5.0, source="grasp.yaml")
    with pytest.raises(UserError, match="grasp.yaml: part leaves the 1920x1080 image"):
        simulate_set(part, cell, far, SimulationSpec(frames=1), tmp_path / "x", show_progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_existing_output_is_not_overwritten_without_asking(tmp_path):
    out = tmp_path / "set"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    cell = default_cell()
    part = make_part("led5mm")
    with pytest.raises(UserError, match="not empty"):
        simulate_set(part, cell, default_grasp(part, cell.gripper), SimulationSpec(frames=1), out, show_progress=False)
    assert (out / "keep.txt").read_text() == "mine"


def test_automatic_grasp_holds_the_body_with_pins_pointing_away_from_the_gripper():
    cell = default_cell()
    for name in ("led5mm", "header_2x5", "dsub9", "to220", "cap_radial", "dip8"):
        part = make_part(name)
        grasp = default_grasp(part, cell.gripper)
        assert T.is_rigid(grasp.g_T_obj)
        for pin in part.pins:
            axis_g = T.rotate_vectors(grasp.g_T_obj, pin.axis[None])[0]
            np.testing.assert_allclose(axis_g, [0, -1, 0], atol=1e-9)
            assert T.apply(grasp.g_T_obj, pin.tip_mm[None])[0, 1] < -cell.gripper.pad_height_mm / 2
        assert grasp.gap_mm > 0
        # the part is in view over the whole in-hand range
        scene = CellScene(cell, part, grasp, cell.pose(None))
        scene.check_in_image([InHandState(2.5, 2.5, 10.0), InHandState(-2.5, -2.5, -10.0)])


def test_a_random_look_too_flat_to_see_the_leads_is_drawn_again(tmp_path):
    cell = default_cell()
    part = make_part("led5mm")
    grasp = default_grasp(part, cell.gripper)
    strict = AppearanceRange(min_contrast=0.3)  # stricter than the default, so that the first draws often fail it
    simulate_set(part, cell, grasp, SimulationSpec(frames=4, seed=3, jitter=1, appearance=strict), tmp_path / "s",
                 show_progress=False)
    frames = list(_with_labels(tmp_path / "s", part, cell, grasp))
    assert sum(t["appearance_redraws"] for t, _, _ in frames) > 0
    for truth, image, labels in frames:
        assert min(truth["contrast"].values()) >= 0.3 or truth["appearance_redraws"] == MAX_LOOK_REDRAWS
        # the recorded contrast is the picture's: median |grey - background| over the lead pixels
        lead = np.abs(image[labels > 0] / FULL_SCALE_GREY - truth["appearance"]["background"])
        assert np.median(lead) == pytest.approx(truth["contrast"]["pins"], abs=0.01)
