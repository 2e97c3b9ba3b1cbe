import numpy as np
import pytest

from service.core import transforms as T
from service.core.config_schema import ConfigError
from setup_tools.cell.description import DEFAULT_VIEWS, load_cell, view_pose
from setup_tools.sim.render import Light, Lighting, Material


def test_default_cell_is_the_papers():
    cell = load_cell(None)
    assert cell.camera.K[0, 0] == 1733.0 and cell.camera.size == (1920, 1080)
    assert [p.name for p in cell.inspection_poses] == [v[0] for v in DEFAULT_VIEWS]
    for p in cell.inspection_poses:
        assert T.is_rigid(p.cam_T_g)
        # every candidate looks at the grasp origin from 150 mm
        origin_cam = T.apply(p.cam_T_g, np.zeros((1, 3)))[0]
        np.testing.assert_allclose(origin_cam, [0, 0, 150.0], atol=1e-9)


def test_front_view_looks_along_the_closing_axis_with_pins_down():
    cam_T_g = view_pose(0.0, 0.0)
    # g's z (closing axis) is the viewing direction; g's -y (the pins) points down the image (+v)
    np.testing.assert_allclose(T.rotate_vectors(cam_T_g, [[0, 0, 1]])[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T.rotate_vectors(cam_T_g, [[0, -1, 0]])[0], [0, 1, 0], atol=1e-12)


def test_cell_file_with_calibrated_pose(tmp_path):
    f = tmp_path / "cell.yaml"
    f.write_text(
        "camera: {fx: 1700, fy: 1700, cx: 640, cy: 400, width: 1280, height: 800}\n"
        "inspection_poses:\n"
        "  - {name: cal, cam_T_g: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 140], [0, 0, 0, 1]]}\n"
        "  - {name: tilted, view: {elevation_deg: 10}}\n"
    )
    cell = load_cell(f)
    assert cell.camera.size == (1280, 800)
    assert cell.pose("cal").cam_T_g[2, 3] == 140
    assert cell.pose(None).name == "cal"
    with pytest.raises(ConfigError, match="no pose named 'x'"):
        cell.pose("x")


@pytest.mark.parametrize(
    "text, message",
    [
        ("camera: {fx: fast}\n", "camera.fx: expected a number"),
        ("camera: {focal: 1700}\n", "camera.focal: unknown key"),
        ("gripper: {finger_width_mm: 0}\n", "gripper.finger_width_mm: must be > 0"),
        ("inspection_poses: [{name: a}]\n", "give exactly one of cam_T_g or view"),
        ("inspection_poses: [{name: a, cam_T_g: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]\n", "not a rigid transform"),
        ("inspection_poses: [{view: {}}]\n", "inspection_poses[0].name: missing required key"),
        ("materials: {metal: {albedo: 1.5}}\n", "materials.metal.albedo: must be in 0..1"),
        ("materials: {plastic: {shininess: 0}}\n", "materials.plastic.shininess: must be > 0"),
        ("materials: {gold: {albedo: 0.5}}\n", "materials.gold: unknown key"),
        ("materials: {fingers: {colour: 0.5}}\n", "materials.fingers.colour: unknown key"),
        ("lighting: {lights: [{off_axis_deg: 200}]}\n", "lighting.lights[0].off_axis_deg: must be in 0..180 deg"),
        ("lighting: {lights: [{power: -1}]}\n", "lighting.lights[0].power: must be >= 0"),
        ("lighting: {lights: []}\n", "lighting.lights: expected at least 1 item"),
        ("lighting: {lights: [{}, {}, {}, {}, {}]}\n", "lighting.lights: at most 4 lights, got 5"),
        ("lighting: {ambient: dim}\n", "lighting.ambient: expected a number"),
    ],
)
def test_bad_cell_files_are_one_line_errors_naming_file_and_key(tmp_path, text, message):
    f = tmp_path / "cell.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_cell(f)
    assert message in str(e.value) and str(f) in str(e.value) and "\n" not in str(e.value)


def test_missing_cell_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_cell(tmp_path / "nope.yaml")


def test_appearance_keys_reach_the_renderers_lighting(tmp_path):
    f = tmp_path / "cell.yaml"
    f.write_text(
        "lighting:\n"
        "  background: 0.3\n"
        "  ambient: 0.1\n"
        "  lights: [{off_axis_deg: 30, around_deg: 90, power: 0.7}]\n"
        "materials: {metal: {albedo: 0.8, specular: 0.5, shininess: 100}, fingers: {albedo: 0.9}}\n"
    )
    lit = load_cell(f).lighting
    assert lit.background_radiance == 0.3 and lit.ambient == 0.1
    assert lit.active_lights == (Light(30.0, 90.0, 0.7),)
    # image right is camera +x; 30 deg off the axis, on the camera's side of the scene (-z)
    np.testing.assert_allclose(lit.active_lights[0].direction(), [0.5, 0.0, -np.sqrt(3) / 2], atol=1e-12)
    assert lit.materials.metal == Material(0.8, 0.5, 100.0)
    # keys left out keep their defaults, per key
    assert lit.materials.fingers == Material(0.9, Lighting().materials.fingers.specular, Lighting().materials.fingers.shininess)
    assert lit.materials.plastic == Lighting().materials.plastic
    assert load_cell(None).lighting == Lighting()


@pytest.mark.parametrize("name", ["header_1x4", "dsub9", "led5mm"])
def test_the_automatic_grasp_holds_a_moved_part_as_it_holds_it_in_kicads_frame(name):
    """A vendor file comes turned and moved anyhow: the automatic grasp is found in the frame of the part's
    pins, so it holds the part at the same body point with the pins along g's -y and the pin row square to
    the closing axis (before: taken in the file's frame, a moved 1x14 header pointed its pins at the camera
    and every pose hid them)."""
    from setup_tools.cell.description import default_cell
    from setup_tools.cell.grasp import default_grasp
    from setup_tools.parts import make_part
    from setup_tools.segmentation.evaluate import random_placement

    part, gripper = make_part(name), default_cell().gripper
    home = default_grasp(part, gripper)
    rng = np.random.default_rng(4)
    for _ in range(3):
        a_T_obj = random_placement(rng, 20.0)
        g_T_obj = default_grasp(part.transformed(a_T_obj), gripper).g_T_obj @ a_T_obj  # back in the part's frame
        np.testing.assert_allclose(T.invert(g_T_obj)[:3, 3], T.invert(home.g_T_obj)[:3, 3], atol=1e-6)  # same pad centre
        for pin in part.pins:
            np.testing.assert_allclose(g_T_obj[:3, :3] @ pin.axis, [0.0, -1.0, 0.0], atol=1e-6)
        # the closing axis: the unmoved grasp's, or turned half round about the pins' axis (the same view mirrored)
        assert abs(g_T_obj[2, :3] @ home.g_T_obj[2, :3]) == pytest.approx(1.0, abs=1e-6)
